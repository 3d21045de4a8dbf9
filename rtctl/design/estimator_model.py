"""The state estimators as linear systems, for the sampled-loop check.

On y = [x_c, θ] and the torque command u sent the cycle before:
e_{k+1} = Ae e_k + Be y_k + Fe u_{k-1},  x̂_k = Ce e_k + De y_k + Ge u_{k-1}
(`rtctl.runtime.estimator` runs the same recursions in plain floats, on each reading's own
SYNC time). Finite differences and the filtered derivative ignore u (Fe = Ge = 0); the
observer predicts with it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rtctl.config import EstimatorKind

MEASURED = np.array([[1, 0, 0, 0], [0, 0, 1, 0]], float)  # y = [x_c, θ], the encoders


@dataclass(frozen=True)
class ObserverGain:
    """A steady-state Kalman filter on the nominal discrete model at one loop rate.

    Corrected: x̂_{k|k} = x̂_{k|k-1} + L (y_k − C x̂_{k|k-1}); predicted:
    x̂_{k+1|k} = A x̂_{k|k} + B u_{k-1} (the command the drive applies during period k was
    sent in cycle k−1). The loop's x̂ is the prediction x̂_{k+1|k}: the state at the next
    SYNC, when u_k = K x̂ takes effect, which takes the command's one-cycle delay out of the
    loop. Tuples, so that two specs compare by value and the hot path reads plain floats.
    """

    rate_hz: float
    A: tuple[tuple[float, ...], ...]  # (4, 4), ZOH at rate_hz, z̈_p = 0
    B: tuple[float, ...]  # (4,), torque in
    L: tuple[tuple[float, ...], ...]  # (4, 2), innovation of [x_c, θ] into x̂
    sensor_sigma: tuple[float, float]  # the noise it was designed for: m, rad
    process_scale: float  # the disturbance bounds' variance, times this

    @property
    def A_matrix(self) -> np.ndarray:
        return np.array(self.A, float)

    @property
    def B_matrix(self) -> np.ndarray:
        return np.array(self.B, float).reshape(-1, 1)

    @property
    def L_matrix(self) -> np.ndarray:
        return np.array(self.L, float)


@dataclass(frozen=True)
class EstimatorSpec:
    """Which estimator the daemon runs and with what: a gain file's, or the config's."""

    kind: str = EstimatorKind.FINITE_DIFFERENCE.value
    cutoff_hz: float = 50.0  # the filtered derivative's
    observer: ObserverGain | None = None

    def describe(self) -> str:
        if self.kind == EstimatorKind.FILTERED:
            return f"filtered derivative, {self.cutoff_hz:g} Hz"
        if self.kind == EstimatorKind.OBSERVER and self.observer is not None:
            o = self.observer
            return (f"observer (steady-state Kalman) at {o.rate_hz:g} Hz, designed for sensor "
                    f"noise {o.sensor_sigma[0]:.3g} m / {o.sensor_sigma[1]:.3g} rad (1 sigma)")
        return "finite differences (the paper's)"


PAPER_ESTIMATOR = EstimatorSpec()


@dataclass(frozen=True)
class LinearEstimator:
    Ae: np.ndarray
    Be: np.ndarray
    Ce: np.ndarray
    De: np.ndarray
    Fe: np.ndarray
    Ge: np.ndarray


def smoothing(period_s: float, cutoff_hz: float) -> float:
    """The filtered derivative's pole for a sample period (s) and cutoff (Hz)."""
    return math.exp(-2 * math.pi * cutoff_hz * period_s)


def linear_estimator(spec: EstimatorSpec, period_s: float) -> LinearEstimator:
    """The estimator as matrices on y = [x_c, θ] and u_{k-1}; internal state e."""
    inv_T = 1.0 / period_s
    pos = np.array([[1, 0], [0, 0], [0, 1], [0, 0]], float)  # positions into x̂
    vel = np.array([[0, 0], [1, 0], [0, 0], [0, 1]], float)  # velocities into x̂
    if spec.kind == EstimatorKind.FINITE_DIFFERENCE:
        # e = y_{k-1}
        return LinearEstimator(np.zeros((2, 2)), np.eye(2), -inv_T * vel, pos + inv_T * vel,
                               np.zeros((2, 1)), np.zeros((4, 1)))
    if spec.kind == EstimatorKind.FILTERED:
        # e = [y_{k-1}, v_{k-1}]; v_k = a v_{k-1} + (1 - a)(y_k - y_{k-1})/T
        a = smoothing(period_s, spec.cutoff_hz)
        g = (1 - a) * inv_T
        Ae = np.block([[np.zeros((2, 2)), np.zeros((2, 2))], [-g * np.eye(2), a * np.eye(2)]])
        Be = np.vstack([np.eye(2), g * np.eye(2)])
        Ce = np.hstack([-g * vel, a * vel])
        De = pos + g * vel
        return LinearEstimator(Ae, Be, Ce, De, np.zeros((4, 1)), np.zeros((4, 1)))
    if spec.kind == EstimatorKind.OBSERVER and spec.observer is not None:
        # e_k = x̂_{k|k-1}, made in cycle k−1; the loop's x̂_k = x̂_{k+1|k} = e_{k+1}
        o = spec.observer
        A, B, L = o.A_matrix, o.B_matrix, o.L_matrix
        A_I_LC = A @ (np.eye(4) - L @ MEASURED)
        return LinearEstimator(A_I_LC, A @ L, A_I_LC, A @ L, B, B)
    if spec.kind == EstimatorKind.OBSERVER:
        raise ValueError("the observer needs its gains (a gain file's \"estimator\" object)")
    raise ValueError(f"estimator kind must be one of {[str(k) for k in EstimatorKind]}, "
                     f"got {spec.kind!r}")
