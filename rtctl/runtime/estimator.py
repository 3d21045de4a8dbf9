"""Encoder readings (and the torque sent) → state estimate x̂ = [x_c, ẋ_c, θ, θ̇].

`Estimator`: positions as measured; velocities by the paper's backward finite difference,
or by a first-order filtered derivative that trades a little phase for less torque chatter
from encoder quantization. `Observer`: the gain file's steady-state Kalman filter, which
predicts with the torque sent and corrects with the encoders. Each is also a linear system
(`rtctl.design.estimator_model`), so that certify checks the sampled loop with the
estimator the daemon really runs.
"""

from __future__ import annotations

import math

from rtctl.config import EstimatorKind
from rtctl.design.estimator_model import EstimatorSpec, ObserverGain, linear_estimator


class Channel:
    """One encoder: position as read, velocity by difference over the real elapsed time."""

    __slots__ = ("cutoff_hz", "filtered", "last_t", "last_y", "min_dt", "t", "v", "y")

    def __init__(self, filtered: bool, cutoff_hz: float, min_dt: float) -> None:
        self.filtered = filtered
        self.cutoff_hz = cutoff_hz
        self.min_dt = min_dt
        self.y = self.v = 0.0
        self.t = 0.0  # the sample time of y
        self.last_y: float | None = None
        self.last_t = 0.0

    def update(self, y: float, t: float) -> None:
        self.t = t
        if self.last_y is None or t <= self.last_t:
            self.y, self.v, self.last_y, self.last_t = y, 0.0, y, t
            return
        dt = t - self.last_t
        if dt < self.min_dt:
            # Two SYNCs close together (a late cycle, then one on time): the device sampled
            # when each SYNC reached it, a little after the stamp, and over so short a gap
            # that jitter is most of the difference (x10 velocities seen under load). The
            # position is taken; the velocity waits for a gap of a period.
            self.y = y
            return
        v = (y - self.last_y) / dt
        if self.filtered:
            a = math.exp(-2 * math.pi * self.cutoff_hz * dt)
            v = a * self.v + (1 - a) * v
        self.y, self.v, self.last_y, self.last_t = y, v, y, t


class Estimator:
    """The difference estimators in plain floats, for the loop.

    Each reading is differenced against the last one that arrived, over the time between
    the SYNCs they answer: a missing reading holds the estimate (position and velocity) instead of
    producing a zero and then a doubled velocity, and a late SYNC does not scale the
    velocity by the jitter; a reading less than half a period after the last one updates
    the position only. On even SYNCs with no misses this is exactly `linear_estimator`,
    which is what certify checks.
    """

    # Differences over the real time between samples: each reading's own plant time.
    ON_SCHEDULE = False
    # No model, no prediction of a reading: nothing for the model-mismatch interlock.
    PREDICTS = False
    innovation_m = innovation_rad = 0.0

    def __init__(self, kind: str, period_s: float, cutoff_hz: float = 50.0) -> None:
        linear_estimator(EstimatorSpec(kind, cutoff_hz), period_s)  # validates kind
        filtered = kind == EstimatorKind.FILTERED
        self.cart = Channel(filtered, cutoff_hz, 0.5 * period_s)
        self.stick = Channel(filtered, cutoff_hz, 0.5 * period_s)
        self.x = [0.0, 0.0, 0.0, 0.0]
        self._u_applied = 0.0  # the torque (N*m) the drive applies after the newest reading

    def reset(self) -> None:
        """Forget the past: the next readings start afresh (zero velocity)."""
        for ch in (self.cart, self.stick):
            ch.last_y = None
            ch.v = 0.0

    def handover(self) -> tuple[list[float], float, float]:
        """For a gain swap that changes the estimator: the state at the newest reading's
        plant time (positions as read), that time (s), and the torque (N*m) applied from
        then until the next SYNC."""
        return list(self.x), max(self.cart.t, self.stick.t), self._u_applied

    def seed(self, x: list[float], t: float, u_applied_Nm: float) -> None:
        """Go on from another estimator's `handover`: its positions are the last readings,
        its velocities the last velocities (the torque is not used here)."""
        for ch, y, v in ((self.cart, x[0], x[1]), (self.stick, x[2], x[3])):
            ch.y, ch.v, ch.last_y, ch.last_t, ch.t = y, v, y, t, t
        self.x[:] = x

    def update(self, xc: float | None, th: float | None, t_cart: float, t_stick: float,
               u_sent_Nm: float) -> list[float]:
        """This cycle's readings (None: missing, held), each sampled at the time (s) of the
        SYNC its reply answers; the torque sent last cycle (N*m) is only kept for a
        handover."""
        self._u_applied = u_sent_Nm
        if xc is not None:
            self.cart.update(xc, t_cart)
        if th is not None:
            self.stick.update(th, t_stick)
        x = self.x
        x[0], x[1], x[2], x[3] = self.cart.y, self.cart.v, self.stick.y, self.stick.v
        return x


class Observer:
    """The steady-state Kalman filter of the gain file, in plain floats.

    x̂ is the prediction for the next SYNC, when this cycle's command takes effect. Each
    cycle: correct the prediction with each reading that answers a newer SYNC than the last
    one used (first predicting through any SYNCs skipped in between, counted on the SYNCs'
    own times, with the torque the drive held through them); then predict one period on
    with the torque the drive now applies (sent last cycle). A missing reading, one
    answering an older SYNC, or one older than the SYNC x̂ predicts for (a reply that came
    a cycle or more late) corrects nothing. On even SYNCs with no misses this is exactly
    `linear_estimator`.

    Its times are the SYNCs' slots on the schedule, not their samples' own: a model
    stepped once per period counts periods, and a late SYNC (sampled up to a period after
    its slot, the next one on time) is still one period from each neighbour. Counted on the
    sample times instead, such a pair looked like one SYNC and x̂ ran away. The loop never
    sends a SYNC more than a period after its slot (`ControlLoop._wait`).
    """

    ON_SCHEDULE = True
    PREDICTS = True

    def __init__(self, gain: ObserverGain, period_s: float) -> None:
        if abs(gain.rate_hz * period_s - 1.0) > 1e-9:
            raise ValueError(f"the observer was designed for {gain.rate_hz:g} Hz; this loop "
                             f"runs at {1 / period_s:g} Hz")
        self.A = tuple(v for row in gain.A for v in row)
        self.B = gain.B
        self.L = tuple(v for row in gain.L for v in row)  # row-major (4, 2)
        self.period = period_s
        self.x = [0.0, 0.0, 0.0, 0.0]
        self._started = False
        self._anchor = 0.0  # the plant time (s) of the SYNC the last used reading answers
        self._steps = 0  # predictions made since that SYNC
        # For a handover: the corrected state at that SYNC (positions as read), and the
        # torque applied from then on.
        self._at_anchor = [0.0, 0.0, 0.0, 0.0]
        self._u_applied = 0.0
        # This cycle's innovations y − C x̂⁻ (m, rad): 0 where no reading corrected x̂.
        self.innovation_m = self.innovation_rad = 0.0

    def reset(self) -> None:
        """Forget the past: the next cycle with both readings starts afresh (zero velocity)."""
        self._started = False

    def handover(self) -> tuple[list[float], float, float]:
        """As `Estimator.handover`: state at the newest reading, its time, the torque."""
        return list(self._at_anchor), self._anchor, self._u_applied

    def seed(self, x: list[float], t: float, u_applied_Nm: float) -> None:
        """Go on from another estimator's `handover`: the state at plant time t, the drive
        applying u_applied_Nm (N*m) until the next SYNC."""
        self.x[:] = x
        self._at_anchor[:] = x
        self._anchor, self._steps, self._started = t, 0, True
        self._u_applied = u_applied_Nm
        self._predict(u_applied_Nm)

    def update(self, xc: float | None, th: float | None, t_cart: float, t_stick: float,
               u_sent_Nm: float) -> list[float]:
        """This cycle's readings (None: missing) at the plant times (s) of the SYNCs they
        answer, and the torque (N*m) sent last cycle, which the drive applies now."""
        x, T = self.x, self.period
        # Through SYNCs that never went out the drive held what it latched at the last one.
        held, self._u_applied = self._u_applied, u_sent_Nm
        if not self._started:
            if xc is None or th is None:
                return x
            x[0], x[1], x[2], x[3] = xc, 0.0, th, 0.0
            self._anchor, self._steps, self._started = max(t_cart, t_stick) - T, 1, True
        newer = self._anchor + 0.25 * T  # a later SYNC than the last used
        new_c = xc is not None and t_cart > newer
        new_s = th is not None and t_stick > newer
        dc = ds = 0.0
        self.innovation_m = self.innovation_rad = 0.0
        newest = max(t_cart if new_c else newer, t_stick if new_s else newer)
        # SYNCs skipped since the last prediction (> 0), or how far the reading lags the
        # SYNC x̂ is for (< 0: a reply late past its own cycle). Corrected with such a
        # reading x̂ would go on a period ahead of its bookkeeping for good, and each late
        # reply one more: lost instead, as the timing certificate counts it.
        skipped = round((newest - self._anchor) / T) - self._steps
        if (new_c or new_s) and skipped >= 0:
            for _ in range(skipped):
                self._predict(held)
            self._anchor, self._steps = newest, 0
            # Only readings of that SYNC; both innovations against the prediction:
            # x̂ = x̂⁻ + L (y − C x̂⁻).
            use_c = new_c and newest - t_cart < 0.5 * T
            use_s = new_s and newest - t_stick < 0.5 * T
            if use_c:
                dc = xc - x[0]
            if use_s:
                ds = th - x[2]
            self.innovation_m, self.innovation_rad = dc, ds
            L = self.L
            x[0] += L[0] * dc + L[1] * ds
            x[1] += L[2] * dc + L[3] * ds
            x[2] += L[4] * dc + L[5] * ds
            x[3] += L[6] * dc + L[7] * ds
            h = self._at_anchor
            h[0], h[1], h[2], h[3] = xc if use_c else x[0], x[1], th if use_s else x[2], x[3]
        self._predict(u_sent_Nm)
        return x

    def _predict(self, u: float) -> None:
        """One period on, the drive applying u (N*m)."""
        x, A, B = self.x, self.A, self.B
        x0, x1, x2, x3 = x
        x[0] = A[0] * x0 + A[1] * x1 + A[2] * x2 + A[3] * x3 + B[0] * u
        x[1] = A[4] * x0 + A[5] * x1 + A[6] * x2 + A[7] * x3 + B[1] * u
        x[2] = A[8] * x0 + A[9] * x1 + A[10] * x2 + A[11] * x3 + B[2] * u
        x[3] = A[12] * x0 + A[13] * x1 + A[14] * x2 + A[15] * x3 + B[3] * u
        self._steps += 1


def make_estimator(spec: EstimatorSpec, period_s: float) -> Estimator | Observer:
    """The runtime estimator for a spec (a gain file's, or the config's)."""
    if spec.kind == EstimatorKind.OBSERVER:
        if spec.observer is None:
            raise ValueError("the observer needs its gains (a gain file's \"estimator\")")
        return Observer(spec.observer, period_s)
    return Estimator(spec.kind, period_s, spec.cutoff_hz)
