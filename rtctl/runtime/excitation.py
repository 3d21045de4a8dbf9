"""A PRBS torque added to u = K x̂ while balancing, for `rtctl identify --excite`.

Its amplitude is bounded by what the running gain's certificate leaves: the excitation
enters exactly like the actuator band, so the sampled loop's disturbance margin α (the
band and the platform's bounds times α keep |x_c| within the soft track limit) leaves
(α − 1) times the band for it. It ends by itself, or at once when the loop is no longer
RUNNING or x̂ leaves the certified set x'Px <= 1: the supervisor stays in charge.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from rtctl.config import RigConfig
from rtctl.design.certify import sampled_bounds
from rtctl.design.estimator_model import EstimatorSpec
from rtctl.design.plant import Polytope
from rtctl.design.workflow import encoder_counts
from rtctl.errors import RtctlError

if TYPE_CHECKING:  # update.py imports this module
    from rtctl.runtime.update import ActiveGains

# The PRBS holds each level this long: power from ~0.1 Hz to ~4 Hz, around the pendulum's
# own ~1 Hz, where the stick's mass and length show apart from the cart's.
BIT_S = 0.1
DEFAULT_FRACTION = 0.8  # of the allowance, when no amplitude is asked for


class ExcitationError(RtctlError):
    """An excitation the running gain cannot take; the message gives the allowance."""


def allowance_Nm(model: Polytope, K: np.ndarray, rate_hz: float, est: EstimatorSpec,
                 half_count: tuple[float, float], soft_track_m: float) -> float:
    """The largest excitation amplitude (N*m) the gain's sampled loop keeps within the soft
    track limit on top of the model's disturbance bounds; 0 if it leaves none."""
    bounds = sampled_bounds(model, np.atleast_2d(K), rate_hz, est, half_count)
    alpha = min(max(soft_track_m - b.xc_from_rounding_m, 0.0) / b.xc_from_w_m
                for b in bounds)
    return max(alpha - 1.0, 0.0) * float(model.w_upper[0])


@dataclass
class Excitation:
    """±amplitude_Nm, a level per `bit_cycles` cycles drawn from `seed`, after
    `delay_cycles`; `torque` is called once a cycle by the update."""

    amplitude_Nm: float
    cycles: int
    delay_cycles: int = 0
    seed: int = 0
    bit_cycles: int = 100
    k: int = 0  # cycles since it was started
    ended: str = ""  # why it ended, once it has

    def __post_init__(self) -> None:
        bits = np.random.default_rng(self.seed).integers(0, 2, -(-self.cycles // self.bit_cycles))
        self._levels = tuple(float(v) for v in (2.0 * bits - 1.0) * self.amplitude_Nm)

    @property
    def active(self) -> bool:
        return not self.ended

    def torque(self, running: bool, xPx: float) -> float:
        """This cycle's excitation (N*m). Started while ARMED, it waits for RUNNING; once
        running, leaving RUNNING ends it, and after its delay so does leaving the set."""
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
        if xPx > 1.0:
            self.ended = f"x^ left the certified set (x'Px = {xPx:.3f} > 1)"
            return 0.0
        if i >= self.cycles:
            self.ended = f"done: {self.cycles} cycles"
            return 0.0
        return self._levels[i // self.bit_cycles]

    def hold_to(self, allowance_Nm: float, gains_id: str) -> str:
        """Gains `gains_id` swapped in, which allow `allowance_Nm`: over it, this ends now.
        Returns why it ended, or "" if it goes on (or had ended already)."""
        if self.ended or self.amplitude_Nm <= allowance_Nm:
            return ""
        self.ended = (f"the gains changed to {gains_id}, which allow +/-{allowance_Nm:.4f} N*m, "
                      f"not its +/-{self.amplitude_Nm:.4f} N*m")
        return self.ended

    def status(self) -> dict[str, object]:
        done = min(max(self.k - self.delay_cycles, 0), self.cycles)
        return {"amplitude_Nm": self.amplitude_Nm, "cycles": self.cycles, "done_cycles": done,
                "ended": self.ended}


class Excitations:
    """What an "excite" request becomes with the running gain: the allowance it leaves
    (computed once per gain: seconds of numpy) and the bounded `Excitation`."""

    def __init__(self, cfg: RigConfig, model: Polytope, rate_hz: float) -> None:
        self.cfg, self.model, self.rate = cfg, model, rate_hz
        self.last: tuple[str, float] = ("", 0.0)  # (gains id, N*m) of the last allowance

    def allowance_Nm(self, g: ActiveGains) -> float:
        if self.last[0] != g.id:
            m_count, rad_count = encoder_counts(self.cfg)
            self.last = (g.id, allowance_Nm(
                self.model, np.reshape(g.K, (1, -1)), self.rate, g.estimator,
                (0.5 * m_count, 0.5 * rad_count), self.cfg.supervisor.soft_track_m))
        return self.last[1]

    def of(self, request: dict[str, Any], g: ActiveGains) -> Excitation:
        """{"seconds": S, "amplitude_Nm": A (default 0.8 of what the gain allows),
        "delay_s": D, "seed": N, "bit_s": B (each PRBS level held, default BIT_S)} → the
        bounded excitation; ExcitationError names what is wrong or too much."""
        seconds = _number(request, "seconds", 1.0, 600.0)
        delay_s = _number(request, "delay_s", 0.0, 60.0, default=0.0)
        bit_s = _number(request, "bit_s", 0.005, 10.0, default=BIT_S)
        seed = request.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
            raise ExcitationError("\"seed\" must be an integer 0..2^32-1")
        limit = self.allowance_Nm(g)
        if limit <= 0:
            raise ExcitationError(
                f"gains {g.id} leave no room for an excitation: their sampled loop's "
                "disturbance margin against [supervisor] soft_track_m is used up by the "
                "design's disturbance bounds")
        amplitude = _number(request, "amplitude_Nm", 1e-6, 10.0, default=DEFAULT_FRACTION * limit)
        if amplitude > limit:
            raise ExcitationError(
                f"+/-{amplitude:.4g} N*m is more than gains {g.id} allow: +/-{limit:.4g} N*m "
                f"keeps |x_c| within [supervisor] soft_track_m = "
                f"{self.cfg.supervisor.soft_track_m:g} m on top of the design's disturbance "
                "bounds (the sampled loop's disturbance margin)")
        return Excitation(amplitude, round(seconds * self.rate), round(delay_s * self.rate), seed,
                          max(1, round(bit_s * self.rate)))


def _number(request: dict[str, Any], key: str, low: float, high: float,
            default: float | None = None) -> float:
    """request[key] as a number in [low, high], or `default` when it is absent."""
    value = request.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not (
            low <= value <= high):
        raise ExcitationError(f"\"{key}\" must be a number in {low:g}..{high:g}"
                              + ("" if default is None else " or left out"))
    return float(value)
