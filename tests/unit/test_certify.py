"""The numpy-only checks: certificate margins, the sampled loop, saturation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from rtctl.design import certify
from rtctl.design.certify import Certificate
from rtctl.design.estimator_model import PAPER_ESTIMATOR


def _names_failing(checks) -> set[str]:
    return {c.name for c in checks if not c.passed}


def test_paper_K_star_as_printed_fails_strictly_but_holds_within_rounding(model, paper_gain):
    strict = certify.certificate_checks(model, paper_gain.K, paper_gain.cert)
    # As printed, (10) misses by ~1.5e-3: P* is rounded to 2 decimals and tau_inv* to 1.
    assert {c.name for c in strict if not c.passed} <= {
        f"(10) vertex {j} corner {l_}" for j in (1, 2) for l_ in (1, 2, 3, 4)}
    assert max(c.value for c in strict) == pytest.approx(1.48e-3, abs=2e-4)
    rounded = certify.certificate_checks(model, paper_gain.K, paper_gain.cert,
                                         rounding=paper_gain.rounding)
    assert _names_failing(rounded) == set()
    # The allowance is what the printed digits can move, far more than the miss but not
    # so large that it covers a real error: doubling P* is refuted despite it.
    worst = max(rounded, key=lambda c: c.value)
    assert worst.value < worst.slack
    doubled = Certificate(2 * paper_gain.cert.P, paper_gain.cert.tau_inv, paper_gain.cert.eps,
                          paper_gain.cert.gamma0)
    assert _names_failing(certify.certificate_checks(model, paper_gain.K, doubled,
                                                     rounding=paper_gain.rounding))


def test_paper_K_star_minimum_safe_rate_between_500_and_1000_Hz(model, paper_gain):
    rate = certify.min_stable_rate(model, paper_gain.K, lambda rate_hz: certify.PAPER_ESTIMATOR)
    assert 500 < rate < 1000
    assert max(certify.spectral_radii(model, paper_gain.K, 1000)) < 1
    assert max(certify.spectral_radii(model, paper_gain.K, 500)) > 1
    # Just below and above the found rate: it is the boundary, not a grid point.
    assert max(certify.spectral_radii(model, paper_gain.K, rate * 0.99)) > 1
    assert max(certify.spectral_radii(model, paper_gain.K, rate * 1.01)) < 1


def test_discrete_model_matches_a_continuous_simulation_with_delay(model, paper_gain):
    """Z reproduces the plant integrated in continuous time with the held, delayed torque."""
    rate, steps = 1000.0, 200
    T = 1 / rate
    A, Bu, K = model.A[0], model.Bu[0], paper_gain.K
    Z = certify.closed_loop_matrix(A, Bu, K, rate)
    x = np.array([0.01, 0.0, -0.02, 0.05])
    z = np.concatenate([x, [x[0], x[2]], [0.0]])  # y_{-1} = y_0, u_{-1} = 0
    y_prev, u_applied = np.array([x[0], x[2]]), 0.0
    for _ in range(steps):
        y = np.array([x[0], x[2]])
        xhat = np.array([y[0], (y[0] - y_prev[0]) / T, y[1], (y[1] - y_prev[1]) / T])
        u_next = float((K @ xhat)[0])
        sol = solve_ivp(lambda _t, s, u=u_applied: A @ s + Bu.ravel() * u, (0, T), x,
                        rtol=1e-11, atol=1e-13)
        x, y_prev, u_applied = sol.y[:, -1], y, u_next
        z = Z @ z
    assert z[:4] == pytest.approx(x, rel=1e-6, abs=1e-10)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_forced_response_is_the_sampled_loop_stepped_with_the_torque_added(model, paper_gain,
                                                                                 seed):
    """forced_states (a convolution) against z_{k+1} = Z z_k + G v_k stepped one by one,
    for drawn torques added to u_k, at every vertex."""
    rng = np.random.default_rng(seed)
    rate, steps = 1000.0, 3000
    v = rng.normal(0.0, 0.05, steps) * (rng.random(steps) < 0.3)
    got = certify.forced_states(model, paper_gain.K, rate, PAPER_ESTIMATOR, v)
    for j in range(model.q):
        Z = certify.closed_loop_matrix(model.A[j], model.Bu[j], paper_gain.K, rate)
        z, xs = np.zeros(Z.shape[0]), []
        for k in range(steps):
            xs.append(z[:4])
            z = Z @ z
            z[-1] += v[k]  # u_k = K x̂_k + v_k
        want = np.array(xs).T
        assert got[j].shape == want.shape
        assert np.max(np.abs(got[j] - want)) < 1e-9 * max(np.max(np.abs(want)), 1e-12)


def test_saturation_is_the_max_over_the_ellipsoid(paper_gain):
    K, P = paper_gain.K, paper_gain.cert.P
    sat = certify.saturation(K, P)[0]
    rng = np.random.default_rng(1)
    L = np.linalg.cholesky(np.linalg.inv(P))
    d = rng.normal(size=(4, 20000))
    boundary = L @ (d / np.linalg.norm(d, axis=0))  # points with x'Px = 1
    assert np.max(np.abs(K @ boundary)) == pytest.approx(sat, rel=2e-3)
    assert np.max(np.abs(K @ boundary)) <= sat * (1 + 1e-12)


def test_perturbed_gain_fails_where_it_should(model, ours):
    K, cert = ours.K, ours.cert
    base = certify.verify(model, K, cert, 1000.0)
    assert base.passed
    assert min(c.margin for c in base.checks) > 0.5e-6  # synthesized with margin 1e-6
    # Halving the angle gain: the old certificate no longer proves anything.
    soft = K * np.array([1.0, 1.0, 0.5, 1.0])
    r = certify.verify(model, soft, cert, 1000.0)
    failing = {c.name for c in r.failed()}
    assert any(name.startswith("(10)") for name in failing)
    # A twice larger set no longer fits the track: only (32) fails.
    wide = dataclasses.replace(cert, P=cert.P / 2)
    failing = {c.name for c in certify.certificate_checks(model, K, wide) if not c.passed}
    assert "(32) certified set inside the track" in failing
    # Ten times the gain: continuous-time fine, but the 1 kHz loop with its delay diverges.
    loud = 10 * K
    assert np.all(np.linalg.eigvals(model.A[0] + model.Bu[0] @ loud).real < 0)
    r = certify.verify(model, loud, cert, 1000.0)
    assert {c.name for c in r.failed()} >= {"discrete loop at 1000 Hz, vertex 1"}


def test_non_finite_gain_fails_every_way(model, ours):
    K = ours.K.copy()
    K[0, 1] = np.nan
    with pytest.raises(certify.NumericalRangeError):  # a refusal with a message, no traceback
        certify.verify(model, K, ours.cert, 1000.0)
