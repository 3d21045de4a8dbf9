"""Encoder readings → state estimate x̂ = [x_c, ẋ_c, θ, θ̇].

Positions are taken as measured; velocities by the paper's backward finite difference, or
by a first-order filtered derivative that trades a little phase for much less torque
chatter from encoder quantization. Each is also a linear system
(`rtctl.design.estimator_model`), so that certify checks the sampled loop with the
estimator the daemon really runs.
"""

from __future__ import annotations

import math

from rtctl.config import EstimatorKind
from rtctl.design.estimator_model import linear_estimator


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
    """The same recursions in plain floats, for the loop.

    Each reading is differenced against the last one that arrived, over the time between
    the SYNCs they answer: a missing reading holds the estimate (position and velocity) instead of
    producing a zero and then a doubled velocity, and a late SYNC does not scale the
    velocity by the jitter; a reading less than half a period after the last one updates
    the position only. On even SYNCs with no misses this is exactly `linear_estimator`,
    which is what certify checks.
    """

    def __init__(self, kind: str, period_s: float, cutoff_hz: float = 50.0) -> None:
        linear_estimator(kind, period_s, cutoff_hz)  # validates kind
        filtered = kind == EstimatorKind.FILTERED
        self.cart = Channel(filtered, cutoff_hz, 0.5 * period_s)
        self.stick = Channel(filtered, cutoff_hz, 0.5 * period_s)
        self.x = [0.0, 0.0, 0.0, 0.0]

    def reset(self) -> None:
        """Forget the past: the next readings start afresh (zero velocity)."""
        for ch in (self.cart, self.stick):
            ch.last_y = None
            ch.v = 0.0

    def update(self, xc: float | None, th: float | None, t_cart: float, t_stick: float
               ) -> list[float]:
        """This cycle's readings (None: missing, held), each sampled at the time (s) of the
        SYNC its reply answers."""
        if xc is not None:
            self.cart.update(xc, t_cart)
        if th is not None:
            self.stick.update(th, t_stick)
        x = self.x
        x[0], x[1], x[2], x[3] = self.cart.y, self.cart.v, self.stick.y, self.stick.v
        return x
