"""The simulated rig's physics: eqs. (21)–(22) under RK4, the actuator band, the track ends.

Time is whatever the caller says it is: the simulator advances the physics by whole loop
periods in lockstep, or to the wall clock in real time; nothing here reads a clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rtctl.config import PlantParams
from rtctl.design.plant import (
    STICK_MPS,
    Derivative,
    cart_stick_dynamics,
    rk4_step,
)
from rtctl.platform import PlatformProfile

FALLEN_RAD = math.pi / 2  # the stick lies on the cart
# Met faster than this, an end stop is a crash; slower (homing), the cart just stops there.
END_STOP_CRASH_MPS = 0.1
# The RK4 step away from events: 3e-13 m from 64 substeps (tests/unit/test_physics.py holds
# it within 1e-10 m), at most 1.5x longer on the clock; a step that meets an event takes
# [sim] rk4_substeps.
COARSE_STEP_S = 1e-3
State = tuple[float, float, float, float]


@dataclass
class ActuatorBand:
    """Figure 1: the torque out stays within ±δ of the torque asked for, whatever fills it.

    deadzone: nothing until |u| > δ; hysteresis: u ∓ δ by the direction u last moved;
    backlash: the output only moves once the input has taken up ±δ of play;
    quantization: steps of 2δ; none: u.
    """

    kind: str
    delta_Nm: float
    _out: float = 0.0
    _last_in: float = 0.0

    def __call__(self, u: float) -> float:
        d = self.delta_Nm
        if self.kind == "deadzone":
            out = 0.0 if abs(u) <= d else u - math.copysign(d, u)
        elif self.kind == "hysteresis":
            if u > self._last_in:
                out = u - d
            elif u < self._last_in:
                out = u + d
            else:
                out = self._out
        elif self.kind == "backlash":
            out = min(max(self._out, u - d), u + d)
        elif self.kind == "quantization":
            out = 2 * d * round(u / (2 * d)) if d > 0 else u
        else:
            out = u
        self._out, self._last_in = out, u
        return out


@dataclass
class Physics:
    """The cart and stick on the moving platform, integrated with fixed-step RK4."""

    plant: PlantParams
    profile: PlatformProfile
    band: ActuatorBand
    x: np.ndarray
    t_s: float = 0.0
    substeps: int = 10  # per step that meets an event
    step_s: float = COARSE_STEP_S  # the step elsewhere (dt in round(dt / step_s) steps)
    crashed: bool = False  # the cart hit an end stop
    at_end_stop: bool = False  # the cart rests against one
    fallen: bool = False  # the stick fell over
    events: list[tuple[float, str]] = field(default_factory=list)
    _tau: float = 0.0  # the torque of the step being taken, after the band
    _friction: float = 0.0  # friction_N, for that step
    _dynamics: Derivative | None = None  # eqs. (21)–(22) for _dynamics_of = (plant, friction)
    _dynamics_of: tuple[PlantParams, float] | None = None
    _accel_t: float = math.nan  # the platform's accelerations at that time, m/s²
    _accel: tuple[float, float] = (0.0, 0.0)

    @property
    def friction_N(self) -> float:
        """Coulomb friction at the cart, which a breakaway torque must overcome."""
        return self.plant.coulomb_friction_N

    def step(self, dt_s: float, tau_Nm: float) -> None:
        """Advance by dt_s with the drive's torque held at tau_Nm (through the band): RK4
        steps of about `step_s` (a real-time SYNC's 1.02 ms is one step, not two), each
        taken again in `substeps` where it meets an end stop, friction's sticking or a fall
        (`_eventful`)."""
        self._tau, self._friction = self.band(tau_Nm), self.friction_N
        of = self._dynamics_of
        if of is None or of[0] is not self.plant or of[1] != self._friction:
            self._dynamics = cart_stick_dynamics(self.plant, self._friction)
            self._dynamics_of = (self.plant, self._friction)
        self._accel_t = math.nan  # the profile may have changed since the last step
        n = max(1, round(dt_s / self.step_s))
        h = dt_s / n
        x, t = tuple(self.x.tolist()), self.t_s
        for _ in range(n):
            coarse = rk4_step(self._f, x, t, h)
            if self.substeps > 1 and self._eventful(x, coarse, h):
                hs = h / self.substeps
                for _ in range(self.substeps):
                    x = self._constrain(rk4_step(self._f, x, t, hs), t + hs)
                    t += hs
            else:
                t += h
                x = self._constrain(coarse, t)
        self.x, self.t_s = np.array(x), t

    def _eventful(self, x0: State, x1: State, h: float) -> bool:
        """Whether a step from x0 to x1 (over h s) comes near what RK4 cannot step over:
        the end stops, the speed at which friction holds the cart, the stick falling."""
        reach = self.plant.track_half_length_m - max(abs(x0[1]), abs(x1[1])) * h
        return (max(abs(x0[0]), abs(x1[0])) >= reach or self.fallen
                or abs(x1[2]) >= FALLEN_RAD
                or (bool(self._friction) and (min(abs(x0[1]), abs(x1[1])) < STICK_MPS
                                             or (x0[1] > 0) != (x1[1] > 0))))

    def _f(self, x: State, t: float) -> State:
        # RK4 asks for the platform at t + h/2 twice, and at t + h again as the next
        # substep's t: computed once each.
        if t != self._accel_t:
            self._accel_t, self._accel = t, self.profile.accel(t)
        xdd, zdd = self._accel
        d = self._dynamics(x, self._tau, xdd, zdd)
        return (d[0], d[1], 0.0, 0.0) if self.fallen else d

    def _constrain(self, x: State, t: float) -> State:
        end = self.plant.track_half_length_m
        if abs(x[0]) >= end:
            if abs(x[1]) > END_STOP_CRASH_MPS and not self.crashed:
                self.events.append((t, f"crash: cart hit the end stop at x_c = {x[0]:+.4f} m "
                                       f"({x[1]:+.3f} m/s)"))
                self.crashed = True
            elif not self.at_end_stop:
                self.events.append((t, f"the cart met the end stop at x_c = {x[0]:+.4f} m "
                                       f"({x[1]:+.3f} m/s)"))
            self.at_end_stop = True
            x = (math.copysign(end, x[0]), 0.0, x[2], x[3])  # inelastic stop
        else:
            self.at_end_stop = False
        if self._friction and abs(x[1]) < STICK_MPS and self._f(x, t)[1] == 0.0:
            x = (x[0], 0.0, x[2], x[3])  # come to rest: friction holds it
        if abs(x[2]) >= FALLEN_RAD and not self.fallen:
            self.fallen = True
            self.events.append((t, f"fallen: the stick fell over (theta = {x[2]:+.3f} rad)"))
        if self.fallen:
            x = (x[0], x[1], math.copysign(FALLEN_RAD, x[2]), 0.0)
        return x
