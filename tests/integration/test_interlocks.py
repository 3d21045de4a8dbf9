"""One test per interlock of DESIGN.md §5 that the simulator can cause, each driven
through it (lockstep). The other two: OVERRUN on the host clock (test_realtime.py), and
DRIVE_NOT_ENABLED, a drive that ignores the enable, in tests/unit/test_update.py.

Each asserts the reaction in the RPDO of the cycle that detected it (the controlword and
torque the ring recorded for that cycle are the ones that went out), the latched FAULT
with its cause, and what reset does.
"""

from __future__ import annotations

import random

import numpy as np
import pytest

from rtctl.ring import FLAG_DRIVE_MISSING, FLAG_ENCODER_MISSING
from rtctl.vocabulary import Cause, Mode
from rtctl_drivers import cia402

from ..conftest import PAPER_GAINS

QUICK_STOP, DISABLE = cia402.CW_QUICK_STOP, cia402.CW_DISABLE_VOLTAGE


def first_fault(records: np.ndarray) -> int:
    faults = np.nonzero(records["mode"] == Mode.FAULT)[0]
    assert len(faults), "no fault"
    return int(faults[0])


def assert_reaction(records: np.ndarray, cause: Cause, controlword: int) -> int:
    i = first_fault(records)
    rec = records[i]
    assert Cause(int(rec["cause"])) == cause
    assert rec["controlword"] == controlword, hex(int(rec["controlword"]))
    assert rec["torque_cmd_Nm"] == 0.0
    assert records[i - 1]["mode"] in (Mode.ARMED, Mode.RUNNING)
    assert (records["mode"][i:] == Mode.FAULT).all()  # latched
    return i


def running(rig, cycles: int = 200):
    assert rig.request("arm")["ok"]
    records = rig.run(cycles)
    assert records["mode"][-1] == Mode.RUNNING
    return records


def test_soft_track_limit_quick_stops(rig_factory):
    # The cart encoder slips 2 mm further left each cycle (2 m/s, a speed the rig can
    # have): the soft limit trips, on the predicted stop, before the reading gets there.
    rig = rig_factory(faults=["jump@0.2:node=drive,counts=-30000,over_s=0.03"])
    running(rig)
    records = rig.run(100)
    assert_reaction(records, Cause.SOFT_TRACK, QUICK_STOP)
    assert rig.request("reset")["ok"] is False  # |x_c| still beyond the soft limit


def test_hard_track_limit_disables(rig_factory):
    # Soft limit moved next to the hard one, so the hard limit is what trips.
    faults = [f"jump@{0.05 + 0.001 * i:.4f}:node=drive,counts=-1400" for i in range(4)]
    rig = rig_factory(faults=faults, x0=(-0.14, 0.0, 0.0, 0.0), sim={"platform_scale": 0.0},
                      supervisor={"soft_track_m": 0.1449, "soft_track_decel_mps2": 1e6})
    assert rig.request("arm")["ok"]
    records = rig.run(100)
    assert_reaction(records, Cause.HARD_TRACK, DISABLE)
    assert abs(records[first_fault(records)]["x_c_m"]) >= 0.145


def test_stick_angle_disables(rig_factory):
    rig = rig_factory(x0=(0.0, 0.0, 0.3, 0.0))  # released tilted, outside any capture
    assert rig.request("arm")["ok"]
    records = rig.run(400)
    i = assert_reaction(records, Cause.STICK_ANGLE, DISABLE)
    assert abs(records[i]["theta_rad"]) >= 0.35
    reply = rig.request("reset")
    assert not reply["ok"] and "STICK_ANGLE persists" in reply["error"]


def test_one_missing_encoder_tpdo_is_held_and_counted(rig_factory):
    rig = rig_factory(faults=("drop@0.1:count=1",))
    records = running(rig, 300)
    assert (records["mode"][-100:] == Mode.RUNNING).all()
    assert rig.loop.stats.encoder_missing == 1


def test_a_burst_of_missing_encoder_tpdos_zeroes_the_torque_and_keeps_the_balance(rig_factory):
    # Fifteen misses in a row under a stale limit of 20 (a slowed guest's kind of
    # tolerance). Fed back, a fresh cart with a frozen stick is a loop of the cart alone,
    # which K makes unstable: the cart ran away to the soft limit within 12 misses. No
    # fresh state, no torque: the stick hardly moves in 15 ms.
    # 15 lost in a row is past the timing certificate: waived, to see the rule alone.
    rig = rig_factory(faults=("drop@0.3:count=15",),
                      supervisor={"stale_cycles": 20, "waive_timing_certificate": True})
    records = running(rig, 600)
    assert (records["mode"][-300:] == Mode.RUNNING).all()
    missing = np.nonzero(records["flags"] & FLAG_ENCODER_MISSING)[0]
    assert len(missing) == 15 and (np.diff(missing) == 1).all()
    assert (records["torque_cmd_Nm"][missing] == 0.0).all()
    assert np.abs(records["xdot_c_mps"][missing]).max() < 0.1


def test_encoder_stale_quick_stops_and_reset_works_once_it_is_back(rig_factory):
    rig = rig_factory(faults=("drop@0.1:count=12",))
    stale = rig.loop.sup.stale_cycles  # the gains' timing certificate's: 9
    running(rig, 90)
    records = rig.run(30)
    i = assert_reaction(records, Cause.ENCODER_STALE, QUICK_STOP)
    assert (records["flags"][i - stale + 1:i + 1] & 2).all()  # stale_cycles misses in a row
    assert not records["flags"][i - stale] & 2
    records = rig.run(20)  # the encoder answers again
    assert rig.request("reset")["ok"]
    records = rig.run(5)
    assert records["mode"][-1] == Mode.IDLE


OBSERVER_GAINS = PAPER_GAINS.parent / "paper-observer.json"


def lost_device(seed: int) -> tuple[str, int, float]:
    """A drawn outage: which device, how many replies in a row (past any stale limit, up
    to 2.5 s), from when (s)."""
    r = random.Random(seed)
    return r.choice(["drive", "encoder"]), r.randint(20, 2500), round(r.uniform(0.1, 0.5), 3)


@pytest.mark.parametrize("gains", [PAPER_GAINS, OBSERVER_GAINS], ids=["differences", "observer"])
@pytest.mark.parametrize("seed", range(3))
def test_a_device_lost_for_seconds_leaves_the_estimate_where_the_rig_is(rig_factory, gains,
                                                                         seed):
    """Stale, a device's readings are no longer held: the estimate stands where they left
    it, and starts afresh from both once they come back (predicted on, an observer's x̂
    grew 6 e-folds a second and reached inf within 2 min, for good)."""
    node, count, at = lost_device(seed)
    rig = rig_factory(gains=gains, faults=(f"drop@{at}:node={node},count={count}",))
    assert rig.request("arm")["ok"]
    records = rig.run(4000)
    assert Cause(int(records["cause"][-1])) == Cause.ENCODER_STALE
    x = np.column_stack([records[k] for k in ("x_c_m", "xdot_c_mps", "theta_rad",
                                              "thetadot_radps")])
    assert np.isfinite(x).all()
    what = f"{node} lost for {count} cycles from {at} s"
    # Within the end stops and a fallen stick, and the observer's overshoot as one lands.
    assert np.abs(x[:, 0]).max() < 0.2, f"{what}: x_c^ beyond the end stops"
    assert np.abs(x[:, 2]).max() < 2.0, f"{what}: theta^ beyond a fallen stick"
    back = records[-500:]  # both devices answer again
    assert not (back["flags"] & (FLAG_DRIVE_MISSING | FLAG_ENCODER_MISSING)).any()
    assert np.abs(back["x_c_m"] - back["x_c_measured_m"]).max() < 1e-3, what
    assert np.abs(back["theta_rad"] - back["theta_measured_rad"]).max() < 0.02, what


def test_encoder_implausible_jump_quick_stops(rig_factory):
    rig = rig_factory(faults=("jump@0.15:counts=200",))  # 0.126 rad in one period
    running(rig, 100)
    records = rig.run(100)
    assert_reaction(records, Cause.ENCODER_IMPLAUSIBLE, QUICK_STOP)


def test_drive_fault_disables_and_reset_clears_it(rig_factory):
    rig = rig_factory(faults=("drive_fault@0.15:code=0x2310,duration_s=0.02",))
    running(rig, 100)
    records = rig.run(100)
    assert_reaction(records, Cause.DRIVE_FAULT, DISABLE)
    assert rig.request("reset")["ok"]
    records = rig.run(20)
    # The fault reset (bit 7) went to the drive, and the drive left FAULT: IDLE again.
    assert (records["controlword"][-20:] == cia402.CW_FAULT_RESET).any()
    assert records["mode"][-1] == Mode.IDLE
    assert rig.sim.drive.power == "READY TO SWITCH ON"


def test_drive_heartbeat_lost_disables(rig_factory):
    rig = rig_factory(faults=("drive_silent@0.15:frames=heartbeat",))
    running(rig, 100)
    records = rig.run(600)
    i = assert_reaction(records, Cause.HEARTBEAT_LOST, DISABLE)
    # Heartbeat 100 ms, timeout 300 ms after the last one, which came 0–100 ms before
    # the silence began.
    assert 0.2 <= records[i]["t_s"] - 0.15 <= 0.35
    assert not rig.request("reset")["ok"]


def test_emcy_quick_stops(rig_factory):
    rig = rig_factory(faults=("emcy@0.15:code=0x4210",))
    running(rig, 100)
    records = rig.run(100)
    assert_reaction(records, Cause.EMCY, QUICK_STOP)
    assert rig.request("reset")["ok"]  # an EMCY is an event: nothing persists


def test_after_a_catch_the_rig_is_reset_and_rearmed(rig_factory):
    # An EMCY quick-stops the drive and the stick falls; the lab's hand puts it back.
    rig = rig_factory(faults=("emcy@0.15:code=0x4210", "catch@1.5"))
    running(rig, 100)
    rig.run(1500)
    assert rig.sim.fallen is False and rig.sim.held
    assert rig.request("reset")["ok"]
    rig.run(20)  # the fault reset goes out; the drive leaves FAULT
    records = running(rig, 3000)
    assert not rig.sim.fallen and not rig.sim.crashed
    last = records[-1000:]
    assert (last["mode"] == Mode.RUNNING).all() and np.abs(last["x_c_m"]).max() < 0.13


def test_leaving_the_certified_set_faults_when_it_persists(rig_factory):
    # Both encoders turn noisy (2 counts RMS): the estimate leaves x'Px <= 1 + margin, and
    # with a streak of 5 cycles configured, stays out long enough, while the cart stays
    # well inside the track.
    rig = rig_factory(faults=("parameter@0.2:name=encoder_noise_counts,value=2",),
                      supervisor={"certified_set_streak": 5})
    running(rig, 200)
    records = rig.run(2000)
    assert rig.loop.sup.left_set_events >= 1
    i = assert_reaction(records, Cause.LEFT_CERTIFIED_SET, QUICK_STOP)
    assert (records["xPx"][i - 4:i + 1] > 1.5).all()
    assert abs(records[i]["x_c_m"]) < 0.13


def test_a_request_that_timed_out_is_withdrawn_not_carried_out_later(rig_factory):
    rig = rig_factory()
    reply = rig.loop.request("arm", timeout=0.05)  # the loop is not cycling yet
    assert reply["ok"] is False and "withdrawn" in reply["error"]
    rig.run(50)
    assert rig.loop.sup.mode == Mode.IDLE


def test_stop_request_is_a_controlled_stop(rig_factory):
    rig = rig_factory()
    running(rig, 200)
    assert rig.request("stop")["ok"]
    records = rig.run(20)
    after = records[-20:]
    assert (after["torque_cmd_Nm"] == 0.0).all()
    assert after["controlword"][0] == cia402.CW_SHUTDOWN  # power stage off at once
    assert after["mode"][-1] == Mode.IDLE and rig.sim.drive.torque_Nm() == 0.0


def test_torque_is_clamped_to_the_limit_and_counted(rig_factory):
    # A daemon refuses gains whose certified set asks for more than its limit (K*: 7.2 of
    # 8 N*m), so the clamp, the last line once the state leaves that set, is lowered here.
    rig = rig_factory()
    rig.loop.sup.torque_limit_Nm = 1.5
    records = running(rig, 200)
    sent = records["torque_cmd_Nm"][records["mode"] == Mode.RUNNING]
    assert np.max(np.abs(sent)) == pytest.approx(1.5)
    assert rig.loop.sup.saturated_cycles > 0
    assert (records["flags"] & 8).any()


def test_a_drive_that_applies_less_than_it_is_sent_trips_torque_tracking(rig_factory):
    # Its I2t protection derates it to 0.5 N*m, below 0x6072: K* with finite differences
    # sends up to 2 N*m of chatter, which 0x6077 no longer follows.
    rig = rig_factory(faults=("derate@1.0:torque_Nm=0.5",))
    running(rig)
    records = rig.run(2000)
    i = assert_reaction(records, Cause.TORQUE_TRACKING, QUICK_STOP)
    assert abs(records[i - 1]["torque_actual_Nm"]) <= 0.5 + 1e-9
    assert "0x6077 reported" in rig.loop.sup.cause_figures


def test_an_end_stop_is_never_met_in_silence(rig_factory):
    # The cart rolls into the positive end stop while the daemon is IDLE (nothing else
    # would see it): the drive's limit switch, 2 mm before the stop, closes 0x60FD bit 1
    # and sends an EMCY, which latches a fault that names it.
    rig = rig_factory(sim={"hold_until_enabled": False, "platform_scale": 0.0},
                      x0=(0.14, 0.5, 0.0, 0.0))
    records = rig.run(100)
    i = first_fault(records)
    assert Cause(int(records[i]["cause"])) == Cause.EMCY
    assert records[i - 1]["mode"] == Mode.IDLE
    assert "EMCY 0xFF10 (error register 0x01) from the drive" in rig.loop.sup.cause_figures
    assert rig.daemon.devices.drive.node.sdo[0x60FD].raw == 0b10
    closed = [t for t, text in rig.sim.events if "positive limit switch closed" in text]
    hit = [t for t, text in rig.sim.events if "end stop" in text]
    assert closed and hit and closed[0] < hit[0], rig.sim.events
