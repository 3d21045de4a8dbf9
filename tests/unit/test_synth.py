"""LMI synthesis: problem (33), (15), the disturbance margin, the torque-limit LMI."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rtctl.design import certify

synth = pytest.importorskip("rtctl.design.synth")


def test_problem_33_optimum(model, ours):
    # Measured here (issue 2): objective ~29.9, K ~ [2.66 8.99 13.69 3.31], tau_inv ~ 0.30.
    assert ours.objective == pytest.approx(29.9, abs=0.1)
    assert ours.K.ravel() == pytest.approx([2.66, 8.99, 13.69, 3.31], abs=0.02)
    assert ours.cert.tau_inv == pytest.approx(0.30, abs=0.01)
    checks = certify.certificate_checks(model, ours.K, ours.cert)
    assert all(c.passed for c in checks), [c.name for c in checks if not c.passed]


def test_paper_K_star_objective_is_worse_than_ours(model, paper_gain, ours):
    Y = paper_gain.K @ np.linalg.inv(paper_gain.cert.P)
    paper_objective = 50 * paper_gain.cert.tau_inv + np.linalg.norm(Y, 2)
    assert paper_objective == pytest.approx(36.0, abs=0.2)
    assert ours.objective < paper_objective


def test_fixed_K_search_certifies_the_paper_K_star_outright(model, paper_gain, opts):
    d = synth.certificate_for_gain(model, paper_gain.K, opts)
    checks = certify.certificate_checks(model, paper_gain.K, d.cert)
    assert all(c.passed for c in checks), [c.name for c in checks if not c.passed]
    assert d.cert.tau_inv < 0.2  # at least as tight as the published tau_inv*


def test_fixed_K_search_refuses_an_unstabilizing_gain(model, opts):
    with pytest.raises(synth.SynthesisError, match="fixed-K certificate: solver CLARABEL"):
        synth.certificate_for_gain(model, np.array([[1.0, 1.0, 1.0, 1.0]]), opts)


def test_problem_15_unit_weights_are_degenerate(model, opts):
    unit = dataclasses.replace(opts, weight_tau_inv=1.0, weight_Y=1.0)
    d = synth.synthesize_free_disturbance(model, unit, weight_w=model.w_upper - model.w_lower,
                                          floor=False)
    # What the paper's unweighted (15) gives: no disturbance at all is tolerated.
    assert np.all(d.w_upper - d.w_lower < 1e-3 * (model.w_upper - model.w_lower))


def test_problem_15_weighted_bounds_are_certified(model, opts):
    d = synth.synthesize_free_disturbance(model, opts, weight_w=np.array([20.0, 20.0]))
    assert np.all(d.w_upper >= model.w_upper * (1 - 1e-6))
    assert np.all(d.w_lower <= model.w_lower * (1 - 1e-6))
    assert np.all(d.w_upper - d.w_lower > 0)
    at_bounds = model.with_disturbance(d.w_upper, d.w_lower)
    checks = certify.certificate_checks(at_bounds, d.K, d.cert)
    assert all(c.passed for c in checks), [c.name for c in checks if not c.passed]


def test_disturbance_margin_of_both_gains(model, paper_gain, ours, opts):
    # Measured here (issue 2): ~1.35 for K*, ~1.27 for our optimum, with the track constraint.
    for K, expected in ((paper_gain.K, 1.35), (ours.K, 1.27)):
        d = synth.disturbance_margin(model, K=K, opts=opts)
        assert d.alpha == pytest.approx(expected, abs=0.02)
        scaled = model.with_disturbance(d.w_upper, d.w_lower)
        assert all(c.passed for c in certify.certificate_checks(scaled, K, d.cert))
        # And not much beyond: 5 % more disturbance is not certified by that certificate.
        beyond = model.with_disturbance(1.05 * d.w_upper, 1.05 * d.w_lower)
        assert not all(c.passed for c in certify.certificate_checks(beyond, K, d.cert))


def test_disturbance_margin_grows_with_the_gain_bound(model, opts):
    alphas = [synth.disturbance_margin(model, y_max=y, opts=opts).alpha for y in (15.0, 30.0)]
    # Measured here (issue 2): ~1.25 at ||Y|| <= 15, ~1.52 at 30.
    assert alphas[0] == pytest.approx(1.25, abs=0.05)
    assert alphas[1] == pytest.approx(1.52, abs=0.05)


def test_torque_limit_lmi_bounds_saturation(model, ours, opts):
    assert certify.saturation(ours.K, ours.cert.P)[0] > 3.0
    d = synth.synthesize(model, dataclasses.replace(opts, torque_limit_Nm=3.0))
    assert certify.saturation(d.K, d.cert.P)[0] <= 3.0 + 1e-6
    assert all(c.passed for c in certify.certificate_checks(model, d.K, d.cert))


def test_theorem_1_without_track_has_a_larger_set(model, opts):
    d = synth.synthesize(model, dataclasses.replace(opts, track=False))
    assert np.linalg.inv(d.cert.P)[0, 0] > 0.15**2
