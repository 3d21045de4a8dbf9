"""The sampled loop under the master's timing faults, certified (DESIGN.md §6, issue 25).

`certify.closed_loop_matrix` is the loop with a perfect sampler: one fresh reading every
period, the torque applied one period later. The daemon also meets
- a master stall of s periods: s SYNCs never go out, and the drive holds the torque it
  applies (a synchronous RPDO takes effect at a SYNC) until the next one;
- a lost reply, of the drive, the encoder or both, for l cycles in a row: no torque is
  sent in those cycles (`Update`), and the estimator goes on as it does at runtime.

Each such event, with the first cycle after it, is a linear map on the loop's state
z = [x, e, u_prev] (the estimator's recursions as `rtctl.runtime.estimator` runs them).
The certificate is a dwell-time condition: one P > 0 (common to every vertex) with
Zᵀ P Z ≤ (1 − δ_n) P for the normal cycle and (Z^N E)ᵀ P (Z^N E) ≤ (1 − δ_e) P for every
event E, so any sequence of such events at least N normal cycles apart decays in P. The
LMIs are solved with cvxpy/Clarabel and re-checked in numpy from the stored P.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.linalg import LinAlgWarning, cholesky, solve_discrete_lyapunov

from rtctl.config import EstimatorKind
from rtctl.design.certify import Check, closed_loop_matrix, discretize
from rtctl.design.estimator_model import MEASURED, EstimatorSpec, smoothing
from rtctl.design.plant import Polytope

STALL, LOST_DRIVE, LOST_ENCODER, LOST_BOTH = "stall", "lost drive", "lost encoder", "lost both"
LOST_KINDS = (LOST_DRIVE, LOST_ENCODER, LOST_BOTH)
NORMAL_MARGIN = 1e-5  # δ_n: the normal cycle decays in P by at least this per cycle
EVENT_MARGIN = 1e-4  # δ_e: an event and its spacing decay by at least this
SOLVE_MARGIN = 2.0  # the LMIs ask for this times the margins; numpy checks the margins
MAX_STALL_PERIODS = 8  # searched up to; the drive's RPDO timeout ends longer stalls
MAX_LOST_REPLIES = 8
SPACING_LIMIT_CYCLES = 100  # a tolerance needing events further apart than this is not given


@dataclass(frozen=True)
class TimingEvent:
    kind: str  # STALL or one of LOST_KINDS
    length: int  # periods stalled, or cycles lost in a row

    def describe(self) -> str:
        if self.kind == STALL:
            return f"a master stall of {self.length} period(s)"
        return f"{self.length} {self.kind.split()[1]} repl{'y' if self.length == 1 else 'ies'} lost"


def events(max_stall_periods: int, max_lost_replies: int) -> list[TimingEvent]:
    return ([TimingEvent(STALL, s) for s in range(1, max_stall_periods + 1)]
            + [TimingEvent(k, n) for k in LOST_KINDS for n in range(1, max_lost_replies + 1)])


@dataclass(frozen=True)
class TimingCertificate:
    """Stalls up to `max_stall_periods` and up to `max_lost_replies` lost in a row, each
    event at least `min_spacing_cycles` normal cycles after the one before, at `rate_hz`:
    the loop's state decays in zᵀ P z."""

    rate_hz: float
    max_stall_periods: int
    max_lost_replies: int
    min_spacing_cycles: int
    P: np.ndarray  # on z = [x, e, u_prev]

    def describe(self) -> str:
        return (f"master stalls up to {self.max_stall_periods} period(s) and up to "
                f"{self.max_lost_replies} lost repl{'y' if self.max_lost_replies == 1 else 'ies'}"
                f" in a row, each at least {self.min_spacing_cycles} cycle(s) after the last "
                f"(at {self.rate_hz:g} Hz)")


class _Channel:
    """One difference channel as rows on z: its last reading, its velocity, its gap."""

    def __init__(self, last: np.ndarray, v: np.ndarray) -> None:
        self.last, self.v, self.gap = last, v, 1


def _event_map(Ad: np.ndarray, Bd: np.ndarray, K: np.ndarray, est: EstimatorSpec,
               rate_hz: float, event: TimingEvent) -> np.ndarray:
    """z at the event's cycle → z at the cycle after the first normal one that follows,
    for one vertex (its ZOH Ad, Bd at rate_hz), as `Update` and the runtime estimators run
    it."""
    T = 1.0 / rate_hz
    n, m = Bd.shape
    observer = est.kind == EstimatorKind.OBSERVER
    ne = 4 if observer or est.kind == EstimatorKind.FILTERED else 2
    nz = n + ne + m
    eye = np.eye(nz)
    x, e, u_prev = eye[:n], eye[n:n + ne], eye[n + ne:]
    C = MEASURED
    if observer:
        o = est.observer
        assert o is not None
        Ao, Bo, L = o.A_matrix, o.B_matrix, o.L_matrix
        pred = e  # x̂⁻ of this cycle's SYNC

        def correct(y: np.ndarray, cart: bool, stick: bool) -> np.ndarray:
            use = np.diag([float(cart), float(stick)])
            return pred + L @ use @ (y - C @ pred)

        def cycle(y: np.ndarray, cart: bool, stick: bool, u_applied: np.ndarray,
                  skipped: int = 0, u_skipped: np.ndarray | None = None) -> np.ndarray:
            """One cycle's x̂ (the next SYNC's prediction); `skipped` SYNCs first."""
            nonlocal pred
            for _ in range(skipped):
                pred = Ao @ pred + Bo @ u_skipped
            pred = Ao @ correct(y, cart, stick) + Bo @ u_applied
            return pred

        def state() -> np.ndarray:
            return pred
    else:
        filtered = est.kind == EstimatorKind.FILTERED
        zero = np.zeros((1, nz))
        cart = _Channel(e[0:1], e[2:3] if filtered else zero)
        stick = _Channel(e[1:2], e[3:4] if filtered else zero)

        def take(ch: _Channel, y: np.ndarray, gap: int) -> None:
            a = smoothing(gap * T, est.cutoff_hz) if filtered else 0.0
            ch.v = a * ch.v + (1 - a) * (y - ch.last) / (gap * T)
            ch.last = y

        def cycle(y: np.ndarray, cart_in: bool, stick_in: bool, u_applied: np.ndarray,
                  skipped: int = 0, u_skipped: np.ndarray | None = None) -> np.ndarray:
            for ch, fresh, row in ((cart, cart_in, 0), (stick, stick_in, 1)):
                if fresh:
                    take(ch, y[row:row + 1], ch.gap + skipped)
                    ch.gap = 1
                else:
                    ch.gap += 1
            return np.vstack([cart.last, cart.v, stick.last, stick.v])

        def state() -> np.ndarray:
            rows = [cart.last, stick.last] + ([cart.v, stick.v] if filtered else [])
            return np.vstack(rows)

    if event.kind == STALL:
        s = event.length
        u = K @ cycle(C @ x, True, True, u_prev)
        # The drive holds u_prev through the stall; the SYNC after it latches u.
        held = sum(np.linalg.matrix_power(Ad, i) for i in range(s + 1)) @ Bd
        x = np.linalg.matrix_power(Ad, s + 1) @ x + held @ u_prev
        # The observer predicts through the skipped SYNCs with the torque the drive held.
        u_next = K @ cycle(C @ x, True, True, u, skipped=s, u_skipped=u_prev)
        x = Ad @ x + Bd @ u
    else:
        drive_in, encoder_in = event.kind == LOST_ENCODER, event.kind == LOST_DRIVE
        u_applied = u_prev
        for _ in range(event.length):
            cycle(C @ x, drive_in, encoder_in, u_applied)
            x = Ad @ x + Bd @ u_applied
            u_applied = 0 * u_prev  # no whole fresh state: no torque (Update)
        u_next = K @ cycle(C @ x, True, True, u_applied)
        x = Ad @ x + Bd @ u_applied
    return np.vstack([x, state(), u_next])


def event_maps(model: Polytope, K: np.ndarray, est: EstimatorSpec, rate_hz: float,
               evs: list[TimingEvent]) -> dict[TimingEvent, list[np.ndarray]]:
    """Each event's map at each vertex."""
    zoh = [discretize(model.A[j], model.Bu[j], 1.0 / rate_hz) for j in range(model.q)]
    return {ev: [_event_map(Ad, Bd, K, est, rate_hz, ev) for Ad, Bd in zoh] for ev in evs}


def normal_maps(model: Polytope, K: np.ndarray, est: EstimatorSpec,
                rate_hz: float) -> list[np.ndarray]:
    return [closed_loop_matrix(model.A[j], model.Bu[j], K, rate_hz, est) for j in range(model.q)]


def _decay(P: np.ndarray, M: np.ndarray) -> float:
    """max over z of (Mz)ᵀP(Mz) / zᵀPz: the largest eigenvalue of R M R⁻¹, squared."""
    try:
        R = cholesky(0.5 * (P + P.T))  # P = RᵀR
    except np.linalg.LinAlgError:
        return math.inf  # not positive definite: no Lyapunov function
    return float(np.linalg.norm(R @ M @ np.linalg.inv(R), 2) ** 2)


def check(model: Polytope, K: np.ndarray, est: EstimatorSpec, cert: TimingCertificate
          ) -> list[Check]:
    """The stored certificate re-checked in numpy: each map's decay in P within its
    margin (value = decay − (1 − δ), passing at or below 0)."""
    P = np.asarray(cert.P, float)
    normal = normal_maps(model, K, est, cert.rate_hz)
    nz = normal[0].shape[0]
    if P.shape != (nz, nz):
        return [Check("timing certificate's P fits the loop", 1.0, 0.0,
                      f"P is {P.shape[0]}x{P.shape[1]}; the loop with {est.describe()} has "
                      f"{nz} states [x, e, u_prev] (made for another estimator?)")]
    out = []
    for j, Z in enumerate(normal):
        out.append(_decay_check(f"timing: normal cycle, vertex {j + 1}", P, Z, NORMAL_MARGIN))
    spacing = [np.linalg.matrix_power(Z, cert.min_spacing_cycles) for Z in normal]
    maps = event_maps(model, K, est, cert.rate_hz,
                      events(cert.max_stall_periods, cert.max_lost_replies))
    for ev, per_vertex in maps.items():
        for j, E in enumerate(per_vertex):
            M = spacing[j] @ E
            out.append(_decay_check(f"timing: {ev.describe()} + {cert.min_spacing_cycles} "
                                    f"cycles, vertex {j + 1}", P, M, EVENT_MARGIN))
    return out


def _decay_check(name: str, P: np.ndarray, M: np.ndarray, margin: float) -> Check:
    d = _decay(P, M)
    return Check(name, d - (1 - margin), 0.0,
                 f"decays to {d:.6f} of z'Pz; the certificate needs at most {1 - margin:.6f}")


def _solver(normal: list[np.ndarray]) -> Callable[[list[list[np.ndarray]], int],
                                                 np.ndarray | None]:
    """feasible(maps per event, N) -> P or None. The LMIs are posed in the coordinates
    where vertex 1's normal cycle has the identity as a Lyapunov function: the loop's own
    coordinates mix m, rad and N*m with a slowest mode near 1, which Clarabel cannot
    resolve."""
    import cvxpy as cp

    nz = normal[0].shape[0]
    with warnings.catch_warnings():
        # Ill-conditioned by the slow mode, as expected: W only conditions the LMIs, and
        # the P they give is checked on its own afterwards.
        warnings.simplefilter("ignore", LinAlgWarning)
        W = cholesky(solve_discrete_lyapunov(normal[0].T, np.eye(nz)))
    Wi = np.linalg.inv(W)
    Zs = [W @ Z @ Wi for Z in normal]

    def feasible(event_maps_: list[list[np.ndarray]], N: int) -> np.ndarray | None:
        P = cp.Variable((nz, nz), symmetric=True)
        cons = [P >> np.eye(nz), P << 1e6 * np.eye(nz)]
        cons += [Z.T @ P @ Z << (1 - SOLVE_MARGIN * NORMAL_MARGIN) * P for Z in Zs]
        for maps in event_maps_:
            for j, E in enumerate(maps):
                M = np.linalg.matrix_power(Zs[j], N) @ (W @ E @ Wi)
                cons.append(M.T @ P @ M << (1 - SOLVE_MARGIN * EVENT_MARGIN) * P)
        prob = cp.Problem(cp.Minimize(0), cons)
        try:
            prob.solve(solver="CLARABEL")
        except cp.error.SolverError:
            return None
        if prob.status != "optimal" or P.value is None:
            return None
        P_z = W.T @ P.value @ W  # back to z's coordinates, scaled: only its shape counts
        return P_z / np.max(np.abs(P_z))

    return feasible


def search(model: Polytope, K: np.ndarray, est: EstimatorSpec, rate_hz: float,
           spacing_limit_cycles: int = SPACING_LIMIT_CYCLES) -> TimingCertificate | None:
    """The largest tolerance certified with events at most `spacing_limit_cycles` apart:
    first the most lost replies in a row, then, with those, the longest stall; then the
    smallest spacing for both. None: not even one lost reply or a one-period stall."""
    normal = normal_maps(model, K, est, rate_hz)
    feasible = _solver(normal)
    maps = event_maps(model, K, est, rate_hz, events(MAX_STALL_PERIODS, MAX_LOST_REPLIES))

    def chosen(stall: int, lost: int) -> list[list[np.ndarray]]:
        return [maps[ev] for ev in events(stall, lost)]

    def largest(ok: Callable[[int], bool], top: int) -> int:
        """The largest k <= top with ok(k): a longer event adds constraints, so ok only
        turns false as k grows; bisected."""
        if ok(top):
            return top
        lo, hi = 0, top  # ok(lo) (0: nothing asked), not ok(hi)
        while hi - lo > 1:
            mid = (lo + hi) // 2
            lo, hi = (mid, hi) if ok(mid) else (lo, mid)
        return lo

    lost = largest(lambda n: feasible(chosen(0, n), spacing_limit_cycles) is not None,
                   MAX_LOST_REPLIES)
    stall = largest(lambda s: feasible(chosen(s, lost), spacing_limit_cycles) is not None,
                    MAX_STALL_PERIODS)
    if lost == 0 and stall == 0:
        return None
    # The smallest spacing: feasibility only grows with N (Zᵀ P Z ≤ P), so bisect.
    lo, hi = -1, spacing_limit_cycles
    P = feasible(chosen(stall, lost), hi)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        found = feasible(chosen(stall, lost), mid)
        if found is not None:
            hi, P = mid, found
        else:
            lo = mid
    assert P is not None
    cert = TimingCertificate(rate_hz, stall, lost, hi, P)
    if not all(c.passed for c in check(model, K, est, cert)):
        # The solver's P does not hold to the margins in numpy: the next larger spacing
        # whose P does.
        return _first_checked(model, K, est, cert, feasible, chosen(stall, lost),
                              spacing_limit_cycles)
    return cert


def _first_checked(model: Polytope, K: np.ndarray, est: EstimatorSpec,
                   cert: TimingCertificate, feasible: Callable, chosen: list,
                   limit: int) -> TimingCertificate | None:
    for N in range(cert.min_spacing_cycles + 1, limit + 1):
        P = feasible(chosen, N)
        if P is None:
            continue
        c = TimingCertificate(cert.rate_hz, cert.max_stall_periods, cert.max_lost_replies, N, P)
        if all(ch.passed for ch in check(model, K, est, c)):
            return c
    return None


def supervisor_limits(cert: TimingCertificate) -> dict[str, int]:
    """The supervisor's interlocks that hold the certificate: ENCODER_STALE at one reply
    past the certified losses; OVERRUN one period past the certified stall, where a stall
    of s periods counts s + 1 late in a row (the missed SYNCs and the cycle that ends it)."""
    return {"stale_cycles": cert.max_lost_replies + 1,
            "overrun_streak": cert.max_stall_periods + 2}


def spacing_s(cert: TimingCertificate) -> float:
    return cert.min_spacing_cycles / cert.rate_hz
