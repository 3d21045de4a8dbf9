"""Estimators: the runtime recursion equals the linear model certify checks; their chatter."""

from __future__ import annotations

import numpy as np
import pytest

from rtctl.design.estimator_model import EstimatorSpec, linear_estimator
from rtctl.runtime.estimator import Estimator


@pytest.mark.parametrize("kind", ["finite_difference", "filtered"])
def test_runtime_estimator_equals_its_linear_model(kind):
    T = 1e-3
    lin = linear_estimator(EstimatorSpec(kind, 50.0), T)
    est = Estimator(kind, T, 50.0)
    rng = np.random.default_rng(0)
    ys = np.cumsum(rng.normal(0, 1e-4, size=(200, 2)), axis=0)
    e = np.concatenate([ys[0], np.zeros(lin.Ae.shape[0] - 2)])
    for k, y in enumerate(ys):
        xhat = lin.Ce @ e + lin.De @ y
        e = lin.Ae @ e + lin.Be @ y
        x = est.update(float(y[0]), float(y[1]), k * T, k * T, 0.0)
        if k > 0:
            assert x == pytest.approx(xhat, abs=1e-9)


def test_a_missing_reading_holds_the_estimate_and_the_next_spans_two_periods():
    est = Estimator("finite_difference", 1e-3)
    est.update(0.0, 0.0, 0.0, 0.0, 0.0)
    est.update(1e-3, 0.0, 1e-3, 1e-3, 0.0)
    assert est.x[1] == pytest.approx(1.0)
    est.update(None, 0.0, 2e-3, 2e-3, 0.0)  # cart reading missing
    assert est.x[0] == pytest.approx(1e-3) and est.x[1] == pytest.approx(1.0)
    est.update(3e-3, 0.0, 3e-3, 3e-3, 0.0)
    assert est.x[1] == pytest.approx(1.0)  # over 2 ms, not a doubled velocity


def test_a_reading_close_behind_the_last_moves_the_position_not_the_velocity():
    """A late SYNC and then one on time, 0.1 ms apart; the second sampled 0.05 ms after its
    stamp. Differenced over the stamps, a cart doing 1 m/s would read 1.5 m/s."""
    est = Estimator("finite_difference", 1e-3)
    est.update(0.0, 0.0, 0.0, 0.0, 0.0)
    est.update(1.0e-3, 0.0, 1.0e-3, 1.0e-3, 0.0)
    est.update(1.9e-3, 0.0, 1.9e-3, 1.9e-3, 0.0)  # late
    est.update(2.05e-3, 0.0, 2.0e-3, 2.0e-3, 0.0)  # on time, sampled a little after its stamp
    assert est.x[0] == pytest.approx(2.05e-3)
    assert est.x[1] == pytest.approx(1.0)  # held
    est.update(3.0e-3, 0.0, 3.0e-3, 3.0e-3, 0.0)
    assert est.x[1] == pytest.approx(1.0)  # over the 1.1 ms since the late reading


def test_filtered_derivative_cuts_quantization_chatter():
    """Torque chatter of K* from 10000-count quantization alone, on a slowly moving stick."""
    K = np.array([4.78, 11.38, 21.39, 4.44])
    T = 1e-3
    q = 2 * np.pi / 10000
    t = np.arange(5000) * T
    theta = 0.003 * np.sin(2 * np.pi * 0.5 * t)
    rms = {}
    for kind in ("finite_difference", "filtered"):
        est = Estimator(kind, T, 50.0)
        u = [K @ est.update(0.0, float(np.round(th / q) * q), tk, tk, 0.0)
             for tk, th in zip(t, theta, strict=True)]
        exact = K[2] * theta + K[3] * 0.003 * 2 * np.pi * 0.5 * np.cos(2 * np.pi * 0.5 * t)
        rms[kind] = float(np.sqrt(np.mean((np.array(u) - exact)[100:] ** 2)))
    assert rms["filtered"] < 0.5 * rms["finite_difference"]  # measured: 0.11 vs 0.28 N*m
    assert 0.1 < rms["finite_difference"] < 2.0
