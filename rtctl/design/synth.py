"""LMI gain synthesis of Hsu & Fong (2002) with cvxpy and Clarabel.

- Theorem 1: LMIs (8)–(10) over q vertices and 2^p disturbance corners, K = Y Q⁻¹.
- Corollary 1: the same plus the track constraint (32), hᵢᵀ Q hᵢ ≤ φᵢ².
- Problem (33): min ϖ1 τ1⁻¹ + ϖ2 ‖Y‖ subject to (8), (10), (32).
- Problem (15): the disturbance bounds w̄, w̲ as decision variables too.
- The disturbance margin: the largest α such that α·w̄ is still certified, for a gain
  bound ‖Y‖ ≤ y_max in synthesis, or for a fixed K (Y = KQ makes (10) an LMI in Q).
- Beyond the paper: |Kx| ≤ τ_max on {xᵀPx ≤ 1}, as [[τ_max², Y], [Yᵀ, Q]] ⪰ 0.

Strict inequalities are imposed with an explicit margin (≤ −margin), and every result is
meant to be re-checked by `rtctl.design.certify`: solver statuses are not trusted here either.
"""

from __future__ import annotations

import itertools
import time
import warnings
from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from rtctl.design.certify import Certificate, disturbance_corners
from rtctl.design.plant import Polytope
from rtctl.errors import RtctlError

SOLVERS = ("CLARABEL", "SCS")


class SynthesisError(RtctlError):
    """The solver found no usable solution; the message has its status."""


@dataclass(frozen=True)
class SynthOptions:
    gamma0: float = 20.0
    weight_tau_inv: float = 50.0
    weight_Y: float = 1.0
    track: bool = True
    torque_limit_Nm: float | None = None
    margin: float = 1e-6
    solver: str = "CLARABEL"


@dataclass
class Design:
    """A solved problem: the gain, its certificate, and how the solver got there."""

    problem: str
    K: np.ndarray
    cert: Certificate
    w_upper: np.ndarray
    w_lower: np.ndarray
    status: str
    solver: str
    objective: float
    wall_s: float  # canonicalization + solve
    solve_s: float  # the solver alone
    alpha: float | None = None


@dataclass
class _Vars:
    Q: cp.Variable
    Y: cp.Expression
    tau_inv: cp.Variable
    eps: cp.Variable


def _new_vars(n: int, m: int, K: np.ndarray | None = None) -> _Vars:
    Q = cp.Variable((n, n), symmetric=True, name="Q")
    Y = K @ Q if K is not None else cp.Variable((m, n), name="Y")
    return _Vars(Q, Y, cp.Variable(name="tau_inv"), cp.Variable(name="eps"))


def _constraints(
    model: Polytope, v: _Vars, corners: list, opts: SynthOptions
) -> list[cp.Constraint]:
    """(8), (10) for every vertex × corner, and optionally (32) and the torque limit."""
    n, m_in = model.n, model.m
    mg = opts.margin
    eye = np.eye(n)
    cons = [
        v.eps >= mg,
        v.Q - v.eps * eye >> mg * eye,
        v.tau_inv >= mg,
        v.tau_inv <= 1 - mg,
        v.Q << (2 * opts.gamma0 - v.tau_inv - mg) * eye,
    ]
    eps_11 = cp.reshape(v.eps, (1, 1), order="C")
    for j in range(model.q):
        G = model.A[j] @ v.Q + v.Q @ model.A[j].T + model.Bu[j] @ v.Y + v.Y.T @ model.Bu[j].T
        for w in corners:
            k = cp.reshape(model.Bw[j] @ w, (n, 1), order="C")
            M = cp.bmat([
                [G, k, v.Q],
                [k.T, -eps_11, np.zeros((1, n))],
                [v.Q, np.zeros((n, 1)), -v.tau_inv * eye],
            ])
            # M is symmetric by construction; cvxpy wants that visible.
            cons.append(0.5 * (M + M.T) << -mg * np.eye(2 * n + 1))
    if opts.track:
        phi = model.track_half_length_m
        cons.append(v.Q[0, 0] <= phi**2 - mg)
    if opts.torque_limit_Nm is not None:
        T = np.eye(m_in) * opts.torque_limit_Nm**2
        S = cp.bmat([[T, v.Y], [v.Y.T, v.Q]])
        cons.append(0.5 * (S + S.T) >> 0)
    return cons


def _solve(problem_name: str, prob: cp.Problem, v: _Vars, K_fixed: np.ndarray | None,
           w_upper: np.ndarray, w_lower: np.ndarray, opts: SynthOptions,
           alpha: float | None = None) -> Design:
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            # "Solution may be inaccurate" is in prob.status, and certify re-checks anyway.
            warnings.simplefilter("ignore", UserWarning)
            prob.solve(solver=opts.solver)
    except cp.error.SolverError as exc:
        raise SynthesisError(
            f"problem {problem_name}: solver {opts.solver} found no solution ({exc})") from None
    wall = time.perf_counter() - t0
    if v.Q.value is None or prob.status not in ("optimal", "optimal_inaccurate"):
        raise SynthesisError(f"problem {problem_name}: solver {opts.solver} says {prob.status}")
    Q = 0.5 * (v.Q.value + v.Q.value.T)
    P = np.linalg.inv(Q)
    K = K_fixed if K_fixed is not None else np.asarray(v.Y.value) @ P
    stats = prob.solver_stats
    return Design(
        problem=problem_name,
        K=np.atleast_2d(K),
        cert=Certificate(P=0.5 * (P + P.T), tau_inv=float(v.tau_inv.value),
                         eps=float(v.eps.value), gamma0=opts.gamma0),
        w_upper=np.asarray(w_upper, float), w_lower=np.asarray(w_lower, float),
        status=prob.status, solver=opts.solver, objective=float(prob.value),
        wall_s=wall, solve_s=float(stats.solve_time or 0.0), alpha=alpha,
    )


def synthesize(model: Polytope, opts: SynthOptions = SynthOptions()) -> Design:
    """Problem (33) (Theorem 1 alone when `opts.track` is off), at the model's w bounds."""
    v = _new_vars(model.n, model.m)
    corners = disturbance_corners(model.w_upper, model.w_lower)
    objective = opts.weight_tau_inv * v.tau_inv + opts.weight_Y * cp.norm(v.Y, 2)
    prob = cp.Problem(cp.Minimize(objective), _constraints(model, v, corners, opts))
    name = "(33)" if opts.track else "Theorem 1"
    return _solve(name, prob, v, None, model.w_upper, model.w_lower, opts)


def synthesize_free_disturbance(
    model: Polytope, opts: SynthOptions = SynthOptions(),
    weight_w: np.ndarray | None = None, floor: bool = True,
) -> Design:
    """Problem (15): min ϖτ τ1⁻¹ + ϖY ‖Y‖ − Σ ϖw,i (w̄ᵢ − w̲ᵢ) / (w̄ᵢ⁰ − w̲ᵢ⁰).

    The widths are measured in units of the model's own (design) bounds, so a weight of 1
    per channel values one design bound's worth of extra tolerance equally on every channel.
    With the paper's unit weights and no floor the optimum is degenerate (w̄ = w̲ = 0,
    τ1⁻¹ → 0); `floor` keeps the design bounds covered (w̲ ≤ w̲⁰, w̄ ≥ w̄⁰), so the answer
    is "how much more than the known disturbance this gain tolerates, channel by channel".
    """
    p = model.p
    weight_w = np.full(p, 10.0) if weight_w is None else np.asarray(weight_w, float)
    v = _new_vars(model.n, model.m)
    wu, wl = cp.Variable(p, name="w_upper"), cp.Variable(p, name="w_lower")
    corners = [
        np.diag(1 - np.array(b)) @ wu + np.diag(np.array(b)) @ wl
        for b in itertools.product((0, 1), repeat=p)
    ]
    width0 = model.w_upper - model.w_lower
    cons = [*_constraints(model, v, corners, opts), wu - wl >= opts.margin]  # (9)
    if floor:
        cons += [wu >= model.w_upper, wl <= model.w_lower]
    objective = (opts.weight_tau_inv * v.tau_inv + opts.weight_Y * cp.norm(v.Y, 2)
                 - (weight_w / width0) @ (wu - wl))
    prob = cp.Problem(cp.Minimize(objective), cons)
    design = _solve("(15)", prob, v, None, model.w_upper, model.w_lower, opts)
    design.w_upper, design.w_lower = np.asarray(wu.value), np.asarray(wl.value)
    return design


def certificate_for_gain(model: Polytope, K: np.ndarray,
                         opts: SynthOptions = SynthOptions()) -> Design:
    """The best certificate (smallest τ1⁻¹) for a fixed K: an LMI in Q, τ1⁻¹, ε̂."""
    K = np.atleast_2d(np.asarray(K, float))
    v = _new_vars(model.n, model.m, K)
    corners = disturbance_corners(model.w_upper, model.w_lower)
    prob = cp.Problem(cp.Minimize(v.tau_inv), _constraints(model, v, corners, opts))
    return _solve("fixed-K certificate", prob, v, K, model.w_upper, model.w_lower, opts)


def disturbance_margin(
    model: Polytope, K: np.ndarray | None = None, y_max: float | None = None,
    opts: SynthOptions = SynthOptions(),
) -> Design:
    """The largest α such that the corners α·w̄, α·w̲ are still certified.

    For a fixed K (Y = KQ) or, with K None, over all gains with ‖Y‖ ≤ y_max (unbounded
    when y_max is None too). The returned design carries α and the certificate at α·w.
    """
    if K is not None:
        K = np.atleast_2d(np.asarray(K, float))
    v = _new_vars(model.n, model.m, K)
    alpha = cp.Variable(name="alpha")
    corners = [alpha * w for w in disturbance_corners(model.w_upper, model.w_lower)]
    cons = [*_constraints(model, v, corners, opts), alpha >= 0]
    if K is None and y_max is not None:
        cons.append(cp.norm(v.Y, 2) <= y_max)
    prob = cp.Problem(cp.Maximize(alpha), cons)
    design = _solve("disturbance margin", prob, v, K, model.w_upper, model.w_lower, opts)
    a = float(alpha.value)
    design.alpha = a
    design.w_upper, design.w_lower = a * model.w_upper, a * model.w_lower
    return design
