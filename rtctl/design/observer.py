"""The observer's design: a steady-state Kalman filter on the nominal discrete model.

The model is the polytope's centre (z̈_p = 0) under ZOH at the loop rate, torque in. Its
noise, per period:
- sensor: each encoder's quantization (a count's square / 12) plus extra Gaussian noise
  (`[estimator] extra_sensor_noise_counts`, 1 sigma), in the encoder's unit;
- process: the disturbance w = [actuator band, ẍ_p] held over the period, as if uniform
  within its bounds (variance bound² / 3), times `[estimator] process_noise_scale`.
scipy's `solve_discrete_are` gives the prediction covariance; the filter gain follows.
The certificate (`rtctl.design.certify`) then checks the loop it makes at every vertex.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_discrete_are

from rtctl.design.certify import EstimatorAt, discretize, same_estimator
from rtctl.design.estimator_model import MEASURED, EstimatorSpec, ObserverGain
from rtctl.design.plant import Polytope


def nominal_model(model: Polytope, rate_hz: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Ad, Bd, Bwd) of the polytope's centre at a loop rate: torque and disturbance in."""
    A = model.A.mean(axis=0)
    T = 1.0 / rate_hz
    Ad, Bd = discretize(A, model.Bu.mean(axis=0), T)
    _, Bwd = discretize(A, model.Bw.mean(axis=0), T)
    return Ad, Bd, Bwd


def sensor_sigma(per_count: tuple[float, float], extra_counts: float) -> tuple[float, float]:
    """Each encoder's noise (1 sigma; m, rad): its rounding plus `extra_counts` of noise."""
    s = [float(q * np.sqrt(1 / 12 + extra_counts**2)) for q in per_count]
    return s[0], s[1]


def design_observer(model: Polytope, rate_hz: float, sigma: tuple[float, float],
                    process_scale: float) -> ObserverGain:
    """The Kalman filter for this plant at `rate_hz`, for sensor noise `sigma` (m, rad)."""
    Ad, Bd, Bwd = nominal_model(model, rate_hz)
    R = np.diag(np.square(sigma))
    w_var = np.square(np.maximum(np.abs(model.w_upper), np.abs(model.w_lower))) / 3
    Qn = process_scale * Bwd @ np.diag(w_var) @ Bwd.T
    C = MEASURED
    Pp = solve_discrete_are(Ad.T, C.T, Qn, R)  # the prediction's covariance
    L = Pp @ C.T @ np.linalg.inv(C @ Pp @ C.T + R)
    return ObserverGain(
        rate_hz=float(rate_hz),
        A=tuple(tuple(float(v) for v in row) for row in Ad),
        B=tuple(float(v) for v in Bd[:, 0]),
        L=tuple(tuple(float(v) for v in row) for row in L),
        sensor_sigma=(float(sigma[0]), float(sigma[1])),
        process_scale=float(process_scale),
    )


def redesign_at(model: Polytope, spec: EstimatorSpec) -> EstimatorAt:
    """The same observer (its noise) designed for any rate: for the lowest safe rate."""
    o = spec.observer
    if o is None:
        return same_estimator(spec)
    return lambda rate_hz: EstimatorSpec(spec.kind, observer=design_observer(
        model, rate_hz, o.sensor_sigma, o.process_scale))
