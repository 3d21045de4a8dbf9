# Over 450 lines: the fit, its information-matrix diagnosis and its refusals: one argument.
"""The rig's physical parameters from its recordings: eqs. (21)–(22) fitted to the encoders'
positions and the drive's torque (DESIGN.md §12).

The fit is in accelerations: the model's ẍ_c, θ̈ from the recorded torque and state
against the measured ones (second differences), both through one zero-phase low-pass, so
that the filter biases neither side. Torque is the drive's 0x6077 (what it applied), at the
lag that fits best. Torque and motion determine the masses only relative to the ballscrew's
force per torque: one of the two is held (the efficiency, unless the cart was weighed).
Intervals are ±3σ from a sandwich covariance over 0.2 s blocks, because the filtered
residuals are correlated across neighbouring samples.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
from scipy import ndimage, optimize, signal
from scipy.linalg import expm

from rtctl.config import PlantParams
from rtctl.design.plant import (
    STICK_MPS,
    accelerations,
    deadzone,
    nonlinear_derivative,
    rk4_step,
)
from rtctl.errors import ExitStatus, RtctlError

# Every parameter the fit can estimate, with its unit and bounds of what is physical.
PARAMETERS = {
    "cart_mass_kg": ("kg", 0.05, 200.0),
    "stick_mass_kg": ("kg", 0.005, 20.0),
    "stick_half_length_m": ("m", 0.01, 2.0),
    "ballscrew_efficiency": ("", 0.05, 1.0),
    "deadzone_Nm": ("N*m", 0.0, 2.0),
    "coulomb_friction_N": ("N", 0.0, 200.0),
    "viscous_friction_N_per_mps": ("N/(m/s)", 0.0, 2000.0),
}
# Each parameter's typical size, for the Jacobian's steps (one that may be 0 needs one).
TYPICAL = {"cart_mass_kg": 1.0, "stick_mass_kg": 0.1, "stick_half_length_m": 0.1,
           "ballscrew_efficiency": 0.1, "deadzone_Nm": 0.01, "coulomb_friction_N": 0.1,
           "viscous_friction_N_per_mps": 1.0}
MIN_SECONDS = 5.0  # of usable balancing, over all recordings
# The plot's and the report's predictions run this long from each measured state: the
# stick falls away from any model within a few tenths of a second (it is unstable).
PREDICTION_S = 0.1
# The fit's band: the pendulum's dynamics, not the encoders' rounding. Wider, the stick's
# rounding, which is in both θ and its second difference, biases the length (+1.5 % at
# 15 Hz with 10000 counts/rev); narrower, too little is left to fit.
LOWPASS_HZ = 8.0
BLOCK_S = 0.2  # residuals further apart than this are taken as independent
STICK_WINDOW_S = 0.3  # the stick's length is fitted to its angle over windows this long
# Narrower intervals are widened to this (relative half-width): corners the LMI solver can
# tell apart, and room for what the model leaves out: on drawn rigs with next to no encoder
# noise (the angle's rounding undithered) the stick's mass and length came out -0.4 to
# -0.5 % against ±3 sigma of 0.4-0.5 %.
MIN_HALF_WIDTH = 0.01
SIGMAS = 3.0  # the intervals' half-width: 99.7 % for a normal estimate
# A torque RMS this many deadzones is excitation enough: what it leaves undetermined is a
# motion the model does not describe, not a lack of excitation (a run into an end stop
# averaged 7.7 N*m, some 300 deadzones).
PLENTY_OF_TORQUE = 20.0
MAX_LAG_CYCLES = 5
LAGS = (0, -1, 1, 2, 3)  # cycles from 0x6077 to the motion it causes, tried in turn
# A fit: the cart's residual at most this many times what its encoder's noise leaves.
# Measured over seeded rigs excited with the cart reference (tools/identify_family.py):
# 1.0-3.8 where every interval held the truth; 17 where a fit to every sample took the
# stops at the reference's turns for friction (Coulomb and viscous missed by 7 %).
ADEQUATE = 5.0
NOISE_ABOVE_HZ = 100.0
# Slower than this (filtered) the cart may be at rest or creeping stick-slip, held by
# Coulomb friction, which the model does not describe: the fit leaves such samples out, at
# the first of these speeds that leaves a fit. Seen on a drawn rig at its true parameters:
# 43 times the noise floor at 0.02-0.04 m/s, 1.1 times at 0.04-0.08 m/s.
MOVING_MPS = (0.02, 0.04, 0.08)
# ... with this much on either side, the low-pass's reach (its zero-phase impulse response
# is under 0.3 % of its peak 0.25 s out). At 0.1 s the rest leaked into what was kept: 50
# times the noise floor at the true parameters, against 1.9 times at 0.25 s.
REST_GUARD_S = 0.25
# Of the cart's motion with the rest left out, over all recordings: less is refused (fits
# to the 1-2 s of a release transient missed their truth on drawn rigs).
MIN_MOVING_S = 5.0
# Where the data show each parameter, for a refusal to say what is missing.
SHOWS_IN = {"cart_mass_kg": "the cart accelerated by torque beyond the deadzone",
            "stick_mass_kg": "the stick's lean pushing on the cart, 3/4 m_s g theta: a "
                             "larger swing of the stick",
            "stick_half_length_m": "the stick's swing against the cart's motion",
            "ballscrew_efficiency": "a weighed cart against the torque"}
# The data determine a parameter when its interval is within this of the estimate.
WELL_DETERMINED = {"cart_mass_kg": 0.1, "stick_mass_kg": 0.1, "stick_half_length_m": 0.1,
                   "ballscrew_efficiency": 0.1}


class IdentificationError(RtctlError):
    """Recordings that cannot give the parameters; the message says what is missing."""

    exit_status = ExitStatus.FAILED


@dataclass(frozen=True)
class Segment:
    """One stretch of consecutive RUNNING cycles: positions in m and rad, torque in N·m."""

    source: str
    x_c_m: np.ndarray
    theta_rad: np.ndarray
    torque_cmd_Nm: np.ndarray
    torque_actual_Nm: np.ndarray

    @property
    def cycles(self) -> int:
        return len(self.x_c_m)


@dataclass(frozen=True)
class Estimate:
    name: str
    value: float
    low: float  # ±SIGMAS interval
    high: float
    held: bool = False  # not fitted: the value given

    @property
    def unit(self) -> str:
        return PARAMETERS[self.name][0]


@dataclass
class Identification:
    estimates: dict[str, Estimate]
    plant: PlantParams  # the config's, with the estimates in it
    seconds: float  # of data fitted
    segments: int
    sources: list[str]
    lag_cycles: int  # torque 0x6077 → the motion it causes
    command_delay_cycles: float  # the drive: 0x6071 commanded → 0x6077 reported
    residual_rms: tuple[float, float]  # m/s^2, rad/s^2
    signal_rms: tuple[float, float]  # the filtered measured accelerations
    noise_floor: float  # m/s^2: what the cart encoder's noise leaves in the fit
    # Fitted to the cart's motion alone, slower than this (m/s) left out (Coulomb
    # friction); 0: every sample fitted.
    rest_below_mps: float = 0.0
    prediction_rms: tuple[float, float] = (math.nan, math.nan)  # m, rad, over PREDICTION_S
    fit_wall_s: float = 0.0

    @property
    def rest_left_out(self) -> str:
        return (f"the cart slower than {self.rest_below_mps:g} m/s left out (at rest or "
                "creeping, Coulomb friction holds it)")

    def lines(self) -> list[str]:
        out = [f"identified from {self.seconds:.1f} s of balancing in {self.segments} "
               f"stretch(es) of {len(self.sources)} recording(s)"]
        width = max(len(n) for n in self.estimates)
        for e in self.estimates.values():
            unit = f" {e.unit}" if e.unit else ""
            if e.held:
                why = ("as weighed, --cart-mass-kg" if e.name == "cart_mass_kg" else
                       "[plant]'s: torque and motion give m/eta only; --cart-mass-kg frees it")
                out.append(f"  {e.name:<{width}}  {e.value:10.5g}{unit}  (held: {why})")
            else:
                out.append(f"  {e.name:<{width}}  {e.value:10.5g}{unit}  interval "
                           f"[{e.low:.5g}, {e.high:.5g}] (+/-{SIGMAS:g} sigma)")
        out.append(f"torque: 0x6077 acts on the motion {self.lag_cycles} cycle(s) after it is "
                   f"reported; the drive reports a command {self.command_delay_cycles:.2f} "
                   "cycle(s) after it is sent")
        ra, rt = self.residual_rms
        sa, st = self.signal_rms
        out.append(f"fit residual RMS: cart {ra:.4g} m/s^2 of {sa:.4g} ({ra / sa:.1%}; "
                   f"{ra / self.noise_floor:.1f} times the encoder noise's), stick "
                   f"{rt:.4g} rad/s^2 of {st:.4g} ({rt / st:.1%}), below {LOWPASS_HZ:g} Hz"
                   + (f"; {self.rest_left_out}" if self.rest_below_mps else ""))
        if not math.isnan(self.prediction_rms[0]):
            out.append(f"prediction over {PREDICTION_S:g} s from the measured state: RMS error "
                       f"x_c {self.prediction_rms[0] * 1000:.3f} mm, theta "
                       f"{self.prediction_rms[1]:.5f} rad")
        return out


@dataclass(frozen=True)
class _Prepared:
    """One segment as the fit uses it: per interval j (between samples j and j+1), θ, ẋ_c
    and θ̇; per sample k the measured second differences, filtered. What enters the model
    linearly is unfiltered (the one low-pass comes after the model, as on the measured
    side); θ̇², and ẋ_c inside Coulomb friction's sign, are filtered first."""

    theta: np.ndarray
    thetadot_filtered: np.ndarray
    xc_dot: np.ndarray
    xc_dot_filtered: np.ndarray
    torque: np.ndarray  # per interval, at the lag being tried (N*m)
    measured: np.ndarray  # (2, k): ẍ_c, θ̈ filtered
    keep: np.ndarray  # samples away from the filter's start and end


def _lowpass(rate_hz: float):
    sos = signal.butter(4, LOWPASS_HZ, fs=rate_hz, output="sos")
    return lambda x: signal.sosfiltfilt(sos, x, axis=-1)


def _prepare(seg: Segment, lag: int, rate_hz: float, rest_below_mps: float = 0.0
             ) -> _Prepared:
    """The segment with its torque `lag` cycles later than its positions (earlier if < 0);
    `rest_below_mps`: the samples the filter mixes with the cart slower than this (at rest,
    creeping or turning) left out."""
    dt = 1.0 / rate_hz
    lp = _lowpass(rate_hz)
    n = seg.cycles - abs(lag)
    first = max(-lag, 0)
    xc, th = seg.x_c_m[first:first + n], seg.theta_rad[first:first + n]
    tau = seg.torque_actual_Nm[first + lag:first + lag + n]
    measured = lp(np.vstack([np.diff(xc, 2), np.diff(th, 2)]) / dt**2)
    edge = int(0.1 * rate_hz)
    keep = np.zeros(n - 2, dtype=bool)
    keep[edge:-edge] = True
    xc_dot = np.diff(xc) / dt
    xc_dot_filtered = lp(xc_dot)
    if rest_below_mps:
        slow = np.abs(0.5 * (xc_dot_filtered[1:] + xc_dot_filtered[:-1])) < rest_below_mps
        keep &= ~ndimage.binary_dilation(slow, iterations=max(1, round(REST_GUARD_S * rate_hz)))
    return _Prepared(theta=0.5 * (th[1:] + th[:-1]), thetadot_filtered=lp(np.diff(th) / dt),
                     xc_dot=xc_dot, xc_dot_filtered=xc_dot_filtered, torque=tau[:-1],
                     measured=measured, keep=keep)


def _predicted(prep: _Prepared, plant: PlantParams, lp) -> np.ndarray:
    """The model's accelerations at each sample: the mean of the two intervals around it
    (what a second difference of a motion under piecewise-constant torque measures)."""
    force = force_of(plant, prep.torque, prep.xc_dot, prep.xc_dot_filtered)
    a = np.vstack(accelerations(plant, prep.theta, prep.thetadot_filtered, force))
    return lp(0.5 * (a[:, 1:] + a[:, :-1]))


def force_of(plant: PlantParams, torque_Nm: np.ndarray, xc_dot_mps: np.ndarray,
             xc_dot_smooth_mps: np.ndarray) -> np.ndarray:
    """The ballscrew's force on the cart (N): the torque through the deadzone, less Coulomb
    friction (its sign smoothed over STICK_MPS, of the smooth speed) and viscous friction."""
    k = plant.ballscrew_efficiency * 2 * math.pi / plant.ballscrew_pitch_m_per_rev
    return (k * deadzone(torque_Nm, plant.deadzone_Nm)
            - plant.coulomb_friction_N * np.tanh(xc_dot_smooth_mps / STICK_MPS)
            - plant.viscous_friction_N_per_mps * xc_dot_mps)


def command_delay_cycles(segments: list[Segment]) -> float:
    """The lag (cycles) at which 0x6077 best repeats the commanded torque, refined between
    whole cycles by a parabola through the three best."""
    cost = []
    for lag in range(MAX_LAG_CYCLES + 1):
        err = [s.torque_actual_Nm[lag:] - s.torque_cmd_Nm[:s.cycles - lag] for s in segments]
        cost.append(float(np.mean(np.concatenate(err) ** 2)))
    i = int(np.argmin(cost))
    if 0 < i < len(cost) - 1:
        a, b, c = cost[i - 1], cost[i], cost[i + 1]
        den = a - 2 * b + c
        return i + (0.5 * (a - c) / den if den > 0 else 0.0)
    return float(i)


def identify(segments: list[Segment], base: PlantParams, rate_hz: float,
             stick_rad_per_count: float, cart_mass_kg: float | None = None
             ) -> Identification:
    """Fit the model to the segments; raises IdentificationError for data that cannot
    determine the parameters. `base` gives what is not fitted (pitch, gravity, track) and
    the starting point; `cart_mass_kg`: a weighed cart, which frees the efficiency."""
    t0 = time.perf_counter()
    seconds = sum(s.cycles for s in segments) / rate_hz
    if seconds < MIN_SECONDS:
        raise IdentificationError(
            f"too short: the recordings hold {seconds:.2f} s of balancing (RUNNING cycles with "
            f"both encoders fresh); identification needs at least {MIN_SECONDS:g} s")
    held = ({"ballscrew_efficiency": base.ballscrew_efficiency} if cart_mass_kg is None
            else {"cart_mass_kg": cart_mass_kg})
    start = dataclasses.replace(base, **held)
    free = [n for n in PARAMETERS if n not in held]
    floor = cart_noise_floor(segments, rate_hz)
    fit = _fit_lags(segments, start, free, rate_hz)
    if fit.residual_rms[0] > ADEQUATE * floor:
        fit = _fit_motion(segments, start, free, rate_hz, floor, fit, seconds)
    estimates = {name: Estimate(name, v, v, v, held=True) for name, v in held.items()}
    for i, name in enumerate(free):
        v, half = float(fit.x[i]), SIGMAS * math.sqrt(max(float(fit.cov[i, i]), 0.0))
        estimates[name] = _estimate(name, v, half)  # half inf: the data do not move it
    # The length again, from the angle itself: 10x tighter than from θ's second difference.
    ls, sigma, allowance = stick_length(segments, rate_hz, base.gravity_mps2,
                                        stick_rad_per_count, fit.rest_below_mps)
    estimates["stick_half_length_m"] = _estimate("stick_half_length_m", ls,
                                                 SIGMAS * sigma + allowance)
    ident = Identification(
        estimates={name: estimates[name] for name in PARAMETERS},
        plant=dataclasses.replace(fit.plant, stick_half_length_m=ls), seconds=seconds,
        segments=len(segments), sources=sorted({s.source for s in segments}),
        lag_cycles=fit.lag, command_delay_cycles=command_delay_cycles(segments),
        residual_rms=fit.residual_rms, signal_rms=fit.signal_rms,
        rest_below_mps=fit.rest_below_mps, noise_floor=floor,
        fit_wall_s=time.perf_counter() - t0)
    _check_determined(ident, segments)
    return ident


@dataclass(frozen=True)
class _Fit:
    x: np.ndarray  # the free parameters
    cov: np.ndarray
    plant: PlantParams
    lag: int
    residual_rms: tuple[float, float]  # m/s^2, rad/s^2, the length as fitted here
    signal_rms: tuple[float, float]
    rest_below_mps: float
    kept_s: float  # of samples fitted


def _fit_motion(segments: list[Segment], start: PlantParams, free: list[str], rate_hz: float,
                floor: float, all_fitted: _Fit, seconds: float) -> _Fit:
    """The fit to the cart's motion alone: a cart at rest or creeping is held by whatever
    friction it takes, which no model of its motion predicts. The slowest speed of
    MOVING_MPS below which leaving the samples out leaves a fit; refused when none does, or
    when what is left is under MIN_MOVING_S (`all_fitted`, the fit to every sample, for
    the refusal's figures)."""
    for moving in MOVING_MPS:
        fit = _fit_lags(segments, start, free, rate_hz, rest_below_mps=moving)
        if fit.kept_s < MIN_MOVING_S:
            raise IdentificationError(
                f"too little motion: the cart moved faster than {moving:g} m/s (and "
                f"{REST_GUARD_S:g} s or more from slower) for {fit.kept_s:.1f} s of the "
                f"{seconds:.0f} s. Slower, it may be at rest or creeping stick-slip, held by "
                "Coulomb friction, which the model does not describe: fitted to all of it, "
                f"the cart's residual is {all_fitted.residual_rms[0] / floor:.0f} times the "
                f"encoders' noise (at most {ADEQUATE:g} times is a fit). The fit needs "
                f"{MIN_MOVING_S:g} s of motion: an excitation that moves the cart beyond the "
                "band (deadzone and friction), larger (gains with more room, designed for "
                "the band `rtctl commission` measures) or longer")
        if fit.residual_rms[0] <= ADEQUATE * floor:
            return fit
    raise IdentificationError(
        f"the model does not explain the cart's motion: the fit leaves "
        f"{fit.residual_rms[0]:.3g} m/s^2 RMS of its acceleration (below {LOWPASS_HZ:g} Hz), "
        f"{fit.residual_rms[0] / floor:.0f} times what the encoders' noise accounts for "
        f"({floor:.3g} m/s^2; at most {ADEQUATE:g} times is taken as a fit), with the cart "
        f"slower than {MOVING_MPS[-1]:g} m/s left out. Something it lacks acts on the cart "
        "(friction other than Coulomb and viscous, backlash, a platform that moves), or the "
        "recording is of another rig")


def _fit_lags(segments: list[Segment], start: PlantParams, free: list[str], rate_hz: float,
              rest_below_mps: float = 0.0) -> _Fit:
    """The fit at the torque's lag (of LAGS) that fits best, with its covariance."""
    lp = _lowpass(rate_hz)
    # Weights: each channel by its residual at no lag, so that the precise cart equation is
    # not drowned by the stick's rounding (10000 counts/rev: 0.2 rad/s^2 of noise here).
    first = [_prepare(s, 0, rate_hz, rest_below_mps) for s in segments]
    scale = _residual_rms(first, _fit(first, start, free, lp, _measured_rms(first)), start,
                          free, lp)
    fits = []
    for lag in LAGS:
        preps = first if lag == 0 else [_prepare(s, lag, rate_hz, rest_below_mps)
                                        for s in segments]
        fits.append((_fit(preps, start, free, lp, scale), lag, preps))
    result, lag, preps = min(fits, key=lambda f: f[0].cost)
    x = result.x
    plant = dataclasses.replace(start, **dict(zip(free, map(float, x), strict=True)))
    jac = _jacobian(lambda v: _residuals(v, preps, start, free, lp, scale), x, free)
    measured = np.hstack([p.measured[:, p.keep] for p in preps])
    residual = np.hstack([(_predicted(p, plant, lp) - p.measured)[:, p.keep] for p in preps])
    rms = lambda a: float(np.sqrt(np.mean(a**2)))  # noqa: E731
    return _Fit(x, _sandwich(jac, result.fun, preps, rate_hz), plant, lag,
                (rms(residual[0]), rms(residual[1])), (rms(measured[0]), rms(measured[1])),
                rest_below_mps, sum(int(p.keep.sum()) for p in preps) / rate_hz)


def cart_noise_floor(segments: list[Segment], rate_hz: float) -> float:
    """What the cart encoder's noise and rounding alone leave in the fit's filtered
    acceleration (m/s^2 RMS): their size from the second difference above 100 Hz (where the
    cart's motion has no power left), through the second difference and the fit's low-pass."""
    sigma_m = encoder_noise([s.x_c_m for s in segments], rate_hz)
    impulse = np.zeros(int(4 * rate_hz) + 1)
    impulse[len(impulse) // 2] = 1.0
    response = _lowpass(rate_hz)(np.diff(impulse, 2)) * rate_hz**2
    return max(sigma_m * float(np.sqrt(np.sum(response**2))), 1e-12)


def encoder_noise(positions: list[np.ndarray], rate_hz: float) -> float:
    """The white noise (rounding included) on an encoder's readings, 1 sigma in their unit:
    from their second difference above NOISE_ABOVE_HZ, where the rig's motion has no power
    left."""
    hp = signal.butter(4, NOISE_ABOVE_HZ, fs=rate_hz, btype="high", output="sos")
    d2 = np.concatenate([signal.sosfiltfilt(hp, np.diff(x, 2)) for x in positions])
    # Δ² of white noise of σ has variance 6σ²; the high-pass keeps that share of it.
    return float(np.std(d2)) / math.sqrt(6.0 * _kept_share(hp, rate_hz))


def _kept_share(sos: np.ndarray, rate_hz: float) -> float:
    """The share of a second difference of white noise that `sos` (zero-phase) keeps."""
    w, h = signal.sosfreqz(sos, worN=4096, fs=rate_hz)
    power = (2 * np.sin(np.pi * w / rate_hz)) ** 4  # |1 - e^{-jw}|^4
    return float(np.sum(power * np.abs(h) ** 4) / np.sum(power))


def stick_length(segments: list[Segment], rate_hz: float, gravity_mps2: float,
                 rad_per_count: float, moving_mps: float = 0.0) -> tuple[float, float, float]:
    """The stick's half-length from its angle itself, not its second difference: over each
    STICK_WINDOW_S window, θ + b·x_c obeys z̈ = a(z − b·x_c) with a = 3g/(4 l_s), b = 3/(4 l_s)
    (eq. 22, small angles; x_c as measured, the cart's encoder being 300 times finer); the
    window's start (z, ż) is fitted, l_s over all. Returns (l_s, sigma, allowance) in m: the
    allowance is what the angle encoder's errors can bias it by, σ²/var θ of it, σ² its
    measured noise's variance, at least its rounding's q²/12. `moving_mps`: only the
    windows where the cart (its speed filtered) is faster than this throughout: where
    friction holds it, its stops need not obey the model (a simulated Karnopp stop biased
    the length -2 % on exact states)."""
    dt, w = 1.0 / rate_hz, max(10, round(STICK_WINDOW_S * rate_hz))
    lp = _lowpass(rate_hz)
    windows = []
    for seg in segments:
        speed = np.abs(lp(np.diff(seg.x_c_m) * rate_hz)) if moving_mps else None
        windows += [(seg.theta_rad[i:i + w], seg.x_c_m[i:i + w])
                    for i in range(0, seg.cycles - w + 1, w)
                    if speed is None or np.min(speed[i:i + w - 1]) >= moving_mps]
    theta = np.array([t for t, _ in windows])
    xc = np.array([x for _, x in windows])

    def residuals(ls: float) -> np.ndarray:
        a, b = 3 * gravity_mps2 / (4 * ls), 3 / (4 * ls)
        m = expm(np.array([[0.0, 1.0, 0.0], [a, 0.0, -a * b], [0.0, 0.0, 0.0]]) * dt)
        Ad, Bd = m[:2, :2], m[:2, 2]
        # The free responses from z = 1 and ż = 1, and the forced one from x_c (held at
        # each interval's mean), from rest at each window's start.
        free = np.empty((2, w))
        e = np.eye(2)
        for k in range(w):
            free[:, k] = e[0]
            e = Ad @ e
        num, den = signal.ss2tf(Ad, Bd[:, None], np.array([[1.0, 0.0]]), np.zeros((1, 1)))
        u = 0.5 * (xc[:, 1:] + xc[:, :-1])
        # lfilter's output k is the response at sample k to intervals 0..k-1 (num[0] = 0):
        # the last interval's input is not needed, so u is padded by one.
        forced = signal.lfilter(num[0], den, np.hstack([u, u[:, -1:]]), axis=1)
        y = theta + b * xc - forced
        coef, *_ = np.linalg.lstsq(free.T, y.T, rcond=None)
        return (y - (free.T @ coef).T).ravel()

    if not windows:
        raise IdentificationError(
            f"no stretch of the recordings is as long as {STICK_WINDOW_S:g} s"
            + (f" with the cart moving faster than {moving_mps:g} m/s" if moving_mps else ""))
    best = optimize.minimize_scalar(lambda ls: float(np.sum(residuals(ls) ** 2)),
                                    bounds=PARAMETERS["stick_half_length_m"][1:],
                                    method="bounded", options={"xatol": 1e-7})
    ls = float(best.x)
    r0 = residuals(ls)
    h = 1e-6 * ls
    jac = (residuals(ls + h) - r0) / h
    per_window = (jac * r0).reshape(len(windows), w).sum(axis=1)  # windows as clusters
    curvature = float(np.sum(jac**2))
    sigma = math.sqrt(float(np.sum(per_window**2))) / curvature if curvature > 0 else math.inf
    # The angle's errors shorten the length by their variance over the angle's (attenuation:
    # -1.4 % at 1.7 counts of noise on a drawn rig, every quarter of its run alike).
    errors = max(encoder_noise([s.theta_rad for s in segments], rate_hz) ** 2,
                 rad_per_count**2 / 12)
    spread = float(np.var(theta))
    allowance = ls * errors / spread if spread > 0 else math.inf
    return ls, sigma, allowance


def _measured_rms(preps: list[_Prepared]) -> np.ndarray:
    rms = np.array([np.sqrt(np.mean(np.hstack([p.measured[c, p.keep] for p in preps]) ** 2))
                    for c in (0, 1)])
    return np.where(rms > 0, rms, 1.0)


def _residual_rms(preps: list[_Prepared], result: optimize.OptimizeResult, start: PlantParams,
                  free: list[str], lp) -> np.ndarray:
    plant = dataclasses.replace(start, **dict(zip(free, map(float, result.x), strict=True)))
    r = np.hstack([(_predicted(p, plant, lp) - p.measured)[:, p.keep] for p in preps])
    return np.maximum(np.sqrt(np.mean(r**2, axis=1)), 1e-3 * _measured_rms(preps))


def _estimate(name: str, value: float, half: float) -> Estimate:
    """value ± half, at least ± MIN_HALF_WIDTH of it, not below the parameter's bound."""
    half = max(half, MIN_HALF_WIDTH * abs(value))
    return Estimate(name, value, max(value - half, PARAMETERS[name][1]), value + half)


def _fit(preps: list[_Prepared], start: PlantParams, free: list[str], lp, scale: np.ndarray
         ) -> optimize.OptimizeResult:
    """least_squares over the free parameters, each channel's residual over its `scale`."""

    x0 = np.array([getattr(start, n) for n in free], float)
    lo = np.array([PARAMETERS[n][1] for n in free])
    hi = np.array([PARAMETERS[n][2] for n in free])
    x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)
    return optimize.least_squares(_residuals, x0, bounds=(lo, hi), x_scale="jac",
                                  diff_step=1e-4, max_nfev=200,
                                  args=(preps, start, free, lp, scale))


def _residuals(x: np.ndarray, preps: list[_Prepared], start: PlantParams, free: list[str], lp,
               scale: np.ndarray) -> np.ndarray:
    plant = dataclasses.replace(start, **dict(zip(free, map(float, x), strict=True)))
    return np.concatenate([((_predicted(p, plant, lp) - p.measured) / scale[:, None])
                           [:, p.keep].ravel() for p in preps])


def _jacobian(f, x: np.ndarray, free: list[str]) -> np.ndarray:
    """Forward differences at the estimate, a step of 1e-4 of each parameter's size, away
    from the lower bound (where a friction's estimate may sit, at 0)."""
    f0 = f(x)
    cols = []
    for i, name in enumerate(free):
        h = 1e-4 * max(abs(x[i]), TYPICAL[name])
        step = x.copy()
        step[i] += h if x[i] + h <= PARAMETERS[name][2] else -h
        cols.append((f(step) - f0) / (step[i] - x[i]))
    return np.column_stack(cols)


def _sandwich(jac: np.ndarray, fun: np.ndarray, preps: list[_Prepared], rate_hz: float
              ) -> np.ndarray:
    """The parameters' covariance, robust to residuals correlated within BLOCK_S blocks:
    (JᵀJ)⁻¹ (Σ_b J_bᵀ r_b r_bᵀ J_b) (JᵀJ)⁻¹."""
    block = max(1, int(BLOCK_S * rate_hz))
    ids, offset = [], 0
    for p in preps:
        b = np.nonzero(p.keep)[0] // block + offset
        ids.append(np.tile(b, 2))
        offset = int(b.max()) + 1 if len(b) else offset
    cluster = np.concatenate(ids)
    g = jac * fun[:, None]
    meat_rows = np.zeros((offset, jac.shape[1]))
    np.add.at(meat_rows, cluster, g)
    jtj = jac.T @ jac
    scale = np.sqrt(np.maximum(np.diag(jtj), 1e-300))
    # A direction the data do not move at all (no excitation) has no finite variance.
    if np.linalg.cond(jtj / np.outer(scale, scale)) > 1e12:
        return np.full_like(jtj, math.inf)
    bread = np.linalg.inv(jtj)
    n_c = offset
    return bread @ (meat_rows.T @ meat_rows) @ bread * (n_c / max(n_c - 1, 1))


def _check_determined(ident: Identification, segments: list[Segment]) -> None:
    """Refuse numbers the data do not pin down: say which, by how much, and what to do."""
    loose = []
    for name, limit in WELL_DETERMINED.items():
        e = ident.estimates[name]
        if e.held:
            continue
        spread = (e.high - e.low) / 2 / max(abs(e.value), 1e-12)
        if not spread <= limit:
            how = f"+/-{spread:.0%}" if math.isfinite(spread) else "not at all"
            loose.append(f"{name} {how} ({SHOWS_IN[name]})")
    if loose:
        torque = np.concatenate([s.torque_actual_Nm for s in segments])
        theta = np.concatenate([s.theta_rad for s in segments])
        rms = float(np.sqrt(np.mean(torque**2)))
        rest = f"; {ident.rest_left_out}" if ident.rest_below_mps else ""
        figures = (f"the torque's RMS {rms:.4f} N*m against a deadzone of about "
                   f"{ident.plant.deadzone_Nm:.4f} N*m, the stick's angle RMS "
                   f"{float(np.sqrt(np.mean(theta**2))):.4f} rad over {ident.seconds:.0f} s"
                   f"{rest}")
        if rms > PLENTY_OF_TORQUE * ident.plant.deadzone_Nm:
            raise IdentificationError(
                "the recordings do not determine " + "; ".join(loose)
                + f" (+/-{SIGMAS:g} sigma; {limit:.0%} or better needed) although the torque "
                f"was ample, {figures}: this motion is not what the model describes (an end "
                "stop met, the torque at its limit, a wrong scale or sign). Look at the run "
                "(`rtctl plot`) before identifying from it")
        raise IdentificationError(
            "the recordings do not determine " + "; ".join(loose)
            + f" (+/-{SIGMAS:g} sigma; {limit:.0%} or better needed): too little excitation "
            f"for it, {figures}. Record a longer run with `rtctl identify --excite` (a PRBS "
            "torque while balancing), or one with more room: gains designed for this rig's "
            "measured band leave a larger excitation")


def predict(seg: Segment, ident: Identification, rate_hz: float,
            horizon_s: float = PREDICTION_S) -> tuple[np.ndarray, np.ndarray]:
    """x_c (m) and θ (rad) as the identified model predicts them over `horizon_s` from the
    measured state at the start of each window, with the recorded torque (RK4, one step per
    cycle): what `rtctl identify` plots against the measured ones."""
    plant, dt = ident.plant, 1.0 / rate_hz
    prep = _prepare(seg, ident.lag_cycles, rate_hz)
    n = len(prep.torque)  # intervals; samples 0..n
    xc = seg.x_c_m[max(-ident.lag_cycles, 0):][:n + 1]
    th = seg.theta_rad[max(-ident.lag_cycles, 0):][:n + 1]
    tau = deadzone(prep.torque, plant.deadzone_Nm)
    window = max(1, round(horizon_s * rate_hz))
    out = np.empty((2, n + 1))
    x: tuple[float, ...] = ()
    for k in range(n + 1):
        if k % window == 0:
            j = min(max(k - 1, 0), n - 1)  # the speeds around sample k
            x = (xc[k], 0.5 * (prep.xc_dot_filtered[j] + prep.xc_dot_filtered[min(k, n - 1)]),
                 th[k], 0.5 * (prep.thetadot_filtered[j]
                               + prep.thetadot_filtered[min(k, n - 1)]))
        out[:, k] = x[0], x[2]
        if k < n:
            x = rk4_step(lambda s, _t, u=float(tau[k]): nonlinear_derivative(
                plant, s, u, 0.0, 0.0, plant.coulomb_friction_N), x, 0.0, dt)
    return out[0], out[1]
