"""The timing certificate (rtctl.design.timing): its event maps are the loop the daemon runs
through stalls and lost replies, its stored P is re-checked in numpy, and a P that does
not hold fails the check."""

from __future__ import annotations

import numpy as np
import pytest

from rtctl.config import EstimatorKind, load_config
from rtctl.design import gains, timing
from rtctl.design.certify import discretize
from rtctl.design.estimator_model import EstimatorSpec
from rtctl.design.plant import rig_polytope
from rtctl.runtime.estimator import make_estimator
from rtctl.sim.service import SIM_CONFIG

from ..conftest import PAPER_GAINS

OBSERVER_GAINS = PAPER_GAINS.parent / "paper-observer.json"
RATE = 1000.0
T = 1.0 / RATE


@pytest.fixture(scope="module")
def model():
    return rig_polytope(load_config(SIM_CONFIG))


def estimators() -> list[tuple[np.ndarray, EstimatorSpec]]:
    paper, observed = gains.load(PAPER_GAINS), gains.load(OBSERVER_GAINS)
    return [(paper.K, EstimatorSpec()), (paper.K, EstimatorSpec(EstimatorKind.FILTERED, 50.0)),
            (observed.K, observed.estimator)]


def runtime_loop(model, K, spec, x0, pattern):
    """The linear plant at vertex 1 with the runtime estimator and `Update`'s rule (no
    torque without both replies), through `pattern`: per cycle ("ok" | "stall s" |
    "lost drive" | ...). Returns the plant state and the runtime estimator after it."""
    Ad, Bd = discretize(model.A[0], model.Bu[0], T)
    est = make_estimator(spec, T)
    x, applied, sent, k = np.array(x0, float), 0.0, 0.0, 0
    states = []
    for step in pattern:
        if step.startswith("stall"):
            s = int(step.split()[1])
            # The drive holds what it applies; the next SYNC latches what was sent.
            for _ in range(s):
                x = Ad @ x + Bd[:, 0] * applied
            k += s
            continue
        y = x[[0, 2]]
        drive = step not in ("lost drive", "lost both")
        encoder = step not in ("lost encoder", "lost both")
        xhat = est.update(y[0] if drive else None, y[1] if encoder else None, k * T, k * T,
                          sent)
        # The torque the drive applies during this period: what was sent last cycle.
        applied = sent
        sent = float(K[0] @ np.array(xhat)) if drive and encoder else 0.0
        x = Ad @ x + Bd[:, 0] * applied
        k += 1
        states.append((x.copy(), est, applied, sent))
    return states


def z_of(spec, x, est, sent):
    """The certificate's z = [x, e, u_prev] from the runtime's state."""
    if spec.kind == EstimatorKind.OBSERVER:
        e = list(est.x)
    elif spec.kind == EstimatorKind.FILTERED:
        e = [est.cart.last_y, est.stick.last_y, est.cart.v, est.stick.v]
    else:
        e = [est.cart.last_y, est.stick.last_y]
    return np.array([*x, *e, sent])


@pytest.mark.parametrize("which", range(3))
@pytest.mark.parametrize("event", [timing.TimingEvent(timing.STALL, 1),
                                   timing.TimingEvent(timing.STALL, 3),
                                   timing.TimingEvent(timing.LOST_BOTH, 2),
                                   timing.TimingEvent(timing.LOST_DRIVE, 3),
                                   timing.TimingEvent(timing.LOST_ENCODER, 1)])
def test_each_event_map_is_the_runtime_loop_through_that_event(model, which, event):
    K, spec = estimators()[which]
    rng = np.random.default_rng(which)
    x0 = rng.normal(0, [0.01, 0.02, 0.01, 0.05])
    warm = ["ok"] * 50
    before = runtime_loop(model, K, spec, x0, warm)
    x, est, _, sent = before[-1]
    z = z_of(spec, x, est, sent)
    if event.kind == timing.STALL:
        steps = ["ok", f"stall {event.length}", "ok"]
    else:
        steps = [event.kind] * event.length + ["ok"]
    after = runtime_loop(model, K, spec, x0, warm + steps)
    x, est, _, sent = after[-1]
    want = z_of(spec, x, est, sent)
    Ad, Bd = discretize(model.A[0], model.Bu[0], T)
    got = timing._event_map(Ad, Bd, K, spec, RATE, event) @ z
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("which", range(3))
def test_no_event_is_the_normal_cycle(model, which):
    K, spec = estimators()[which]
    normal = timing.normal_maps(model, K, spec, RATE)
    maps = timing.event_maps(model, K, spec, RATE, [timing.TimingEvent(timing.LOST_BOTH, 0)])
    for E, Z in zip(next(iter(maps.values())), normal, strict=True):
        np.testing.assert_allclose(E, Z, atol=1e-12)


@pytest.mark.parametrize("path", [PAPER_GAINS, OBSERVER_GAINS])
def test_the_shipped_files_carry_a_timing_certificate_that_checks_in_numpy(model, path):
    gain = gains.load(path)
    cert = gain.timing
    assert cert is not None and cert.rate_hz == RATE
    assert cert.max_stall_periods >= 1 and cert.max_lost_replies >= 1
    spec = gain.estimator or EstimatorSpec()
    results = timing.check(model, gain.K, spec, cert)
    assert results and all(c.passed for c in results), [c for c in results if not c.passed]


def test_a_tolerance_the_stored_p_does_not_hold_fails_the_check(model):
    gain = gains.load(OBSERVER_GAINS)
    cert = gain.timing
    # Events right after each other, and a stall far past the certified one.
    for tighter in (dict(min_spacing_cycles=0), dict(max_stall_periods=40)):
        bad = timing.TimingCertificate(**{**cert.__dict__, **tighter})
        results = timing.check(model, gain.K, gain.estimator, bad)
        assert not all(c.passed for c in results), tighter
    # A P that is not positive definite is a failed check, not an exception.
    neg = timing.TimingCertificate(**{**cert.__dict__, "P": -cert.P})
    assert not any(c.passed for c in timing.check(model, gain.K, gain.estimator, neg))


def test_the_supervisor_limits_are_one_past_the_certified_tolerance(model):
    cert = gains.load(PAPER_GAINS).timing
    limits = timing.supervisor_limits(cert)
    assert limits == {"stale_cycles": cert.max_lost_replies + 1,
                      "overrun_streak": cert.max_stall_periods + 2}
