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

    def __init__(self, kind: str, period_s: float, cutoff_hz: float = 50.0) -> None:
        linear_estimator(EstimatorSpec(kind, cutoff_hz), period_s)  # validates kind
        filtered = kind == EstimatorKind.FILTERED
        self.cart = Channel(filtered, cutoff_hz, 0.5 * period_s)
        self.stick = Channel(filtered, cutoff_hz, 0.5 * period_s)
        self.x = [0.0, 0.0, 0.0, 0.0]

    @property
    def t(self) -> float:
        """The plant time (s) of the newest reading in x̂."""
        return max(self.cart.t, self.stick.t)

    def reset(self) -> None:
        """Forget the past: the next readings start afresh (zero velocity)."""
        for ch in (self.cart, self.stick):
            ch.last_y = None
            ch.v = 0.0

    def seed(self, x: list[float], t: float, u_applied_Nm: float) -> None:
        """Go on from another estimator's x̂ at plant time t (a gain swap that changes the
        estimator): its positions are the last readings, its velocities the last ones."""
        for ch, y, v in ((self.cart, x[0], x[1]), (self.stick, x[2], x[3])):
            ch.y, ch.v, ch.last_y, ch.last_t, ch.t = y, v, y, t, t
        self.x[:] = x

    def update(self, xc: float | None, th: float | None, t_cart: float, t_stick: float,
               u_sent_Nm: float) -> list[float]:
        """This cycle's readings (None: missing, held), each sampled at the time (s) of the
        SYNC its reply answers. The torque sent (N*m) is not used."""
        if xc is not None:
            self.cart.update(xc, t_cart)
        if th is not None:
            self.stick.update(th, t_stick)
        x = self.x
        x[0], x[1], x[2], x[3] = self.cart.y, self.cart.v, self.stick.y, self.stick.v
        return x


class Observer:
    """The steady-state Kalman filter of the gain file, in plain floats.

    It holds x̂ as the prediction for its time `t`. Each cycle: correct that prediction with
    each fresh reading that answers this cycle's SYNC (a missing reading, or one answering
    an older SYNC, corrects nothing); then predict one period on with the torque the drive
    now applies (sent last cycle). So x̂ is the state at the next SYNC, when this cycle's
    command takes effect. After skipped SYNCs it first predicts the periods in between. On
    even SYNCs with no misses this is exactly `linear_estimator`.
    """

    def __init__(self, gain: ObserverGain, period_s: float) -> None:
        if abs(gain.rate_hz * period_s - 1.0) > 1e-9:
            raise ValueError(f"the observer was designed for {gain.rate_hz:g} Hz; this loop "
                             f"runs at {1 / period_s:g} Hz")
        self.A = tuple(v for row in gain.A for v in row)
        self.B = gain.B
        self.L = tuple(v for row in gain.L for v in row)  # row-major (4, 2)
        self.period = period_s
        self.x = [0.0, 0.0, 0.0, 0.0]
        self.t = 0.0  # the plant time (s) the prediction x̂ is for
        self._started = False

    def reset(self) -> None:
        """Forget the past: the next cycle with both readings starts afresh (zero velocity)."""
        self._started = False

    def seed(self, x: list[float], t: float, u_applied_Nm: float) -> None:
        """Go on from another estimator's x̂ at plant time t, the drive applying u_applied_Nm
        (N*m) until the next SYNC."""
        self.x[:] = x
        self.t, self._started = t, True
        self._predict(u_applied_Nm)

    def update(self, xc: float | None, th: float | None, t_cart: float, t_stick: float,
               u_sent_Nm: float) -> list[float]:
        """This cycle's readings (None: missing) at the plant times (s) of the SYNCs they
        answer, and the torque (N*m) sent last cycle, which the drive applies now."""
        x, T = self.x, self.period
        if not self._started:
            if xc is None or th is None:
                return x
            x[0], x[1], x[2], x[3] = xc, 0.0, th, 0.0
            self.t, self._started = max(t_cart, t_stick), True
        newest = max([t for y, t in ((xc, t_cart), (th, t_stick)) if y is not None],
                     default=self.t)
        while newest - self.t >= 0.5 * T:  # SYNCs skipped since the last cycle
            self._predict(u_sent_Nm)
        # Both innovations against the prediction: x̂ = x̂⁻ + L (y − C x̂⁻).
        dc = xc - x[0] if xc is not None and abs(t_cart - self.t) < 0.5 * T else 0.0
        ds = th - x[2] if th is not None and abs(t_stick - self.t) < 0.5 * T else 0.0
        L = self.L
        x[0] += L[0] * dc + L[1] * ds
        x[1] += L[2] * dc + L[3] * ds
        x[2] += L[4] * dc + L[5] * ds
        x[3] += L[6] * dc + L[7] * ds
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
        self.t += self.period


def make_estimator(spec: EstimatorSpec, period_s: float) -> Estimator | Observer:
    """The runtime estimator for a spec (a gain file's, or the config's)."""
    if spec.kind == EstimatorKind.OBSERVER:
        if spec.observer is None:
            raise ValueError("the observer needs its gains (a gain file's \"estimator\")")
        return Observer(spec.observer, period_s)
    return Estimator(spec.kind, period_s, spec.cutoff_hz)
