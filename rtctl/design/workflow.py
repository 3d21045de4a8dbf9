"""Offline gain workflow shared by the CLI and the tools: synthesize → certify → gain file.

Kept apart from `synth` (the LMIs) and `certify` (the checks) so that each of those stays
one job; this module knows how a design becomes a `GainFile` and how a gain file is judged
against a rig.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from rtctl.config import EstimatorKind, RigConfig
from rtctl.design import certify, timing
from rtctl.design.estimator_model import EstimatorSpec
from rtctl.design.gains import GainFile
from rtctl.design.observer import design_observer, redesign_at, sensor_sigma
from rtctl.design.plant import BAND_KEYS, Polytope, rig_polytope
from rtctl.driver_setup import driver_units
from rtctl.errors import RtctlError, UnavailableError


class SynthUnavailableError(UnavailableError):
    """cvxpy/clarabel are not installed; the message says how to get them."""


def load_synth():
    try:
        from rtctl.design import synth
    except ImportError as exc:
        raise SynthUnavailableError(
            f"this needs the LMI solver ({exc.name} is not installed): "
            "pip install 'rtctl[synth]'"
        ) from None
    return synth


@dataclass
class Judgement:
    """A gain file judged against a rig at one loop rate."""

    report: certify.Report
    cert: certify.Certificate
    searched_certificate: bool
    alpha: float | None
    alpha_note: str
    timing_note: str = ""  # the timing certificate's verdict in a line
    timing_holds: bool = False


class GainShapeError(RtctlError):
    """A gain whose shape does not fit the rig."""


def check_shape(model: Polytope, K: np.ndarray, source: str) -> None:
    if K.shape != (model.m, model.n):
        raise GainShapeError(f"{source}: K has shape {K.shape}; this rig needs "
                             f"({model.m}, {model.n}) (inputs x states)")


def config_estimator(cfg: RigConfig) -> EstimatorSpec:
    """`[estimator]`: what runs with a gain file that names no estimator."""
    return EstimatorSpec(cfg.estimator.kind, cfg.estimator.cutoff_hz)


def estimator_for(gain: GainFile, cfg: RigConfig) -> EstimatorSpec:
    """The estimator a gain runs with: its file's, or else the config's."""
    return gain.estimator if gain.estimator is not None else config_estimator(cfg)


def encoder_counts(cfg: RigConfig) -> tuple[float, float]:
    """One count of the cart's and the stick's encoders, in m and rad."""
    u = driver_units(cfg.sensors, cfg.plant)
    return u.cart_m_per_count, u.stick_rad_per_count


def design_estimator(cfg: RigConfig, model: Polytope, kind: str) -> EstimatorSpec:
    """The estimator `rtctl gains synth` stores: an observer designed from `[estimator]`'s
    noise, or a difference estimator."""
    if kind == EstimatorKind.OBSERVER:
        sigma = sensor_sigma(encoder_counts(cfg), cfg.estimator.extra_sensor_noise_counts)
        return EstimatorSpec(kind, observer=design_observer(
            model, cfg.control.rate_hz, sigma, cfg.estimator.process_noise_scale))
    return EstimatorSpec(kind, cfg.estimator.cutoff_hz)


def with_estimator(cfg: RigConfig, model: Polytope, gain: GainFile, kind: str,
                   name: str | None = None) -> tuple[GainFile, Judgement]:
    """The same K and certificate with the estimator `kind` designed for this rig, judged
    at the config's rate (the caller writes it only if it passed)."""
    if gain.cert is None:
        raise GainShapeError(f"{gain.name or 'gain'}: a bare K; certify it first with "
                             "`rtctl gains verify`, then give it an estimator")
    new = dataclasses.replace(gain, estimator=design_estimator(cfg, model, kind),
                              name=name or f"{gain.name}-{kind}"[:100], checks={}, sha256="",
                              timing=None,  # certified with the old estimator
                              description=f"{gain.description}; with the {kind} estimator of "
                                          "`rtctl gains estimator`")
    j = judge(model, new, cfg.control.rate_hz, cfg.control.torque_limit_Nm,
              cfg.design.check_tol, est=new.estimator, counts=encoder_counts(cfg))
    new.checks = checks_record(j)
    return new, j


def judge(model: Polytope, gain: GainFile, rate_hz: float, torque_limit_Nm: float,
          tol: float, with_margin: bool = True,
          est: EstimatorSpec = certify.PAPER_ESTIMATOR,
          counts: tuple[float, float] | None = None, min_rate: bool = True) -> Judgement:
    """All checks of a gain at a rate, with the estimator it runs with (`est`: see
    `estimator_for`); a bare K first gets the best certificate we can find (one whose set
    keeps |Kx| within the torque limit, which the checks require). `counts` (m, rad per
    count): the encoders, for the sampled loop's disturbance margin. `min_rate`: scan for
    the lowest safe rate (seconds; the daemon's start-up and installs need this rate only)."""
    check_shape(model, gain.K, gain.name or "gain")
    searched = gain.cert is None
    cert = gain.cert
    if cert is None:
        synth = load_synth()
        opts = synth.SynthOptions(torque_limit_Nm=torque_limit_Nm)
        cert = synth.certificate_for_gain(model, gain.K, opts).cert
    half = (0.5 * counts[0], 0.5 * counts[1]) if with_margin and counts else None
    report = certify.verify(model, gain.K, cert, rate_hz, torque_limit_Nm, tol, gain.rounding,
                            est, redesign_at(model, est), half, min_rate=min_rate)
    timing_note, timing_holds = _timing_verdict(model, gain, rate_hz, est)
    alpha, note = None, ""
    if with_margin:
        try:
            alpha = load_synth().disturbance_margin(model, K=gain.K).alpha
        except SynthUnavailableError as exc:
            note = str(exc)
        except Exception as exc:  # a solver that cannot say is reported, not fatal
            note = f"not computed: {exc}"
    return Judgement(report, cert, searched, alpha, note, timing_note, timing_holds)


def _timing_verdict(model: Polytope, gain: GainFile, rate_hz: float, est: EstimatorSpec
                    ) -> tuple[str, bool]:
    """Whether the file's timing certificate holds on this rig at this rate, in a line.
    Not one of the gain's checks: K is certified without it; a daemon only takes its
    supervisor limits from a timing certificate that holds."""
    t = gain.timing
    if t is None:
        return ("not certified: the file has no timing certificate (`rtctl gains timing` "
                "searches one)"), False
    if t.rate_hz != rate_hz:
        return (f"not certified at {rate_hz:g} Hz: the file's timing certificate is for "
                f"{t.rate_hz:g} Hz"), False
    failed = [c for c in timing.check(model, gain.K, est, t) if not c.passed]
    if failed:
        return (f"the file's timing certificate does not hold on this rig: {failed[0].name} "
                f"{failed[0].detail} ({len(failed)} check(s) failed)"), False
    limits = timing.supervisor_limits(t)
    return (f"{t.describe()}; the supervisor's limits: stale_cycles {limits['stale_cycles']}, "
            f"overrun_streak {limits['overrun_streak']}"), True


def with_timing(cfg: RigConfig, model: Polytope, gain: GainFile, spacing_limit_cycles: int
                ) -> tuple[GainFile, timing.TimingCertificate | None]:
    """The same file with the timing certificate searched for its K and estimator at the
    config's rate (None: not even one lost reply or a one-period stall is certified)."""
    load_synth()  # the LMIs need cvxpy: say so before any work
    rate = cfg.control.rate_hz
    est = estimator_for(gain, cfg)
    if est.observer is not None and est.observer.rate_hz != rate:
        raise GainShapeError(f"{gain.name or 'gain'}: its observer is designed for "
                             f"{est.observer.rate_hz:g} Hz; the config's loop runs at {rate:g} "
                             "Hz (`rtctl gains estimator --rate` gives K one for it)")
    cert = timing.search(model, gain.K, est, rate, spacing_limit_cycles)
    return dataclasses.replace(gain, timing=cert, sha256=""), cert


def design_record(cfg: RigConfig, model: Polytope, problem: str, opts: object,
                  w_upper: np.ndarray, w_lower: np.ndarray) -> dict:
    """What a gain was designed from, as stored in the gain file's `design` object."""
    return {
        "problem": problem,
        "plant": dataclasses.asdict(cfg.plant),
        "plant_intervals": {n: list(iv) for n, iv in cfg.plant_intervals.given().items()},
        "platform": dataclasses.asdict(cfg.platform),
        "zdd_vertices_mps2": list(model.zdd_vertices_mps2),
        "A": model.A.tolist(),
        "Bu": model.Bu.tolist(),
        "Bw": model.Bw.tolist(),
        "w_upper": [float(x) for x in w_upper],
        "w_lower": [float(x) for x in w_lower],
        "options": dataclasses.asdict(opts),
    }


def describe_polytope(cfg: RigConfig, model: Polytope) -> str:
    """"polytope: 32 vertices (the 2 extremes of zdd_p at 16 corners of ...)"."""
    given = cfg.plant_intervals.given()
    shaping = [f"{n} [{lo:g}, {hi:g}]" for n, (lo, hi) in given.items() if n not in BAND_KEYS]
    band = f"; actuator band +/-{model.w_upper[0]:.4g} N*m"
    if comp := cfg.control.deadzone_compensation_Nm:
        band += f" (the deadzone less [control] deadzone_compensation_Nm = {comp:g} N*m)"
    if not shaping:
        return f"polytope: {model.q} vertices (the extremes of zdd_p, eq. 30){band}"
    return (f"polytope: {model.q} vertices (the 2 extremes of zdd_p at {model.q // 2} corners "
            f"of [plant_intervals] " + ", ".join(shaping) + ")" + band)


def checks_record(j: Judgement) -> dict:
    r = j.report
    return {
        "passed": r.passed,
        "rates_hz": [r.rate_hz],
        "min_margin": min(c.margin for c in r.checks),
        "min_stable_rate_hz": r.min_stable_rate_hz,
        "saturation_Nm": r.saturation_Nm,
        "torque_limit_Nm": r.torque_limit_Nm,
        "disturbance_margin": j.alpha,
        "sampled_disturbance_margin": r.sampled_margin,
        "estimator": str(r.estimator.kind),
    }


def format_judgement(j: Judgement, every_check: bool = True) -> str:
    """A report a person reads: each check with its margin (`every_check` False: the failed
    ones and a line for the rest), then the rate and the margins."""
    r = j.report
    lines = []
    if j.searched_certificate:
        lines.append(f"no certificate in the file: searched one for this fixed K "
                     f"(tau_inv = {j.cert.tau_inv:.4g}, eps = {j.cert.eps:.4g})")
    width = max(len(c.name) for c in r.checks)
    passed = [c for c in r.checks if c.passed]
    if not every_check and passed:
        least = min(passed, key=lambda c: c.margin)
        lines.append(f"  pass  {len(passed)} of {len(r.checks)} checks, the least margin "
                     f"{least.margin:+.3e} ({least.name})")
    for c in r.checks if every_check else [c for c in r.checks if not c.passed]:
        verdict = "pass" if c.passed else "FAIL"
        within = " (within printed rounding)" if c.passed and c.value > -c.tol else ""
        slack = f"  rounding allowance {c.slack:.3g}" if c.slack else ""
        lines.append(f"  {verdict}  {c.name:<{width}}  margin {c.margin:+.3e}{slack}{within}")
        if not c.passed:
            lines.append(f"        {c.detail}")
    lines.append(f"estimator: {r.estimator.describe()}")
    radii = (", ".join(f"{x:.6f}" for x in r.spectral_radius) if every_check
             or len(r.spectral_radius) <= 2 else f"{min(r.spectral_radius):.6f} to "
             f"{max(r.spectral_radius):.6f} over {len(r.spectral_radius)} vertices"
             ) or "not computed"
    lines.append(f"discrete loop at {r.rate_hz:g} Hz: spectral radius per vertex {radii}")
    redesigned = " (the observer redesigned for each rate)" if r.estimator.observer else ""
    if not r.min_rate_scanned:
        lines.append("minimum safe loop rate: not scanned (the checks at this rate only)")
    elif r.min_stable_rate_hz is None:
        lines.append("minimum safe loop rate: none (unstable at every rate scanned)")
    else:
        lines.append(f"minimum safe loop rate: {r.min_stable_rate_hz:.0f} Hz{redesigned}")
    sat = ", ".join(f"{s:.3f}" for s in r.saturation_Nm)
    limit = r.torque_limit_Nm
    verdict = ""
    if limit is not None:
        fits = "within" if max(r.saturation_Nm) <= limit else "EXCEEDS"
        verdict = f" (torque limit {limit:g} N*m: {fits})"
    lines.append(f"max |Kx| on the certified set x'Px <= 1: {sat} N*m{verdict}")
    lines.append(f"ultimate bound: x'Px <= tau_inv = {j.cert.tau_inv:.4g}")
    if j.timing_note:
        lines.append(f"timing faults: {j.timing_note}")
    if j.alpha is not None:
        lines.append(f"disturbance margin: alpha = {j.alpha:.3f} (the design bounds times alpha"
                     " are still certified for this K)")
    elif j.alpha_note:
        lines.append(f"disturbance margin: {j.alpha_note}")
    if r.sampled:
        worst = max(r.sampled, key=lambda b: b.xc_from_w_m + b.xc_from_rounding_m)
        lines.append(
            f"sampled loop at {r.rate_hz:g} Hz with its estimator: worst-case ultimate |x_c| "
            f"{worst.xc_from_w_m:.4f} m from the disturbance + {worst.xc_from_rounding_m:.5f} m "
            f"from the encoders' rounding, |u| {worst.u_from_w_Nm:.3f} + "
            f"{worst.u_from_rounding_Nm:.3f} N*m; disturbance margin alpha = "
            f"{r.sampled_margin:.2f} (within the track +/-{r.track_half_length_m:g} m)")
    failed = r.failed()
    lines.append("VERIFIED" if not failed else
                 f"NOT VERIFIED: {len(failed)} check(s) failed: "
                 + "; ".join(c.name for c in failed))
    return "\n".join(lines)


def verify_for_rig(cfg: RigConfig, model: Polytope, gain: GainFile,
                   rate_hz: float | None = None, torque_limit_Nm: float | None = None, *,
                   with_margin: bool = True, min_rate: bool = True) -> Judgement:
    """A gain file judged on this rig, as stored (never redesigned): at `rate_hz` (default
    [control] rate_hz) and `torque_limit_Nm` (default [control]'s), with the estimator it
    carries (else the config's). The CLI's verify, the daemon's start-up and its installs'
    verifier all judge with this."""
    return judge(model, gain, cfg.control.rate_hz if rate_hz is None else rate_hz,
                 cfg.control.torque_limit_Nm if torque_limit_Nm is None else torque_limit_Nm,
                 cfg.design.check_tol, with_margin=with_margin, est=estimator_for(gain, cfg),
                 counts=encoder_counts(cfg), min_rate=min_rate)


def verdict(j: Judgement) -> dict:
    """A judgement as the verifier process reports it (one JSON object)."""
    return {"passed": j.report.passed, "failed": [c.name for c in j.report.failed()],
            "timing_holds": j.timing_holds, "min_stable_rate_hz": j.report.min_stable_rate_hz,
            "report": format_judgement(j)}


@dataclass
class Synthesis:
    """A gain designed for a rig and judged there; `gain.checks` is filled only if it
    passed (`passed`), and only then should it be stored."""

    model: Polytope
    design: object  # synth.Design: K, the certificate, the solver's status and times
    gain: GainFile
    judgement: Judgement
    lines: list[str]  # what was designed, as the CLI prints it

    @property
    def passed(self) -> bool:
        return self.judgement.report.passed


def synth_for_rig(cfg: RigConfig, name: str, estimator: str = "observer", *,
                  gamma0: float | None = None, weights: tuple[float, float] | None = None,
                  track: bool = True, torque_limit_Nm: float | None = None,
                  solver: str = "CLARABEL", free_disturbance: bool = False) -> Synthesis:
    """Problem (33) (or (15) with `free_disturbance`) over the config's polytope ([plant],
    [plant_intervals], [platform]), the estimator designed with it, all checks at the
    config's rate: the synthesize → certify half of the workflow; storing is the caller's.
    `torque_limit_Nm`: the torque limit as a constraint of the LMIs (default none)."""
    model = rig_polytope(cfg)
    synth = load_synth()
    w = weights or (cfg.design.weight_tau_inv, cfg.design.weight_Y)
    opts = synth.SynthOptions(
        gamma0=cfg.design.gamma0 if gamma0 is None else gamma0, weight_tau_inv=w[0],
        weight_Y=w[1], track=track, torque_limit_Nm=torque_limit_Nm,
        margin=cfg.design.lmi_margin, solver=solver)
    lines = [describe_polytope(cfg, model)]
    if free_disturbance:
        d = synth.synthesize_free_disturbance(model, opts)
        bounds = ", ".join(f"[{lo:.4g}, {hi:.4g}]" for lo, hi in zip(d.w_lower, d.w_upper,
                                                                     strict=True))
        lines.append(f"problem (15): certified disturbance bounds per channel {bounds} "
                     f"(design bounds {model.w_upper.tolist()})")
    else:
        d = synth.synthesize(model, opts)
    lines.append(f"problem {d.problem}: {d.solver} {d.status}, objective {d.objective:.4f}, "
                 f"synthesis time {d.wall_s:.3f} s (canonicalization + solve; solver "
                 f"{d.solve_s:.3f} s)")
    lines.append("K = [" + " ".join(f"{k:.4f}" for k in d.K.ravel()) + "]"
                 f"  tau_inv = {d.cert.tau_inv:.4f}  eps = {d.cert.eps:.4g}")
    gain = GainFile(
        K=d.K, cert=d.cert, name=name, description=f"problem {d.problem} on rig '{cfg.rig.name}'",
        design=design_record(cfg, model, d.problem, opts, d.w_upper, d.w_lower),
        solver={"name": d.solver, "status": d.status, "objective": d.objective,
                "wall_s": d.wall_s, "solve_s": d.solve_s},
        estimator=design_estimator(cfg, model, estimator))
    lines.append(f"estimator: {gain.estimator.describe()}")
    j = judge(model, gain, cfg.control.rate_hz, cfg.control.torque_limit_Nm,
              cfg.design.check_tol, est=gain.estimator, counts=encoder_counts(cfg))
    if j.report.passed:
        gain.checks = checks_record(j)
    return Synthesis(model, d, gain, j, lines)
