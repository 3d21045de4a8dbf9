"""The supervisor alone: mode transitions, latching and reset, clamp, overrun."""

from __future__ import annotations

import pytest

from rtctl.config import SupervisorParams
from rtctl.runtime.supervisor import Request, Slots, Supervisor
from rtctl.vocabulary import Cause, Mode
from rtctl_drivers import cia402

ENABLED_SW, READY_SW, FAULT_SW = 0x1237, 0x0231, 0x0218


def sup() -> Supervisor:
    return Supervisor(SupervisorParams(), 1e-3, torque_limit_Nm=8.0)


def test_idle_arm_capture_run_stop():
    s, slots = sup(), Slots(statusword=READY_SW, xPx=0.5)
    s.update(slots)
    assert s.mode == Mode.IDLE and s.target == cia402.DISABLED and s.torque_Nm == 0
    assert s.request(Request.ARM, slots)[0]
    s.update(slots)
    assert s.mode == Mode.ARMED and s.target == cia402.ENABLED and s.torque_Nm == 0
    slots.statusword = ENABLED_SW
    slots.xPx = 1.2
    s.update(slots)
    assert s.mode == Mode.ARMED  # outside the capture window
    slots.xPx, slots.u = 0.9, 1.25
    s.update(slots)
    assert s.mode == Mode.RUNNING
    s.update(slots)
    assert s.torque_Nm == 1.25
    assert s.request(Request.STOP, slots)[0]
    s.update(slots)
    assert s.mode == Mode.STOPPING and s.torque_Nm == 0 and s.target == cia402.DISABLED
    slots.statusword = READY_SW
    s.update(slots)
    assert s.mode == Mode.IDLE


def running() -> tuple[Supervisor, Slots]:
    s, slots = sup(), Slots(statusword=ENABLED_SW, xPx=0.5)
    s.request(Request.ARM, slots)
    s.update(slots)
    s.update(slots)
    assert s.mode == Mode.RUNNING
    return s, slots


# Each trip, and the figure its event and status show (what it saw, with units).
@pytest.mark.parametrize(("change", "cause", "target", "figures"), [
    ({"xc": 0.131}, Cause.SOFT_TRACK, cia402.QUICK_STOP, "x_c +0.1310 m"),
    ({"xc": 0.12, "xc_dot": 1.2}, Cause.SOFT_TRACK, cia402.QUICK_STOP,  # stops past 0.13
     "x_c' +1.200 m/s: stops at +0.2640 m"),
    ({"xc": -0.146}, Cause.HARD_TRACK, cia402.DISABLE_NOW, "x_c -0.1460 m"),
    ({"theta": 0.36}, Cause.STICK_ANGLE, cia402.DISABLE_NOW, "theta +0.360 rad"),
    ({"encoder_missing": 3}, Cause.ENCODER_STALE, cia402.QUICK_STOP, "3 encoder TPDOs"),
    ({"cart_speed_mps": 4.0}, Cause.ENCODER_IMPLAUSIBLE, cia402.QUICK_STOP,
     "cart speed 4.00 m/s"),
    ({"stick_rate_radps": 31.0}, Cause.ENCODER_IMPLAUSIBLE, cia402.QUICK_STOP,
     "stick rate 31.0 rad/s"),
    ({"statusword": FAULT_SW}, Cause.DRIVE_FAULT, cia402.DISABLE_NOW, "statusword 0x0218"),
    ({"statusword": READY_SW}, Cause.DRIVE_FAULT, cia402.DISABLE_NOW,  # left OE by itself
     "statusword 0x0231"),
    ({"heartbeat_age_s": 0.31}, Cause.HEARTBEAT_LOST, cia402.DISABLE_NOW, "for 310 ms"),
    ({"emcy_count": 1}, Cause.EMCY, cia402.QUICK_STOP, ""),
    ({"late_streak": 5}, Cause.OVERRUN, cia402.QUICK_STOP, "5 late cycles in a row"),
])
def test_each_interlock_reacts_in_the_detecting_cycle(change, cause, target, figures):
    s, slots = running()
    for k, v in change.items():
        setattr(slots, k, v)
    s.update(slots)
    assert (s.mode, s.cause, s.target, s.torque_Nm) == (Mode.FAULT, cause, target, 0.0)
    assert figures in s.cause_figures and (figures or not s.cause_figures), s.cause_figures


def test_fault_latches_and_reset_waits_for_the_cause():
    s, slots = running()
    slots.theta = 0.5
    s.update(slots)
    slots.theta = 0.0
    s.update(slots)
    assert s.mode == Mode.FAULT  # latched although the cause is gone
    slots.theta = 0.4
    ok, why = s.request(Request.RESET, slots)
    assert not ok and "STICK_ANGLE persists" in why
    slots.theta = 0.0
    assert s.request(Request.RESET, slots)[0]
    s.update(slots)
    assert s.mode == Mode.IDLE and s.cause == Cause.NONE and s.cause_figures == ""


def test_a_stale_device_refuses_the_reset_until_it_answers_again_as_the_interlock_counts():
    s, slots = running()
    slots.encoder_missing = s.stale_cycles
    s.update(slots)
    assert s.cause == Cause.ENCODER_STALE
    ok, why = s.request(Request.RESET, slots)
    assert not ok and f"{s.stale_cycles} encoder TPDOs missing in a row" in why, why
    slots.encoder_missing = 1  # answering again, one reply missed in this cycle
    assert s.request(Request.RESET, slots)[0]


def test_one_late_cycle_or_one_miss_is_not_a_fault():
    s, slots = running()
    slots.late_streak, slots.encoder_missing = 4, 2
    s.update(slots)
    assert s.mode == Mode.RUNNING


def test_clamp_counts_saturation():
    s, slots = running()
    slots.u = -12.0
    s.update(slots)
    assert s.torque_Nm == -8.0 and s.saturated_cycles == 1


def test_leaving_the_set_is_an_event_then_a_fault():
    s, slots = running()
    slots.xPx = 1.6
    for _ in range(SupervisorParams().certified_set_streak - 1):
        s.update(slots)
    assert s.mode == Mode.RUNNING and s.left_set_events == 1
    s.update(slots)
    assert s.cause == Cause.LEFT_CERTIFIED_SET


def test_arm_refused_outside_idle():
    s, slots = running()
    ok, why = s.request(Request.ARM, slots)
    assert not ok and "RUNNING" in why


@pytest.mark.parametrize(("slot", "limit", "figure"), [
    ("innovation_rad", SupervisorParams().mismatch_stick_rad, "stick +0.0061 rad"),
    ("innovation_m", SupervisorParams().mismatch_cart_m, "cart +0.0366 mm")])
def test_model_mismatch_is_a_persistent_innovation_not_one_step(slot, limit, figure):
    p = SupervisorParams()
    s, slots = running()
    # One reading far off (a step the observer recovers from): its mean, 3 times the limit,
    # falls back under it within 11 cycles, short of the streak.
    setattr(slots, slot, 10 * p.mismatch_window_cycles * 0.3 * limit)
    s.update(slots)
    setattr(slots, slot, 0.0)
    for _ in range(50):
        s.update(slots)
    assert s.mode == Mode.RUNNING
    setattr(slots, slot, 1.25 * limit)  # 1.25 times the limit, cycle after cycle
    cycles = 0
    while s.mode == Mode.RUNNING:
        s.update(slots)
        cycles += 1
    # Its mean 1.25 (1 - 0.9^k) times the limit: over it from cycle 16, then the streak.
    assert s.cause == Cause.MODEL_MISMATCH and s.target == cia402.QUICK_STOP
    assert cycles == 16 + p.mismatch_streak_cycles - 1, cycles
    assert figure in s.cause_figures and "20 cycles in a row" in s.cause_figures, (
        s.cause_figures)


def test_the_arm_starts_the_innovations_mean_afresh():
    s, slots = running()
    slots.innovation_m = 2.5e-5  # under the cart's 3e-5 m, its mean creeping up to it
    for _ in range(100):
        s.update(slots)
    assert s.mode == Mode.RUNNING and s.mismatch_m > 2e-5
    s.request(Request.STOP, slots)
    slots.statusword = READY_SW
    s.update(slots)
    s.update(slots)
    assert s.mode == Mode.IDLE
    slots.statusword, slots.innovation_m = ENABLED_SW, 0.0
    s.request(Request.ARM, slots)
    assert s.mismatch_m == 0.0


def test_torque_tracking_trips_on_a_streak_of_0x6077_off_the_torque_sent():
    p = SupervisorParams()
    s, slots = running()
    slots.u, slots.torque_reported = 1.0, True
    s.update(slots)  # sends 1 N*m; the drive applies it from the next SYNC
    slots.torque_actual_Nm = 1.0 - 0.5 * p.torque_tracking_Nm  # within the tolerance
    for _ in range(3 * p.torque_tracking_cycles):
        s.update(slots)
    assert s.mode == Mode.RUNNING
    slots.torque_actual_Nm = 0.4  # derated: it applies less than it is sent
    for _ in range(p.torque_tracking_cycles - 2):
        s.update(slots)
    slots.torque_reported = False  # no reply: counts neither way
    s.update(slots)
    slots.torque_reported = True
    s.update(slots)
    assert s.mode == Mode.RUNNING
    s.update(slots)
    assert s.cause == Cause.TORQUE_TRACKING and s.target == cia402.QUICK_STOP
    assert "0x6077 reported +0.400 N*m against +1.000 N*m sent, 20 cycles" in s.cause_figures
