"""`rtctl commission` against a simulated rig that is wrong the way a real one is: the stick
encoder counting the other way, both zeros off (the cart's by 20 mm), Coulomb friction of
0.05 N*m, and a drive whose 0x6064 counts its own feed constant. It must find each value;
the daemon then balances the paper's scenario with them, and without them refuses to arm."""

from __future__ import annotations

import dataclasses
import shutil
import signal
import socket
import subprocess
import sys

import can
import numpy as np
import pytest

from rtctl.apps.cli import main
from rtctl.apps.commission import Ask, CommissionError, commission
from rtctl.runtime.commissioning import CommissioningStore
from rtctl.runtime.daemon import Daemon
from rtctl.runtime.devices import Devices
from rtctl.sim.simulator import Simulator
from rtctl.vocabulary import Mode

from ..conftest import PAPER_GAINS, ROOT
from .rig import sim_config
from .wrong_rig import WRONG, WRONG_CONFIG, commission_the_wrong_rig


@pytest.fixture(scope="module")
def commissioned(tmp_path_factory):
    return commission_the_wrong_rig(tmp_path_factory)


def truth(channel):
    """What the wrong rig really is: 0x6064 at the track's centre, 0x6004 upright."""
    sim = Simulator(sim_config(channel, sim=WRONG), can.Bus(interface="rtctl_local",
                                                           channel=channel), lockstep=True)
    return sim.true_zero_counts()


def test_commission_finds_the_zeros_within_a_count_and_both_signs(commissioned, channel):
    state, said = commissioned
    _, record = CommissioningStore(state / "commissioning").current()
    cart_zero, stick_zero = truth(channel)
    assert abs(record.cart.zero_counts - cart_zero) <= 1, (record.cart, cart_zero)
    assert abs(record.stick.zero_counts - stick_zero) <= 1, (record.stick, stick_zero)
    assert cart_zero == -5000 and stick_zero == 1234  # 20 mm at 4 um per count; the offset
    assert record.stick.sign == -1 and record.cart.sign == +1
    assert record.cart.m_per_count == pytest.approx(0.02 / 5000)  # pitch / feed constant
    assert record.cart.travel_m == pytest.approx(0.30, abs=1e-3)
    assert record.missing() == []
    # Each step kept as its own version once done.
    assert all(f"wrote commissioning record version {v} ({step})" in said
               for v, step in ((1, "home"), (2, "breakaway"), (3, "stick"))), said
    assert "[sensors] stick_sign = +1, but the record's is -1" in said


def test_commission_measures_the_breakaway_within_20_percent_both_ways(commissioned):
    state, said = commissioned
    _, record = CommissioningStore(state / "commissioning").current()
    true_Nm = 0.0228 + 0.05  # the deadzone of [plant] and the Coulomb friction
    for measured in (record.breakaway.positive_Nm, record.breakaway.negative_Nm):
        assert abs(measured - true_Nm) <= 0.2 * true_Nm, (record.breakaway, true_Nm)
    assert f"set `deadzone_Nm = {record.breakaway.deadzone_Nm:.4f}` in [plant]" in said


def test_after_commissioning_the_paper_scenario_balances(commissioned, rig_factory, tmp_path):
    shutil.copytree(commissioned[0], tmp_path / "state", symlinks=True)
    rig = rig_factory(rig={"name": "sim-wrong"}, sim=WRONG, commissioning={"required": True})
    assert "version 3" in rig.daemon.commissioning_status  # home, breakaway, stick: one each
    reply = rig.request("arm")
    assert reply["ok"], reply
    records = rig.run(20_000)
    released = rig.truth()[rig.truth()[:, 0] > 0]
    assert not rig.sim.crashed and not rig.sim.fallen, rig.sim.events
    assert np.max(np.abs(released[:, 1])) < 0.13  # inside the soft limit, in true metres
    assert (records["mode"][-15_000:] == Mode.RUNNING).all()
    # The loop's x_c is the true one: the record's zero and scaling, not [sensors]'.
    assert abs(records["x_c_m"][-1] - released[-1, 1]) < 1e-4


def test_without_commissioning_arm_is_refused_saying_what_to_run(rig_factory):
    rig = rig_factory(sim=WRONG, commissioning={"required": True})
    reply = rig.request("arm")
    assert not reply["ok"]
    assert "no commissioning record for the devices on the bus" in reply["error"]
    assert "there is none" in reply["error"] and "run `rtctl commission" in reply["error"]
    assert rig.loop.sup.mode == Mode.IDLE


def test_a_record_of_another_drive_is_not_taken(commissioned, channel, tmp_path):
    """The same model with another serial number: the record is not this rig's."""
    shutil.copytree(commissioned[0], tmp_path / "state", symlinks=True)
    cfg = sim_config(channel, rig={"name": "sim-wrong"}, sim=WRONG,
                     commissioning={"required": True})
    sim = Simulator(cfg, can.Bus(interface="rtctl_local", channel=channel), lockstep=True)
    sim.drive.od_node.object_dictionary[0x1018][4].default = 0x2A
    sim.start()
    daemon = Daemon(cfg, gains_file=PAPER_GAINS, lockstep=True, state_dir=tmp_path / "state",
                    control_socket=tmp_path / "c.sock", realtime=False)
    try:
        daemon.start()
        refusal = daemon.arm_refusal
    finally:
        daemon.close()
        sim.stop()
    assert "serial number 0x00000001; the bus has node 1" in refusal, refusal
    assert "serial number 0x0000002A" in refusal


class Hand:
    """An operator who holds the stick as told, with the encoder's noise on."""

    def __init__(self, sim):
        self.sim = sim

    def ask(self, what, text):
        if what == Ask.HOLD_UPRIGHT:
            self.sim.hold_stick(0.0)
        elif what == Ask.TILT_POSITIVE:
            self.sim.hold_stick(0.01)  # less than [commissioning] stick_tilt_rad


def run_steps(channel, steps, commissioning_cfg=None, **sim):
    """`commission` through its API on a simulated rig; its outcome."""
    cfg = sim_config(channel, sim={**WRONG, **sim})
    rig_sim = Simulator(cfg, can.Bus(interface="rtctl_local", channel=channel), lockstep=True)
    rig_sim.start()
    cfg = commissioning_cfg(cfg) if commissioning_cfg else cfg
    devices = Devices(cfg, torque_limit_Nm=cfg.commissioning.torque_limit_Nm)
    try:
        return commission(cfg, devices, Hand(rig_sim), None, steps, lockstep=True,
                          say=lambda _t: None)
    finally:
        devices.close()
        rig_sim.stop()


def test_a_stick_that_is_not_held_still_is_refused_with_the_span(channel):
    outcome = run_steps(channel, ("stick",), encoder_noise_counts=5.0)
    assert isinstance(outcome.failure, CommissionError) and outcome.done == []
    assert "held upright, more than [commissioning] stick_steady_counts = 10" in str(
        outcome.failure)
    assert outcome.record.stick is None


def test_a_tilt_too_small_to_tell_the_sign_is_refused(channel):
    outcome = run_steps(channel, ("stick",))
    assert "tilt it at least [commissioning] stick_tilt_rad = 0.05 rad" in str(outcome.failure)


def test_a_config_whose_track_exceeds_the_travel_is_refused(channel):
    def longer_track(cfg):
        return dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant,
                                                                  track_half_length_m=0.16))
    outcome = run_steps(channel, ("home",), longer_track)
    assert "the usable travel between the end stops is 0.3000 m, less than the config's track" \
        in str(outcome.failure), outcome.failure
    assert outcome.record.cart is None


def test_commission_refuses_while_the_daemon_answers(tmp_path, capsys):
    path = tmp_path / "control.sock"
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(path))
    listener.listen()
    try:
        status = main(["commission", "home", "--config", str(ROOT / "configs/sim.toml"),
                       "--socket", str(path), "--state-dir", str(tmp_path / "state")])
    finally:
        listener.close()
    assert status == 1
    assert f"the daemon answers at {path}: stop it first" in capsys.readouterr().err
    assert not (tmp_path / "state").exists()


# `rtctl commission --embedded-sim` with a signal sent to itself where a person at the rig
# would press Ctrl-C (or systemd would stop it): as the simulated hand is asked `at`.
INTERRUPTED = """
import os, signal, sys
from rtctl.apps import commission
from rtctl.apps.cli import main
signum, at = getattr(signal, sys.argv[1]), sys.argv[2]
ask = commission.SimulatedHand.ask
def ask_then_signal(self, what, text):
    if what.name == at:
        os.kill(os.getpid(), signum)
    ask(self, what, text)
commission.SimulatedHand.ask = ask_then_signal
sys.exit(main(sys.argv[3:]))
"""


@pytest.mark.parametrize("signame, at, step, kept", [
    ("SIGINT", "HOLD_UPRIGHT", "stick", ["home", "breakaway"]),
    ("SIGTERM", "TILT_POSITIVE", "stick", ["home", "breakaway"]),
    ("SIGTERM", "CLEAR_TRACK", "home", []),
])
def test_an_interrupted_commissioning_keeps_the_steps_it_finished_and_says_so(
        tmp_path, signame, at, step, kept):
    state = tmp_path / "state"
    args = ["commission", "--config", str(WRONG_CONFIG), "--state-dir", str(state)]
    run = subprocess.run([sys.executable, "-c", INTERRUPTED, signame, at, *args,
                          "--embedded-sim"], capture_output=True, text=True, cwd=ROOT,
                         timeout=300)
    signum = getattr(signal, signame)
    assert run.returncode == 128 + signum, run.stdout + run.stderr
    assert "Traceback" not in run.stderr, run.stderr
    said = ", ".join(f"{s} as version {v}" for v, s in enumerate(kept, 1)) or "nothing"
    assert (f"commissioning interrupted by {signame} during {step}, the drive disabled; "
            f"kept: {said}; {step} not recorded") in run.stderr, run.stderr
    store = CommissioningStore(state / "commissioning")
    if not kept:
        assert store.current() is None
        return
    version, record = store.current()
    assert version == len(kept)
    assert record.missing() == ["stick"] and record.breakaway is not None
    show = subprocess.run([sys.executable, "-m", "rtctl", *args[:1], "show", *args[1:]],
                          capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert f"commissioning record version {version}" in show.stdout, show.stdout + show.stderr
    assert "incomplete: no stick step yet" in show.stdout, show.stdout
