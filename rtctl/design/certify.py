# Over 450 lines: every check a gain file must pass, side by side, so one report names them all.
"""Checks of a state-feedback gain that need no solver: numpy (and scipy's expm) only.

A gain is judged on three things, each a list of named checks with a margin:
- the LMI certificate of Theorem 1 / Corollary 1 (eqs. 8, 10, 32), recomputed from
  (K, P, τ1⁻¹, ε̂) by eigenvalues at every vertex and disturbance corner;
- the discrete-time loop the daemon really runs: ZOH at the loop rate, the estimator it runs
  with (finite differences, the filtered derivative or the observer, as a linear system), and
  the one-cycle actuation delay of the RPDO applied at the next SYNC; its worst-case ultimate
  bounds from the disturbance and the encoders' rounding (the sampled disturbance margin);
- saturation: the largest |Kx| on the certified set {xᵀPx ≤ 1}, √(K Q Kᵀ), against the
  drive's torque limit: a gain that asks for more than the drive gives is refused.

Every strict inequality "v < 0" is checked as v ≤ −tol: a solver's "optimal" is never
trusted on its own, and a certificate that only holds to the solver's tolerance fails.
Arithmetic that overflows is a refusal (`NumericalRangeError`), never a warning.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm

from rtctl.design.estimator_model import (
    MEASURED,
    PAPER_ESTIMATOR,
    EstimatorSpec,
    linear_estimator,
)
from rtctl.design.plant import INPUT_NAMES, INPUT_UNITS, Polytope
from rtctl.errors import RtctlError

DEFAULT_TOL = 1e-7
# The most a printed certificate's rounding may excuse, as a fraction of each check's own
# scale. The paper's K* misses (10) by 1.48e-3 against ||M|| = 1.2e4, i.e. 1.2e-7 of it;
# 1e-6 leaves it 8x room and no more.
ROUNDING_SLACK_MAX_REL = 1e-6
# The scan for the lowest stable rate, Hz; above the top the continuous loop decides.
RATE_SCAN_HZ = (10.0, 100_000.0)


class NumericalRangeError(RtctlError):
    """The checks overflowed: a gain or certificate with numbers out of any usable range."""


@contextmanager
def _finite_arithmetic(what: str) -> Iterator[None]:
    try:
        with np.errstate(over="raise", invalid="raise", divide="raise"):
            yield
    except (FloatingPointError, np.linalg.LinAlgError) as exc:
        raise NumericalRangeError(f"{what}: the arithmetic failed ({exc}); the gain or its "
                                  "certificate holds numbers out of any usable range") from None


@dataclass(frozen=True)
class Certificate:
    """The Lyapunov certificate of Theorem 1: ellipsoids {xᵀPx ≤ c}, c = 1 and c = τ1⁻¹."""

    P: np.ndarray
    tau_inv: float
    eps: float
    gamma0: float


@dataclass(frozen=True)
class Check:
    """One named inequality `value ≤ −tol`; `margin` = −value, positive when it holds."""

    name: str
    value: float
    tol: float
    detail: str = ""
    slack: float = 0.0  # allowance for the printed rounding of a published certificate

    @property
    def margin(self) -> float:
        return -self.value

    @property
    def passed(self) -> bool:
        return math.isfinite(self.value) and self.value <= self.slack - self.tol


@dataclass
class Report:
    checks: list[Check] = field(default_factory=list)
    rate_hz: float = 0.0
    spectral_radius: list[float] = field(default_factory=list)
    min_stable_rate_hz: float | None = None
    min_rate_scanned: bool = False  # False: not asked for (the daemon's checks at its rate)
    saturation_Nm: list[float] = field(default_factory=list)
    torque_limit_Nm: float | None = None
    estimator: EstimatorSpec = PAPER_ESTIMATOR
    sampled: list[SampledBound] = field(default_factory=list)  # per vertex
    track_half_length_m: float = 0.0

    @property
    def sampled_margin(self) -> float | None:
        """The sampled loop's disturbance margin α, the least over the vertices."""
        if not self.sampled:
            return None
        return min(b.margin(self.track_half_length_m) for b in self.sampled)

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    def failed(self) -> list[Check]:
        return [c for c in self.checks if not c.passed]


def disturbance_corners(w_upper: np.ndarray, w_lower: np.ndarray) -> list[np.ndarray]:
    """The 2^p vectors [I − Π_l] w̄ + Π_l w̲ of eq. (10)."""
    return [
        np.where(np.array(bits, dtype=bool), w_lower, w_upper)
        for bits in itertools.product((0, 1), repeat=len(w_upper))
    ]


def lmi10_matrix(
    A: np.ndarray, Bu: np.ndarray, Bw: np.ndarray, Q: np.ndarray, Y: np.ndarray,
    w: np.ndarray, tau_inv: float, eps: float,
) -> np.ndarray:
    """The block matrix of eq. (10) for one vertex and one disturbance corner."""
    n = Q.shape[0]
    G = A @ Q + Q @ A.T + Bu @ Y + Y.T @ Bu.T
    k = (Bw @ w).reshape(n, 1)
    return np.block([
        [G, k, Q],
        [k.T, -eps * np.ones((1, 1)), np.zeros((1, n))],
        [Q, np.zeros((n, 1)), -tau_inv * np.eye(n)],
    ])


def _certificate_values(
    model: Polytope, K: np.ndarray, cert: Certificate
) -> list[tuple[str, float, float, str]]:
    """(name, value, scale, detail) of every inequality of (8), (10), (32).

    Each holds when value < 0; `scale` is the size of what the inequality compares (the
    norm of an LMI's matrix), against which a rounding allowance is bounded.
    """
    P = 0.5 * (cert.P + cert.P.T)
    Q = np.linalg.inv(P)
    Y = K @ Q
    eigP = np.linalg.eigvalsh(P)
    eigQ = np.linalg.eigvalsh(Q)
    tau, eps = cert.tau_inv, cert.eps
    out = [
        ("(8) P > 0", -float(eigP[0]), float(np.max(np.abs(eigP))),
         "minus the smallest eigenvalue of P"),
        ("(8) eps > 0", -eps, abs(eps), "minus eps"),
        ("(8) Q >= eps I", eps - float(eigQ[0]), max(abs(eps), abs(float(eigQ[0]))),
         "eps minus the smallest eigenvalue of Q"),
        ("(8) tau_inv > 0", -tau, abs(tau), "minus tau_inv"),
        ("(8) tau_inv < 1", tau - 1.0, max(abs(tau), 1.0), "tau_inv minus 1"),
        (
            "(8) tau_inv + lmax(Q) < 2 gamma0",
            tau + float(eigQ[-1]) - 2 * cert.gamma0,
            max(abs(tau) + abs(float(eigQ[-1])), 2 * abs(cert.gamma0)),
            f"major semi-axis bound, gamma0 = {cert.gamma0:g} m",
        ),
    ]
    corners = disturbance_corners(model.w_upper, model.w_lower)
    for j in range(model.q):
        for l_, w in enumerate(corners, start=1):
            M = lmi10_matrix(model.A[j], model.Bu[j], model.Bw[j], Q, Y, w, cert.tau_inv, cert.eps)
            eig = np.linalg.eigvalsh(0.5 * (M + M.T))
            out.append((
                f"(10) vertex {j + 1} corner {l_}",
                float(eig[-1]),
                float(np.max(np.abs(eig))),
                f"largest eigenvalue, zdd_p = {model.zdd_vertices_mps2[j]:+.4f} m/s^2, w = {w}",
            ))
    phi = model.track_half_length_m
    semi = math.sqrt(max(Q[0, 0], 0.0))
    out.append((
        "(32) certified set inside the track",
        float(Q[0, 0]) - phi**2,
        max(abs(float(Q[0, 0])), phi**2),
        f"x_c semi-axis of {{x'Px <= 1}} = {semi:.4f} m vs track +/-{phi:.3f} m (value in m^2)",
    ))
    return out


def certificate_checks(
    model: Polytope, K: np.ndarray, cert: Certificate, tol: float = DEFAULT_TOL,
    rounding: dict[str, float] | None = None,
) -> list[Check]:
    """Every LMI of Corollary 1 for (K, cert) as a named check.

    `rounding` gives the half-unit of the last printed digit of a published certificate
    (keys K, P, tau_inv, eps; `gains` holds it to the digits the numbers have). Each check
    then gets a first-order allowance: the sum over printed numbers of |∂value/∂number| ×
    half-unit, the most the value can move while the numbers stay within their printed
    rounding, and never more than ROUNDING_SLACK_MAX_REL of the check's own scale. It
    answers "is the printed certificate refuted by its own digits?", not "is it proven"; a
    fixed-K certificate search proves.
    """
    with _finite_arithmetic("certificate checks"):
        values = _certificate_values(model, K, cert)
        slack = (
            _rounding_slack(model, K, cert, rounding) if rounding else np.zeros(len(values))
        )
    return [
        Check(name, value, tol, detail, min(float(s), ROUNDING_SLACK_MAX_REL * scale))
        for (name, value, scale, detail), s in zip(values, slack, strict=True)
    ]


def _rounding_slack(
    model: Polytope, K: np.ndarray, cert: Certificate, rounding: dict[str, float]
) -> np.ndarray:
    def values(K_: np.ndarray, P_: np.ndarray, tau_inv: float, eps: float) -> np.ndarray:
        c = Certificate(P_, tau_inv, eps, cert.gamma0)
        return np.array([v for _, v, _, _ in _certificate_values(model, K_, c)])

    base = (K, cert.P, cert.tau_inv, cert.eps)
    perturbations: list[Callable[[float], tuple]] = []
    for idx in np.ndindex(K.shape):
        def bump_K(d: float, idx: tuple = idx) -> tuple:
            K2 = K.copy()
            K2[idx] += d
            return (K2, *base[1:])
        perturbations.append((bump_K, rounding.get("K", 0.0)))
    n = cert.P.shape[0]
    for i in range(n):
        for j in range(i, n):
            def bump_P(d: float, i: int = i, j: int = j) -> tuple:
                P2 = cert.P.copy()
                P2[i, j] += d
                if i != j:
                    P2[j, i] += d
                return (K, P2, *base[2:])
            perturbations.append((bump_P, rounding.get("P", 0.0)))
    perturbations.append((lambda d: (K, cert.P, cert.tau_inv + d, cert.eps),
                          rounding.get("tau_inv", 0.0)))
    perturbations.append((lambda d: (K, cert.P, cert.tau_inv, cert.eps + d),
                          rounding.get("eps", 0.0)))
    slack = np.zeros(len(_certificate_values(model, K, cert)))
    for bump, half_unit in perturbations:
        if half_unit <= 0:
            continue
        h = half_unit * 1e-3
        grad = (values(*bump(h)) - values(*bump(-h))) / (2 * h)
        slack += np.abs(grad) * half_unit
    return slack


def discretize(A: np.ndarray, B: np.ndarray, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretization of ẋ = Ax + Bu over one period."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = expm(M * period_s)
    return E[:n, :n], E[:n, n:]


def closed_loop_matrix(A: np.ndarray, Bu: np.ndarray, K: np.ndarray, rate_hz: float,
                       est: EstimatorSpec = PAPER_ESTIMATOR) -> np.ndarray:
    """The sampled loop the daemon runs, on z_k = [x_k, e_k, u_{k-1}].

    At SYNC k the encoders read y_k = C x_k; the estimator forms x̂_k from y_k and its
    state e_k (y_{k-1} for finite differences, the prediction of x_k for the observer, whose
    x̂_k is the prediction of x_{k+1}); u_k = K x̂_k goes out in the RPDO and the drive
    applies it from SYNC k+1 on, so the plant is driven by u_{k-1} during period k:
    x_{k+1} = Ad x_k + Bd u_{k-1}.
    """
    T = 1.0 / rate_hz
    Ad, Bd = discretize(A, Bu, T)
    e = linear_estimator(est, T)
    n, m = Bu.shape
    ne = e.Ae.shape[0]
    C = MEASURED
    Z = np.zeros((n + ne + m, n + ne + m))
    Z[:n, :n] = Ad
    Z[:n, n + ne:] = Bd
    Z[n:n + ne, :n] = e.Be @ C
    Z[n:n + ne, n:n + ne] = e.Ae
    Z[n:n + ne, n + ne:] = e.Fe
    Z[n + ne:, :n] = K @ e.De @ C
    Z[n + ne:, n:n + ne] = K @ e.Ce
    Z[n + ne:, n + ne:] = K @ e.Ge
    return Z


def spectral_radii(model: Polytope, K: np.ndarray, rate_hz: float,
                   est: EstimatorSpec = PAPER_ESTIMATOR) -> list[float]:
    return [
        float(np.max(np.abs(np.linalg.eigvals(
            closed_loop_matrix(model.A[j], model.Bu[j], K, rate_hz, est)))))
        for j in range(model.q)
    ]


EstimatorAt = Callable[[float], EstimatorSpec]  # the estimator the daemon would run at a rate


def same_estimator(est: EstimatorSpec) -> EstimatorAt:
    """An estimator that is the same at every rate (the difference estimators)."""
    return lambda rate_hz: est


def _stable_at(model: Polytope, K: np.ndarray, rate_hz: float, est_at: EstimatorAt) -> bool:
    return max(spectral_radii(model, K, rate_hz, est_at(rate_hz))) < 1.0


def min_stable_rate(model: Polytope, K: np.ndarray, est_at: EstimatorAt,
                    scan: Sequence[float] = RATE_SCAN_HZ,
                    rel_tol: float = 1e-3) -> float | None:
    """The lowest loop rate (Hz) from which every faster rate up to the scan's top is stable.

    `est_at(rate)` is the estimator at that rate (an observer is redesigned for each).
    `None` when K is not stable even at the top of the scan. Scans a geometric grid from
    the top down to the first unstable rate, then bisects between it and the stable one
    above it.
    """
    lo, hi = scan
    grid = np.geomspace(hi, lo, 240)
    if not _stable_at(model, K, grid[0], est_at):
        return None
    prev = grid[0]
    for rate in grid[1:]:
        if not _stable_at(model, K, rate, est_at):
            a, b = rate, prev  # a unstable, b stable
            while (b - a) / b > rel_tol:
                mid = math.sqrt(a * b)
                a, b = (a, mid) if _stable_at(model, K, mid, est_at) else (mid, b)
            return float(b)
        prev = rate
    return float(lo)


@dataclass(frozen=True)
class SampledBound:
    """The sampled loop's worst-case ultimate bounds at one vertex (ℓ1 of its impulse
    responses, exact for an LTI loop): |x_c| and |u| from the disturbance at its bounds, and
    from the encoders' rounding (half a count) alone."""

    xc_from_w_m: float
    xc_from_rounding_m: float
    u_from_w_Nm: float
    u_from_rounding_Nm: float

    def margin(self, track_half_length_m: float) -> float:
        """α: the disturbance bounds times α keep |x_c| within the track (0: the rounding
        alone uses it up)."""
        room = track_half_length_m - self.xc_from_rounding_m
        return max(room, 0.0) / self.xc_from_w_m if self.xc_from_w_m > 0 else math.inf


def sampled_bounds(model: Polytope, K: np.ndarray, rate_hz: float, est: EstimatorSpec,
                   half_count: tuple[float, float], horizon_s: float = 60.0
                   ) -> list[SampledBound]:
    """Per vertex: Σ_k |c Z^k G| · bound over `horizon_s` of plant time, for x_c and u, with
    G the disturbance held over a period (w) or the encoders' rounding (half a count)."""
    T = 1.0 / rate_hz
    e = linear_estimator(est, T)  # the same at every vertex
    n, ne = model.n, e.Ae.shape[0]
    out = []
    for j in range(model.q):
        Z = closed_loop_matrix(model.A[j], model.Bu[j], K, rate_hz, est)
        _, Bwd = discretize(model.A[j], model.Bw[j], T)
        G = np.zeros((Z.shape[0], model.p + 2))
        G[:n, :model.p] = Bwd * np.maximum(np.abs(model.w_upper), np.abs(model.w_lower))
        G[n:n + ne, model.p:] = e.Be * half_count
        G[n + ne:, model.p:] = K @ e.De * half_count
        # Row 0 of z_{k+1} is x_c at k+1; its last row u_k, which sees y_k's rounding.
        sums = np.zeros((2, model.p + 2))
        for R in _impulse_responses(Z, G, round(horizon_s * rate_hz)):
            sums[0] += np.abs(R[:, 0, :]).sum(axis=0)
            sums[1] += np.abs(R[:, -1, :]).sum(axis=0)
        out.append(SampledBound(float(sums[0, :model.p].sum()), float(sums[0, model.p:].sum()),
                                float(sums[1, :model.p].sum()), float(sums[1, model.p:].sum())))
    return out


def forced_states(model: Polytope, K: np.ndarray, rate_hz: float, est: EstimatorSpec,
                  torque_Nm: np.ndarray) -> list[np.ndarray]:
    """Per vertex: the plant's state x_k (n × len(torque_Nm)) when `torque_Nm[k]` is added to
    u_k = K x̂_k, from rest: the sampled loop's response to it, as a convolution."""
    # Here, not at the top: importing scipy.signal takes a second (17 in the TCG guest), and
    # the verifier and the daemon start-up, which import this module, never convolve.
    from scipy import signal

    n, m = model.n, model.Bu.shape[2]
    out = []
    for j in range(model.q):
        Z = closed_loop_matrix(model.A[j], model.Bu[j], K, rate_hz, est)
        G = np.zeros((Z.shape[0], 1))
        G[Z.shape[0] - m:, 0] = 1.0  # what is added to u_k enters z_{k+1} with it
        h = np.concatenate([R[:, :n, 0] for R in _impulse_responses(Z, G, len(torque_Nm))])
        # z_{k+1} = Z z_k + G v_k: x_k = Σ_i (Z^i G)_x v_{k-1-i}.
        x = signal.fftconvolve(h.T, torque_Nm[None, :], axes=1)[:, :len(torque_Nm) - 1]
        out.append(np.hstack([np.zeros((n, 1)), x]))
    return out


def _impulse_responses(Z: np.ndarray, G: np.ndarray, steps: int,
                       chunk: int = 200) -> Iterator[np.ndarray]:
    """Z^k G for k = 0, 1, ... in chunks of `chunk` (one stacked product per chunk, not
    `chunk` of them), for at least `steps` steps or until it has died out."""
    powers = np.empty((chunk, *Z.shape))
    powers[0] = np.eye(Z.shape[0])
    for i in range(1, chunk):
        powers[i] = Z @ powers[i - 1]
    Z_chunk = Z @ powers[-1]
    M = G
    for _ in range(math.ceil(steps / chunk)):
        yield powers @ M
        M = Z_chunk @ M
        if np.max(np.abs(M)) < 1e-12:
            break


def saturation(K: np.ndarray, P: np.ndarray) -> np.ndarray:
    """max |K_i x| over {xᵀPx ≤ 1}, per input: √(K Q Kᵀ)_ii, in the input's unit."""
    Q = np.linalg.inv(0.5 * (P + P.T))
    return np.sqrt(np.maximum(np.diag(K @ Q @ K.T), 0.0))


def verify(
    model: Polytope, K: np.ndarray, cert: Certificate, rate_hz: float,
    torque_limit_Nm: float | None = None, tol: float = DEFAULT_TOL,
    rounding: dict[str, float] | None = None, est: EstimatorSpec = PAPER_ESTIMATOR,
    est_at: EstimatorAt | None = None, half_count: tuple[float, float] | None = None,
    min_rate: bool = True,
) -> Report:
    """All installability checks of DESIGN.md §6 for one gain at one loop rate, with the
    estimator `est` it runs with (`est_at(rate)`: the same estimator designed for another
    rate, for the lowest safe rate; `half_count` (m, rad): the encoders' rounding, for the
    sampled loop's disturbance margin). `min_rate`: scan for the lowest safe rate too
    (hundreds of loop designs: seconds, which an install at the daemon's rate does not need).

    With a torque limit, |K_i x| on the certified set above it is a failing check: the drive
    would clip the torque the certificate counts on.
    """
    K = np.atleast_2d(np.asarray(K, float))
    report = Report(rate_hz=rate_hz, torque_limit_Nm=torque_limit_Nm, estimator=est,
                    track_half_length_m=model.track_half_length_m)
    report.checks.extend(certificate_checks(model, K, cert, tol, rounding))
    with _finite_arithmetic(f"checks at {rate_hz:g} Hz"):
        report.saturation_Nm = [float(s) for s in saturation(K, cert.P)]
        if min_rate:
            report.min_stable_rate_hz = min_stable_rate(model, K, est_at or same_estimator(est))
            report.min_rate_scanned = True
        if est.observer is not None and est.observer.rate_hz != rate_hz:
            # Its matrices are for another period: no loop at this rate to check.
            report.checks.append(Check(
                f"observer designed for {rate_hz:g} Hz", 1.0, 0.0,
                f"the observer's model and gain are for {est.observer.rate_hz:g} Hz; the "
                f"loop runs at {rate_hz:g} Hz (`rtctl gains estimator --rate {rate_hz:g}` "
                "gives K an observer for it)"))
        else:
            report.spectral_radius = spectral_radii(model, K, rate_hz, est)
        if half_count is not None and report.spectral_radius \
                and max(report.spectral_radius) < 1.0:
            report.sampled = sampled_bounds(model, K, rate_hz, est, half_count)
    for j, rho in enumerate(report.spectral_radius):
        report.checks.append(Check(
            f"discrete loop at {rate_hz:g} Hz, vertex {j + 1}", rho - 1.0, 1e-9,
            f"spectral radius {rho:.6f} (ZOH, {est.describe()}, one-cycle delay)",
        ))
    if torque_limit_Nm is not None:
        for name, unit, sat in zip(INPUT_NAMES, INPUT_UNITS, report.saturation_Nm, strict=True):
            report.checks.append(Check(
                f"max |{name}| on the certified set <= {torque_limit_Nm:g} {unit}",
                sat - torque_limit_Nm, 0.0,
                f"max |Kx| over x'Px <= 1 is {sat:.3f} {unit}, the torque limit "
                f"{torque_limit_Nm:g} {unit}",
            ))
    return report
