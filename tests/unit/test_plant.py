"""The rig model: eq. (30) to its printed digits, and the nonlinear model's linearization."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtctl.config import PlantParams, PlatformMotion
from rtctl.design.plant import nonlinear_derivative, polytope, state_matrix

# Eq. (30) as printed: (row, column of [A Bu Bw], printed value, decimals printed).
EQ30 = {
    0: [(1, 2, -0.606, 3), (1, 4, 48.33, 2), (1, 5, 48.33, 2), (1, 6, 1.0, 0),
        (3, 2, 48.96, 2), (3, 4, -226.56, 2), (3, 5, -226.56, 2)],
    1: [(1, 2, -0.6, 1), (1, 4, 48.33, 2), (1, 5, 48.33, 2), (1, 6, 1.0, 0),
        (3, 2, 48.57, 2), (3, 4, -226.56, 2), (3, 5, -226.56, 2)],
}


def _printed_mismatches(model) -> list[str]:
    bad = []
    for j, entries in EQ30.items():
        M = np.hstack([model.A[j], model.Bu[j], model.Bw[j]])
        for r, c, value, decimals in entries:
            if abs(M[r, c] - value) > 0.5 * 10.0**-decimals:
                bad.append(f"vertex {j + 1} [{r},{c}] = {M[r, c]:.5f}, printed {value}")
    return bad


def test_eq30_reproduced_to_printed_digits(model):
    assert _printed_mismatches(model) == []
    # Structure: integrator rows and the columns eq. (30) prints as zero.
    for j in range(2):
        M = np.hstack([model.A[j], model.Bu[j], model.Bw[j]])
        assert M[0].tolist() == [0, 1, 0, 0, 0, 0, 0]
        assert M[2].tolist() == [0, 0, 0, 1, 0, 0, 0]


def test_g_981_does_not_reproduce_eq30():
    plant = dataclasses.replace(PlantParams(), gravity_mps2=9.81)
    assert _printed_mismatches(polytope(plant, PlatformMotion()))


def test_disturbance_bounds(model):
    # deadzone delta and a_m (2 pi / T_m)^2 = 0.1 (2 pi / 10)^2
    assert model.w_upper == pytest.approx([0.0228, 0.1 * (2 * np.pi / 10) ** 2])
    assert np.array_equal(model.w_lower, -model.w_upper)
    assert model.zdd_vertices_mps2 == pytest.approx((-0.03948, 0.03948), abs=1e-5)


@pytest.mark.parametrize("zdd", [-0.0395, 0.0, 0.0395])
def test_nonlinear_model_linearizes_to_eq25(zdd):
    plant = PlantParams()
    A = state_matrix(plant, zdd)
    h = 1e-6
    def f(x, tau=0.0, xdd=0.0):
        return np.array(nonlinear_derivative(plant, x, tau, xdd, zdd))

    J = np.column_stack([(f(h * e) - f(-h * e)) / (2 * h) for e in np.eye(4)])
    assert J == pytest.approx(A, abs=1e-6)
    # Torque and horizontal platform acceleration enter as B_u and e_2 (eq. 27).
    from rtctl.design.plant import input_matrix
    Bu = (f(np.zeros(4), tau=h) - f(np.zeros(4), tau=-h)) / (2 * h)
    assert Bu == pytest.approx(input_matrix(plant).ravel(), rel=1e-6)
    e2 = (f(np.zeros(4), xdd=h) - f(np.zeros(4), xdd=-h)) / (2 * h)
    assert e2 == pytest.approx([0, 1, 0, 0], abs=1e-6)


def test_nonlinear_model_is_nonlinear_at_large_angle():
    plant = PlantParams()
    x = np.array([0.0, 0.0, 0.5, 2.0])
    lin = state_matrix(plant, 0.0) @ x
    assert abs(nonlinear_derivative(plant, x, 0.0, 0.0, 0.0)[3] - lin[3]) > 1.0


@settings(max_examples=80, deadline=None)
@given(low=st.floats(1e-4, 0.1), width=st.floats(0.0, 0.05), inverse=st.floats(0.0, 0.2),
       coulomb_N=st.floats(1e-3, 10.0))
def test_the_band_covers_what_the_deadzone_s_inverse_leaves_of_any_deadzone_in_its_interval(
        low, width, inverse, coulomb_N):
    """For every deadzone δ in [plant_intervals] and every torque u, the drive's output for
    u + δ̂·sign(u) is within the polytope's band of u (less Coulomb friction's share), and
    the band is no wider than the worst of them."""
    from rtctl.config import PlantIntervals
    from rtctl.design.plant import deadzone, force_per_torque

    plant = PlantParams(deadzone_Nm=low + width / 2, coulomb_friction_N=coulomb_N)
    intervals = PlantIntervals(deadzone_Nm=(low, low + width),
                               coulomb_friction_N=(coulomb_N / 2, coulomb_N))
    band = polytope(plant, PlatformMotion(), intervals, inverse).w_upper[0]
    u = np.concatenate([np.linspace(-0.5, 0.5, 2001), [-1e-9, 1e-9]])
    worst = max(float(np.max(np.abs(deadzone(u + inverse * np.sign(u), d) - u)))
                for d in np.linspace(low, low + width, 11))
    friction = coulomb_N / force_per_torque(plant)
    assert worst <= band - friction + 1e-12
    assert band - friction <= worst + 1e-9
