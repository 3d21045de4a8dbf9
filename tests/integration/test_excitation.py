"""`rtctl identify --excite`'s PRBS torque: bounded by the running gains, added while
balancing, ended by the supervisor's mode and by leaving the certified set (lockstep)."""

import numpy as np
import pytest

from rtctl.runtime.commands import CommandName
from rtctl.runtime.excitation import ExcitationError
from rtctl.vocabulary import Mode

RATE = 1000
UPRIGHT = (0.0, 0.0, 0.0, 0.0)  # no release transient: x'Px stays well inside the set


def excitation(rig, request: dict):
    """What the daemon makes of an "excite" request with its running gains."""
    return rig.daemon.excitations.of(request, rig.daemon.loop.gains)


def start(rig, **request) -> dict:
    return rig.request(CommandName.START_EXCITATION, excitation=excitation(rig, request))


def test_the_allowance_is_the_sampled_margin_left_above_the_band_and_more_is_refused(
        rig_factory):
    rig = rig_factory(sim={"platform_scale": 0.0})
    limit = rig.daemon.excitations.allowance_Nm(rig.daemon.loop.gains)
    # The paper's K*: its sampled loop keeps |x_c| within the soft limit for ~4.7 times the
    # design's band of 0.0228 N*m, which leaves ~3.7 bands for the excitation.
    assert 0.05 < limit < 0.12, limit
    with pytest.raises(ExcitationError, match=r"more than gains paper-K-star@\w+ allow: \+/-0\.1"):
        excitation(rig, {"seconds": 5.0, "amplitude_Nm": limit * 1.01})
    assert excitation(rig, {"seconds": 5.0}).amplitude_Nm == pytest.approx(0.8 * limit)
    assert excitation(rig, {"seconds": 5.0}).bit_cycles == 100  # 0.1 s at 1 kHz
    assert excitation(rig, {"seconds": 5.0, "bit_s": 0.25}).bit_cycles == 250
    assert rig.loop.update.excitation is None


@pytest.mark.parametrize("request_, key", [
    ({"seconds": "60"}, "seconds"), ({"seconds": 0.5}, "seconds"), ({}, "seconds"),
    ({"seconds": 5, "amplitude_Nm": -0.01}, "amplitude_Nm"),
    ({"seconds": 5, "amplitude_Nm": True}, "amplitude_Nm"),
    ({"seconds": 5, "delay_s": 1e9}, "delay_s"), ({"seconds": 5, "seed": -1}, "seed"),
    ({"seconds": 5, "seed": 1.5}, "seed"), ({"seconds": float("nan")}, "seconds"),
    ({"seconds": 5, "bit_s": 0.0}, "bit_s"), ({"seconds": 5, "bit_s": "0.3"}, "bit_s"),
])
def test_a_bad_excitation_request_names_its_key_and_starts_nothing(rig_factory, request_, key):
    rig = rig_factory()
    with pytest.raises(ExcitationError, match=f'"{key}"'):
        excitation(rig, request_)
    assert rig.loop.update.excitation is None


def test_the_prbs_is_added_to_u_while_running_and_ends_by_itself(rig_factory):
    rig = rig_factory(sim={"platform_scale": 0.0}, x0=UPRIGHT)
    assert rig.request("arm")["ok"]
    reply = start(rig, seconds=2.0, delay_s=0.5, seed=3)
    assert reply["ok"], reply
    rec = rig.run(3500)
    running = rec[rec["mode"] == int(Mode.RUNNING)]
    e = running["excitation_Nm"]
    amplitude = rig.loop.update.excitation.amplitude_Nm
    on = np.nonzero(e)[0]
    # 0.5 s in, for 2 s; the first RUNNING record's update began ARMED, so one later.
    assert on[0] == 501 and len(on) == 2000, (on[0], len(on))
    assert np.allclose(np.abs(e[on]), amplitude)
    assert {np.sign(v) for v in e[on]} == {-1.0, 1.0}
    # Each level held 100 ms: the PRBS changes only on those boundaries.
    changes = np.nonzero(np.diff(e[on]))[0] + 1
    assert np.all(changes % 100 == 0), changes
    K = np.array(rig.loop.gains.K)
    x = np.column_stack([running[k] for k in ("x_c_m", "xdot_c_mps", "theta_rad",
                                               "thetadot_radps")])
    assert np.allclose(running["u_Nm"], x @ K + e)
    status = rig.loop.status()["excitation"]
    assert status["ended"] == "done: 2000 cycles" and status["done_cycles"] == 2000
    assert rig.loop.sup.mode == Mode.RUNNING, rig.daemon.events
    assert abs(rig.truth()[:, 1]).max() < 0.13  # inside the soft track limit throughout


def test_stop_ends_the_excitation_and_a_second_one_is_refused_while_one_runs(rig_factory):
    rig = rig_factory(sim={"platform_scale": 0.0}, x0=UPRIGHT)
    assert rig.request("arm")["ok"]
    assert start(rig, seconds=5.0)["ok"]
    refused = start(rig, seconds=5.0)
    assert not refused["ok"] and "already running" in refused["error"]
    rig.run(1000)
    assert rig.request("stop")["ok"]
    rec = rig.run(200)
    assert rig.loop.update.excitation.ended == "the loop left RUNNING"
    assert np.all(rec["excitation_Nm"][-150:] == 0.0)
    assert not start(rig, seconds=5.0)["ok"]  # IDLE: arm first


def test_leaving_the_certified_set_ends_the_excitation():
    from rtctl.runtime.excitation import Excitation

    e = Excitation(0.05, cycles=1000, delay_cycles=2)
    assert e.torque(False, 0.1) == 0.0 and not e.ended  # ARMED: waits for RUNNING
    assert e.torque(True, 1.5) == 0.0 and not e.ended  # the delay: the release settles
    assert e.torque(True, 0.1) == 0.0
    assert abs(e.torque(True, 0.1)) == 0.05
    assert e.torque(True, 1.5) == 0.0
    assert e.ended.startswith("x^ left the certified set")
    assert e.torque(True, 0.1) == 0.0  # and stays ended


def test_the_control_socket_request_starts_one_or_refuses_with_the_allowance(rig_factory):
    import time

    rig = rig_factory(sim={"platform_scale": 0.0}, x0=UPRIGHT)
    assert rig.request("arm")["ok"]
    # Until stopped, not for a number of cycles: lockstep may run 4000 before the two
    # requests below are handled (it did once, at about 10 kHz).
    runner = rig.run_async()
    deadline = time.monotonic() + 60
    too_much = rig.daemon.requests.handle({"cmd": "excite", "seconds": 1.0, "amplitude_Nm": 1.0,
                                  "deadline_s": deadline})
    assert not too_much["ok"] and "nothing started" in too_much["error"], too_much
    assert too_much["allowance_Nm"] > 0 and rig.loop.update.excitation is None
    reply = rig.daemon.requests.handle({"cmd": "excite", "seconds": 1.0, "deadline_s": deadline})
    assert reply["ok"], reply
    assert "PRBS for 1000 cycles" in reply["message"]
    while time.monotonic() < deadline and not rig.loop.update.excitation.status()["ended"]:
        time.sleep(0.05)
    rig.stop.set()
    runner.join(timeout=120)
    assert rig.loop.status()["excitation"]["ended"] == "done: 1000 cycles", (
        "not done within 60 s of wall time", rig.loop.status()["excitation"])
    assert any(e.startswith("excitation: ") for e in rig.daemon.events)
