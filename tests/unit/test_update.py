"""The cycle's update as a pure step: Readings in, (torque, controlword) out, no bus.

The drive's statusword says OPERATION ENABLED throughout; the cart and the stick stand
still near zero unless a test moves them, so x'Px stays below 1 and arming captures at once.
"""

from __future__ import annotations

import numpy as np
import pytest

from rtctl.config import PlantParams, SensorParams, SupervisorParams
from rtctl.design.estimator_model import PAPER_ESTIMATOR
from rtctl.driver_setup import driver_units
from rtctl.runtime.supervisor import Request, Supervisor
from rtctl.runtime.update import ActiveGains, Update
from rtctl.vocabulary import Cause, Mode
from rtctl_drivers import cia402
from rtctl_drivers.rig import Reading

T = 1e-3
UNITS = driver_units(SensorParams(), PlantParams())
ENABLED_SW = cia402.STATUS_BITS[cia402.PowerState.ENABLED] | 0x0200
K = np.array([2.0, 3.0, 5.0, 0.7])  # |K x| stays below the 3 N*m limit here


def make_update(compensation_Nm: float = 0.0, estimator=PAPER_ESTIMATOR) -> Update:
    return Update(units=UNITS, period_s=T,
                  gains=ActiveGains.of(K, 1e-3 * np.eye(4), 0.1, 1, "test", estimator),
                  supervisor=Supervisor(SupervisorParams(), T, 3.0),
                  deadzone_compensation_Nm=compensation_Nm)


def reading(k: int, cart_counts: int | None, stick_counts: int | None,
            sw: int = ENABLED_SW) -> Reading:
    """Cycle k's replies; None: that device's reply is missing (the fields hold the last)."""
    r = Reading()
    r.statusword = sw
    r.got_drive, r.got_encoder = cart_counts is not None, stick_counts is not None
    if cart_counts is not None:
        r.cart_m, r.cart_t = UNITS.cart_m(cart_counts), k * T
    if stick_counts is not None:
        r.stick_rad, r.stick_t = UNITS.stick_rad(stick_counts), k * T
    return r


def step(u: Update, r: Reading) -> tuple[float, int]:
    return u(r, heartbeat_age_s=0.0, emcy_count=0, late_streak=0)


def running(u: Update) -> None:
    assert u.sup.request(Request.ARM, u.slots)[0]
    for k in range(3):
        step(u, reading(k, 0, 0))
    assert u.sup.mode == Mode.RUNNING, u.sup.cause


def test_torque_is_k_times_the_estimate_from_finite_differences():
    u = make_update()
    running(u)
    step(u, reading(3, 0, 0))
    torque, cw = step(u, reading(4, 1, 1))  # one count each, over one period
    dx, dth = UNITS.cart_m(1) - UNITS.cart_m(0), UNITS.stick_rad(1) - UNITS.stick_rad(0)
    x = np.array([UNITS.cart_m(1), dx / T, UNITS.stick_rad(1), dth / T])
    assert torque == pytest.approx(float(K @ x))
    assert cw == cia402.CW_ENABLE and u.slots.u == pytest.approx(torque)


@pytest.mark.parametrize("counts", [5, -5, 20, -20])
def test_the_deadzone_s_inverse_adds_its_torque_in_u_s_sign_and_the_estimator_sees_it_not(
        counts):
    """u + δ̂·sign(u) is commanded; the estimator is driven by the command with δ̂ taken out
    again (what the drive applies through its deadzone), so the same readings give the same
    x̂ with and without it (the observer's, which the torque drives)."""
    from rtctl.config import RigConfig
    from rtctl.design.plant import rig_polytope
    from rtctl.design.workflow import design_estimator

    cfg = RigConfig()
    observer = design_estimator(cfg, rig_polytope(cfg), "observer")
    plain, inverted = make_update(0.0, observer), make_update(0.05, observer)

    def on_schedule(k: int, n: int) -> Reading:
        r = reading(k, n, n)
        r.cart_due_t = r.stick_due_t = k * T  # the SYNC each answers, as the observer reads
        return r

    for u in (plain, inverted):
        assert u.sup.request(Request.ARM, u.slots)[0]
    for k in range(10):
        torques = [step(u, on_schedule(k, counts * k // 3))[0] for u in (plain, inverted)]
        if torques[0]:
            assert torques[1] == pytest.approx(torques[0] + np.sign(torques[0]) * 0.05)
        assert inverted.slots.xc_dot == pytest.approx(plain.slots.xc_dot, rel=1e-9, abs=1e-15)
        assert inverted.slots.theta == pytest.approx(plain.slots.theta, rel=1e-9, abs=1e-15)
    assert plain.sup.mode == inverted.sup.mode == Mode.RUNNING
    assert abs(torques[0]) > 0.01 and abs(plain.slots.xc_dot) > 0, torques


def test_no_torque_stays_no_torque_with_the_inverse():
    u = make_update(0.05)
    running(u)
    step(u, reading(3, 0, 0))
    torque, _ = step(u, reading(4, 0, 0))  # at rest, upright: K x̂ = 0
    assert torque == 0.0 and u.slots.u == 0.0


def test_a_cycle_without_both_fresh_replies_commands_zero_torque():
    u = make_update()
    running(u)
    step(u, reading(3, 0, 0))
    torque, _ = step(u, reading(4, 1, None))  # the encoder's reply is missing
    assert u.slots.u == 0.0 and torque == 0.0
    assert u.slots.encoder_missing == 1 and u.sup.mode == Mode.RUNNING


def test_a_jump_no_motion_makes_trips_the_implausibility_interlock():
    u = make_update()
    running(u)
    step(u, reading(3, 0, 0))
    jump = int(SupervisorParams().max_cart_speed_mps * T / UNITS.cart_m_per_count) + 10
    torque, _ = step(u, reading(4, jump, 0))
    assert u.sup.cause == Cause.ENCODER_IMPLAUSIBLE and torque == 0.0


def test_two_counts_of_quantization_between_close_syncs_are_not_motion():
    u = make_update()
    step(u, reading(0, 0, 0))
    r = reading(0, 2, 2)
    r.cart_t = r.stick_t = 20e-6  # 20 us later: two counts would look like a sprint
    step(u, r)
    assert u.slots.cart_speed_mps == 0.0 and u.slots.stick_rate_radps == 0.0
    assert u.sup.cause == Cause.NONE


def test_armed_the_controlword_walks_the_drive_toward_operation_enabled():
    u = make_update()
    assert u.sup.request(Request.ARM, u.slots)[0]
    disabled = cia402.STATUS_BITS[cia402.PowerState.SWITCH_ON_DISABLED]
    _, cw = step(u, reading(0, 0, 0, sw=disabled))
    assert cw == cia402.CW_SHUTDOWN and u.sup.mode == Mode.ARMED


def test_a_drive_that_never_enables_once_armed_trips_drive_not_enabled():
    u = make_update()
    assert u.sup.request(Request.ARM, u.slots)[0]
    ready = cia402.STATUS_BITS[cia402.PowerState.READY]  # it hears the enable, ignores it
    for k in range(u.sup.ARM_TIMEOUT_CYCLES):
        torque, _ = step(u, reading(k, 0, 0, sw=ready))
        assert torque == 0.0
        assert u.sup.mode == Mode.ARMED, f"cycle {k}: {u.sup.mode.name} {u.sup.cause.name}"
    torque, cw = step(u, reading(u.sup.ARM_TIMEOUT_CYCLES, 0, 0, sw=ready))
    assert u.sup.cause == Cause.DRIVE_NOT_ENABLED and torque == 0.0
    assert cw == cia402.CW_QUICK_STOP
