"""The excitation added to u = K x̂ while balancing, for `rtctl identify --excite`: a cart
reference the loop follows, plus a PRBS torque.

The reference moves the cart at ±speed between turns of constant acceleration: it enters
as -K·[x_r, ẋ_r, 0, 0] added to u, so the loop itself pushes the cart through whatever
deadzone and Coulomb friction the rig has, faster than the speed below which identification
leaves the cart out (held by friction, its motion is not the model's). The PRBS on top
excites the accelerations the masses show in.

Both are bounded by what the running gain's certificate leaves: the sampled loop keeps
|x_c| within the soft track limit with the design's disturbance bounds (ℓ1, worst case),
plus the reference's own response (computed, per vertex), plus the PRBS, which enters like
the actuator band. It ends by itself, or at once when the loop is no longer RUNNING, x̂
leaves the certified set x'Px <= 1 or the gains change: the supervisor stays in charge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from rtctl.config import RigConfig
from rtctl.design.certify import SampledBound, forced_states, sampled_bounds
from rtctl.design.plant import Polytope
from rtctl.design.workflow import encoder_counts
from rtctl.errors import RtctlError

if TYPE_CHECKING:  # update.py imports this module
    from rtctl.runtime.update import ActiveGains

# The PRBS holds each level this long: power from ~0.1 Hz to ~4 Hz, around the pendulum's
# own ~1 Hz, where the stick's mass and length show apart from the cart's.
BIT_S = 0.1
DEFAULT_FRACTION = 0.8  # of the PRBS's allowance, when no amplitude is asked for
# The cart reference's turns take this long (at a constant acceleration, 2 speed / TURN_S).
TURN_S = 0.5
# Its default, scaled down together (the timing stays) where the gains leave less room:
# ramps at 0.08 m/s, twice identification's middle rest threshold, between ±0.05 m, 1 s
# each way between turns.
CART_SPEED_MPS = 0.08
CART_AMPLITUDE_M = 0.05
# By default the reference takes at most this share of the track's room the certificate
# leaves (the PRBS the rest), and its own x'Px at most this (the excitation ends at 1).
REFERENCE_SHARE = 0.5
REFERENCE_SET = 0.5
RETURN_S = 10.0  # the reference's bound covers the loop's return to 0 this long after it
# x^ outside the certified set this many cycles in a row ends it: finite differences' x^
# crosses x'Px = 1 a sample at a time with the default reference (1.05-1.11 seen), the
# state itself does not.
OUTSIDE_CYCLES = 10


class ExcitationError(RtctlError):
    """An excitation the running gain cannot take; the message gives the allowance."""


def room_m(b: SampledBound, soft_track_m: float, taken_m: float = 0.0) -> float:
    """|x_c| (m) a vertex's sampled loop leaves under the soft track limit, past the
    encoders' rounding and `taken_m`; 0 if none."""
    return max(soft_track_m - b.xc_from_rounding_m - taken_m, 0.0)


def allowance_Nm(bounds: list[SampledBound], band_Nm: float, soft_track_m: float,
                 taken_m: np.ndarray | float = 0.0) -> float:
    """The largest PRBS amplitude (N*m) the gain's sampled loop keeps within the soft track
    limit on top of the model's disturbance bounds (`band_Nm` the actuator's) and `taken_m`
    of |x_c| per vertex (a reference's); 0 if they leave none."""
    alpha = min(room_m(b, soft_track_m, taken) / b.xc_from_w_m
                for b, taken in zip(bounds, np.broadcast_to(taken_m, len(bounds)), strict=True))
    return max(alpha - 1.0, 0.0) * band_Nm


def cart_reference(amplitude_m: float, speed_mps: float, cycles: int, rate_hz: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """x_r (m) and ẋ_r (m/s) per cycle: from rest at 0, up to +speed in half a turn, then
    ramps between ±amplitude at ±speed joined by turns of TURN_S; symmetric about 0."""
    accel = 2.0 * speed_mps / TURN_S
    hold = 2.0 * amplitude_m / speed_mps - TURN_S / 2  # each ramp at full speed
    period = 2.0 * (TURN_S + hold)
    t = np.arange(cycles) / rate_hz
    # The first ramp, from 0 at full speed, is half as long less a quarter turn (the
    # speed-up's way): then the speed is periodic, a trapezoid from the first turn on.
    first = TURN_S / 2 + hold / 2 - TURN_S / 4
    p = np.mod(t - first, period)
    v = np.select([p < TURN_S, p < TURN_S + hold, p < 2 * TURN_S + hold],
                  [speed_mps - accel * p, -speed_mps,
                   -speed_mps + accel * (p - TURN_S - hold)], speed_mps)
    v = np.where(t < TURN_S / 2, accel * t, np.where(t < first, speed_mps, v))
    x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1])) / rate_hz])
    return x, v


@dataclass
class Excitation:
    """±amplitude_Nm, a level per `bit_cycles` cycles drawn from `seed`, plus
    `reference_Nm` per cycle (the cart reference's -K·x_r, empty for none), after
    `delay_cycles`; `torque` is called once a cycle by the update."""

    amplitude_Nm: float
    cycles: int
    delay_cycles: int = 0
    seed: int = 0
    bit_cycles: int = 100
    reference_Nm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cart_amplitude_m: float = 0.0  # the reference's, for the status
    cart_speed_mps: float = 0.0
    limit_Nm: float = 0.0  # the PRBS's allowance beside the reference
    k: int = 0  # cycles since it was started
    outside: int = 0  # cycles in a row with x^ outside the certified set
    ended: str = ""  # why it ended, once it has

    def __post_init__(self) -> None:
        bits = np.random.default_rng(self.seed).integers(0, 2, -(-self.cycles // self.bit_cycles))
        levels = np.repeat((2.0 * bits - 1.0) * self.amplitude_Nm, self.bit_cycles)[:self.cycles]
        if len(self.reference_Nm):
            levels = levels + self.reference_Nm
        self._torque = levels.tolist()  # floats: the hot path indexes it once a cycle

    @property
    def active(self) -> bool:
        return not self.ended

    def torque(self, running: bool, xPx: float) -> float:
        """This cycle's excitation (N*m). Started while ARMED, it waits for RUNNING; once
        running, leaving RUNNING ends it, and after its delay so does leaving the set for
        OUTSIDE_CYCLES cycles in a row."""
        if self.ended:
            return 0.0
        if not running:
            if self.k:
                self.ended = "the loop left RUNNING"
            return 0.0
        i = self.k - self.delay_cycles
        self.k += 1
        if i < 0:
            return 0.0  # the delay: the release from x0 settles, whatever its x'Px
        self.outside = self.outside + 1 if xPx > 1.0 else 0
        if self.outside >= OUTSIDE_CYCLES:
            self.ended = (f"x^ left the certified set (x'Px = {xPx:.3f} > 1 for "
                          f"{OUTSIDE_CYCLES} cycles)")
            return 0.0
        if i >= self.cycles:
            self.ended = f"done: {self.cycles} cycles"
            return 0.0
        return self._torque[i]

    def hold_to(self, allowance_Nm: float, gains_id: str) -> str:
        """Gains `gains_id` swapped in, which allow `allowance_Nm` of PRBS: over it, or with
        a cart reference (computed with the gains it replaces), this ends now. Returns why
        it ended, or "" if it goes on (or had ended already)."""
        if self.ended:
            return ""
        if len(self.reference_Nm):
            self.ended = (f"the gains changed to {gains_id}: the cart reference's torque and "
                          "bound were those of the gains it replaced")
        elif self.amplitude_Nm > allowance_Nm:
            self.ended = (f"the gains changed to {gains_id}, which allow "
                          f"+/-{allowance_Nm:.4f} N*m, not its +/-{self.amplitude_Nm:.4f} N*m")
        return self.ended

    def describe(self) -> str:
        prbs = f"+/-{self.amplitude_Nm:.4f} N*m PRBS"
        if not self.cart_speed_mps:
            return prbs
        return (f"{prbs} on a cart reference of +/-{self.cart_amplitude_m:.4f} m at "
                f"{self.cart_speed_mps:.4f} m/s")

    def status(self) -> dict[str, object]:
        done = min(max(self.k - self.delay_cycles, 0), self.cycles)
        return {"what": self.describe(), "amplitude_Nm": self.amplitude_Nm,
                "cart_amplitude_m": self.cart_amplitude_m,
                "cart_speed_mps": self.cart_speed_mps, "cycles": self.cycles,
                "done_cycles": done, "ended": self.ended}


class Excitations:
    """What an "excite" request becomes with the running gain: the allowance it leaves
    (the sampled bounds computed once per gain: seconds of numpy) and the bounded
    `Excitation`."""

    def __init__(self, cfg: RigConfig, model: Polytope, rate_hz: float) -> None:
        self.cfg, self.model, self.rate = cfg, model, rate_hz
        self.last: tuple[str, float] = ("", 0.0)  # (gains id, N*m) of the last allowance
        self._bounds: list[SampledBound] = []

    def allowance_Nm(self, g: ActiveGains) -> float:
        """The PRBS's allowance without a cart reference."""
        if self.last[0] != g.id:
            m_count, rad_count = encoder_counts(self.cfg)
            self._bounds = sampled_bounds(self.model, np.reshape(g.K, (1, -1)), self.rate,
                                          g.estimator, (0.5 * m_count, 0.5 * rad_count))
            self.last = (g.id, allowance_Nm(self._bounds, self._band_Nm, self._soft_m))
        return self.last[1]

    @property
    def _band_Nm(self) -> float:
        return float(self.model.w_upper[0])

    @property
    def _soft_m(self) -> float:
        return self.cfg.supervisor.soft_track_m

    def of(self, request: dict[str, Any], g: ActiveGains) -> Excitation:
        """{"seconds": S, "amplitude_Nm": A (the PRBS's, default 0.8 of what the gain allows
        beside the reference), "cart_amplitude_m": X and "cart_speed_mps": V (the reference,
        default CART_AMPLITUDE_M and CART_SPEED_MPS scaled to REFERENCE_SHARE of the room;
        a speed of 0: none), "delay_s": D, "seed": N, "bit_s": B (each PRBS level held,
        default BIT_S)} → the bounded excitation; ExcitationError names what is wrong or
        too much."""
        seconds = _number(request, "seconds", 1.0, 600.0)
        delay_s = _number(request, "delay_s", 0.0, 60.0, default=0.0)
        bit_s = _number(request, "bit_s", 0.005, 10.0, default=BIT_S)
        seed = request.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
            raise ExcitationError("\"seed\" must be an integer 0..2^32-1")
        asked = "cart_amplitude_m" in request or "cart_speed_mps" in request
        speed = _number(request, "cart_speed_mps", 0.0, 1.0, default=CART_SPEED_MPS)
        amplitude_m = _number(request, "cart_amplitude_m", 0.0, 0.5, default=CART_AMPLITUDE_M)
        if speed and amplitude_m < speed * TURN_S / 2:
            raise ExcitationError(
                f"\"cart_amplitude_m\" {amplitude_m:g} m is too little for "
                f"\"cart_speed_mps\" {speed:g} m/s: the turns ({TURN_S:g} s each) alone "
                f"take +/-{speed * TURN_S / 2:g} m")
        cycles = round(seconds * self.rate)
        no_reference = self.allowance_Nm(g)
        if no_reference <= 0:
            raise ExcitationError(
                f"gains {g.id} leave no room for an excitation: their sampled loop's "
                "disturbance margin against [supervisor] soft_track_m is used up by the "
                "design's disturbance bounds")
        reference = np.zeros(0)
        if speed:
            scale, reference, peaks = self._reference(g, amplitude_m, speed, cycles, asked)
            amplitude_m, speed = scale * amplitude_m, scale * speed
            limit = allowance_Nm(self._bounds, self._band_Nm, self._soft_m, scale * peaks)
        else:
            limit = no_reference
        prbs = _number(request, "amplitude_Nm", 0.0, 10.0, default=DEFAULT_FRACTION * limit)
        if prbs > limit:
            beside = (f" beside the cart reference (+/-{amplitude_m:.3g} m at {speed:.3g} m/s)"
                      if speed else "")
            raise ExcitationError(
                f"+/-{prbs:.4g} N*m is more than gains {g.id} allow{beside}: "
                f"+/-{limit:.4g} N*m keeps |x_c| within [supervisor] soft_track_m = "
                f"{self._soft_m:g} m on top of the design's disturbance bounds (the sampled "
                "loop's disturbance margin)")
        return Excitation(prbs, cycles, round(delay_s * self.rate), seed,
                          max(1, round(bit_s * self.rate)), reference, amplitude_m, speed,
                          limit)

    def _reference(self, g: ActiveGains, amplitude_m: float, speed_mps: float, cycles: int,
                   asked: bool) -> tuple[float, np.ndarray, np.ndarray]:
        """(scale, -K·x_r per cycle at that scale, peak |x_c| per vertex at scale 1): the
        reference as asked, or refused if it does not fit; by default scaled down to fit
        REFERENCE_SHARE of the room and REFERENCE_SET of the certified set."""
        K = np.asarray(g.K, float)
        x_r, v_r = cart_reference(amplitude_m, speed_mps, cycles, self.rate)
        torque = -(K[0] * x_r + K[1] * v_r)
        # With the loop's return to 0 once it ends (its torque then steps back to none).
        after = np.zeros(round(RETURN_S * self.rate))
        states = forced_states(self.model, K[None, :], self.rate, g.estimator,
                               np.concatenate([torque, after]))
        peaks = np.array([float(np.max(np.abs(x[0]))) for x in states])
        P = np.reshape(g.P, (4, 4))
        in_set = max(float(np.max(np.einsum("ik,ij,jk->k", x, P, x))) for x in states)
        room = np.array([room_m(b, self._soft_m, b.xc_from_w_m) for b in self._bounds])
        fits = min(float(np.min(room / peaks)), math.sqrt(REFERENCE_SET / in_set))
        if asked:
            if fits < 1.0:
                raise ExcitationError(
                    f"a cart reference of +/-{amplitude_m:g} m at {speed_mps:g} m/s is more "
                    f"than gains {g.id} allow: their sampled loop follows it to "
                    f"+/-{float(np.max(peaks)):.3g} m (x'Px up to {in_set:.2f}), and keeps "
                    f"|x_c| within [supervisor] soft_track_m = {self._soft_m:g} m and x'Px "
                    f"within {REFERENCE_SET:g} for at most {fits:.2f} times it")
            scale = 1.0
        else:
            scale = min(1.0, REFERENCE_SHARE * float(np.min(room / peaks)),
                        math.sqrt(REFERENCE_SET / in_set))
        return scale, scale * torque, peaks


def _number(request: dict[str, Any], key: str, low: float, high: float,
            default: float | None = None) -> float:
    """request[key] as a number in [low, high], or `default` when it is absent."""
    value = request.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not (
            low <= value <= high):
        raise ExcitationError(f"\"{key}\" must be a number in {low:g}..{high:g}"
                              + ("" if default is None else " or left out"))
    return float(value)
