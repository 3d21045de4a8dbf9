"""The cycle's decision from its readings, with no I/O (DESIGN.md §3, step 4).

estimate → control law → supervisor: the interlocks' motion inputs, x̂, x'Px, u = K x̂
(plus an identification's excitation and the deadzone's inverse; zero without both fresh
replies), the supervisor's update, and the controlword toward its target. Plain floats
throughout; the unit tests drive it with Readings, no bus.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rtctl.design.estimator_model import PAPER_ESTIMATOR, EstimatorSpec
from rtctl.runtime.estimator import Estimator, Observer, make_estimator
from rtctl.runtime.excitation import Excitation
from rtctl.runtime.supervisor import Slots, Supervisor, TimingLimits
from rtctl.vocabulary import Mode
from rtctl_drivers import cia402
from rtctl_drivers.rig import Reading
from rtctl_drivers.units import Units


@dataclass(frozen=True)
class ActiveGains:
    """What u = K x̂ and the capture window need, as flat float tuples for the hot path, and
    the estimator that x̂ comes from (the one these gains were certified with)."""

    K: tuple[float, ...]
    P: tuple[float, ...]
    tau_inv: float
    version: int
    id: str
    estimator: EstimatorSpec = PAPER_ESTIMATOR
    # The supervisor's stale_cycles and overrun_streak with these gains (None: its own).
    limits: TimingLimits | None = None

    @classmethod
    def of(cls, K: np.ndarray, P: np.ndarray, tau_inv: float, version: int, gid: str,
           estimator: EstimatorSpec = PAPER_ESTIMATOR, limits: TimingLimits | None = None
           ) -> ActiveGains:
        return cls(tuple(float(v) for v in np.ravel(K)), tuple(float(v) for v in np.ravel(P)),
                   float(tau_inv), version, gid, estimator, limits)


# Two SYNCs can come close together after a late cycle: one count over 20 µs would look
# like 30 rad/s. The implausibility check sees the motion beyond this many counts, over at
# least one period.
QUANTIZATION_ALLOWANCE_COUNTS = 2


class Update:
    """Readings in, (torque N*m, controlword) out; `slots` holds what the supervisor saw.

    `period_s` is the plant period (s); `gains` may be swapped between cycles, and with
    them the estimator, which goes on from the old one's x̂.
    """

    def __init__(self, *, units: Units, period_s: float, gains: ActiveGains,
                 supervisor: Supervisor, deadzone_compensation_Nm: float = 0.0) -> None:
        self.units = units
        self.compensation = deadzone_compensation_Nm  # [control]'s: u + it·sign(u) out
        self.period = period_s
        self._gains = gains
        self.estimator: Estimator | Observer = make_estimator(gains.estimator, period_s)
        self.sup = supervisor
        self._apply_limits(gains)
        self.slots = Slots()
        self.excitation: Excitation | None = None  # `rtctl identify --excite`'s
        self._primed = False  # both devices have answered at least once
        # Each device's last reply: position (m or rad), plant time (s).
        self._last_cart: tuple[float, float] | None = None
        self._last_stick: tuple[float, float] | None = None

    @property
    def gains(self) -> ActiveGains:
        return self._gains

    @gains.setter
    def gains(self, new: ActiveGains) -> None:
        if new.estimator != self._gains.estimator:
            old, self.estimator = self.estimator, make_estimator(new.estimator, self.period)
            if self._primed:
                self.estimator.seed(*old.handover())
        self._apply_limits(new)
        self._gains = new

    def _apply_limits(self, gains: ActiveGains) -> None:
        if gains.limits is not None:
            self.sup.stale_cycles = gains.limits.stale_cycles
            self.sup.overrun_streak = gains.limits.overrun_streak

    def __call__(self, r: Reading, heartbeat_age_s: float, emcy_count: int,
                 late_streak: int) -> tuple[float, int]:
        s = self.slots
        self._motion(r)
        s.drive_missing = 0 if r.got_drive else s.drive_missing + 1
        s.encoder_missing = 0 if r.got_encoder else s.encoder_missing + 1
        # A missing reading is held by the estimator, while the interlock counts it as
        # missing; stale (it has stopped the drive), it is no estimate: the model's unstable
        # pole took an observer's x̂ to inf within 2 min of a lost encoder, for good. Then,
        # and until both devices have answered once, it starts afresh from a cycle with both.
        if not self._primed or self.sup.stale(s):
            self.estimator.reset()
            self._primed = self._last_cart is not None and self._last_stick is not None
        # The supervisor's torque is still last cycle's: the command sent then.
        est = self.estimator
        t_cart, t_stick = ((r.cart_due_t, r.stick_due_t) if est.ON_SCHEDULE
                           else (r.cart_t, r.stick_t))
        x = est.update(r.cart_m if r.got_drive else None,
                       r.stick_rad if r.got_encoder else None, t_cart, t_stick,
                       self._applied(self.sup.torque_Nm))
        K, P = self.gains.K, self.gains.P
        xPx = 0.0
        for i in range(4):
            row = 4 * i
            xPx += x[i] * (P[row] * x[0] + P[row + 1] * x[1] + P[row + 2] * x[2]
                           + P[row + 3] * x[3])
        e = (self.excitation.torque(self.sup.mode == Mode.RUNNING, xPx)
             if self.excitation is not None else 0.0)
        u = K[0] * x[0] + K[1] * x[1] + K[2] * x[2] + K[3] * x[3] + e
        if self.compensation and u:
            u += math.copysign(self.compensation, u)  # the deadzone's inverse
        if not (r.got_drive and r.got_encoder):
            # No whole fresh state, no torque: a half state or a held torque does worse
            # (DESIGN.md §3 has the runs); past stale_cycles the supervisor stops the drive.
            u = e = 0.0
        s.xc, s.xc_dot, s.theta, s.xPx, s.u, s.excitation_Nm = x[0], x[1], x[2], xPx, u, e
        s.innovation_m, s.innovation_rad = est.innovation_m, est.innovation_rad
        s.torque_actual_Nm, s.torque_reported = r.torque_actual_Nm, r.got_drive
        s.statusword = r.statusword
        s.heartbeat_age_s = heartbeat_age_s
        s.emcy_count = emcy_count
        s.late_streak = late_streak
        self.sup.update(s)
        return self.sup.torque_Nm, cia402.controlword_toward(r.statusword, self.sup.target)

    def _applied(self, torque_Nm: float) -> float:
        """What the drive applies of a command, the compensated deadzone taken out again:
        the torque the estimator's model is driven by."""
        c = self.compensation
        if not c:
            return torque_Nm
        return math.copysign(max(abs(torque_Nm) - c, 0.0), torque_Nm)

    def _motion(self, r: Reading) -> None:
        """The implausibility check's speeds (zero for a device that did not answer)."""
        s, units, T = self.slots, self.units, self.period
        if r.got_drive:
            s.cart_speed_mps = apparent_speed(r.cart_m, r.cart_t, self._last_cart,
                                              units.cart_m_per_count, T, s.cart_speed_mps)
            self._last_cart = (r.cart_m, r.cart_t)
        else:
            s.cart_speed_mps = 0.0
        if r.got_encoder:
            s.stick_rate_radps = apparent_speed(r.stick_rad, r.stick_t, self._last_stick,
                                                units.stick_rad_per_count, T,
                                                s.stick_rate_radps)
            self._last_stick = (r.stick_rad, r.stick_t)
        else:
            s.stick_rate_radps = 0.0


def apparent_speed(y: float, t: float, last: tuple[float, float] | None, per_count: float,
                   period_s: float, unchanged: float) -> float:
    """|Δy| beyond the quantization allowance, over Δt (at least one period), since the
    device's last reply `last` = (y, t); `unchanged` where there is none earlier than t."""
    if last is None or t <= last[1]:
        return unchanged
    beyond = round(abs(y - last[0]) / per_count) - QUANTIZATION_ALLOWANCE_COUNTS
    return max(0, beyond) * per_count / max(t - last[1], period_s)
