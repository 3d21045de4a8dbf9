"""The state estimators as linear systems on y = [x_c, θ], for the sampled-loop check:
e_{k+1} = Ae e_k + Be y_k, x̂_k = Ce e_k + De y_k (`rtctl.runtime.estimator` runs the same
recursions in plain floats, on each reading's own SYNC time)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rtctl.config import EstimatorKind


@dataclass(frozen=True)
class LinearEstimator:
    Ae: np.ndarray
    Be: np.ndarray
    Ce: np.ndarray
    De: np.ndarray


def smoothing(period_s: float, cutoff_hz: float) -> float:
    """The filtered derivative's pole for a sample period (s) and cutoff (Hz)."""
    return math.exp(-2 * math.pi * cutoff_hz * period_s)


def linear_estimator(kind: str, period_s: float, cutoff_hz: float = 50.0) -> LinearEstimator:
    """The estimator as matrices on y = [x_c, θ]; internal state e (see module doc)."""
    inv_T = 1.0 / period_s
    pos = np.array([[1, 0], [0, 0], [0, 1], [0, 0]], float)  # positions into x̂
    vel = np.array([[0, 0], [1, 0], [0, 0], [0, 1]], float)  # velocities into x̂
    if kind == EstimatorKind.FINITE_DIFFERENCE:
        # e = y_{k-1}
        return LinearEstimator(np.zeros((2, 2)), np.eye(2), -inv_T * vel, pos + inv_T * vel)
    if kind == EstimatorKind.FILTERED:
        # e = [y_{k-1}, v_{k-1}]; v_k = a v_{k-1} + (1 - a)(y_k - y_{k-1})/T
        a = smoothing(period_s, cutoff_hz)
        g = (1 - a) * inv_T
        Ae = np.block([[np.zeros((2, 2)), np.zeros((2, 2))], [-g * np.eye(2), a * np.eye(2)]])
        Be = np.vstack([np.eye(2), g * np.eye(2)])
        Ce = np.hstack([-g * vel, a * vel])
        De = pos + g * vel
        return LinearEstimator(Ae, Be, Ce, De)
    raise ValueError(f"estimator kind must be one of {[str(k) for k in EstimatorKind]}, "
                     f"got {kind!r}")
