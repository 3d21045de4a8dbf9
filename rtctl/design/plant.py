"""Rig parameters → the paper's linear polytope (eqs. 25–30) and nonlinear dynamics (21–22).

State x = [x_c, ẋ_c, θ, θ̇] (m, m/s, rad, rad/s); input u = τ, motor torque (N·m).
Disturbance w = [Δu, ẍ_p]: the actuator band (N·m) and the platform's horizontal
acceleration (m/s²). The platform's vertical acceleration z̈_p makes A uncertain; its two
extreme values give the q = 2 vertices of eq. (30).

Eq. (28) as printed has (m_s + 4m_c) where (25) has (m_s + m_c) in row 4 of A; (25) is
the derivation's result and reproduces (30), so that is what is built here.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from rtctl.config import PlantIntervals, PlantParams, PlatformMotion, RigConfig

STATE_NAMES = ("x_c", "xdot_c", "theta", "thetadot")
STATE_UNITS = ("m", "m/s", "rad", "rad/s")
INPUT_NAMES = ("tau",)
INPUT_UNITS = ("N*m",)
# Slower than this a cart under Coulomb friction may be at rest: above the speed one
# integration step of the friction alone changes (2.3 m/s^2 x 0.25 ms for 0.05 N*m).
STICK_MPS = 1e-3
DISTURBANCE_NAMES = ("actuator_band", "xddot_p")
DISTURBANCE_UNITS = ("N*m", "m/s^2")


@dataclass(frozen=True)
class Polytope:
    """[A(t) B_u(t) B_w(t)] ∈ Co{[A_j B_uj B_wj]} with bounded w (eq. 7 with eq. 4)."""

    A: np.ndarray  # (q, n, n)
    Bu: np.ndarray  # (q, n, m)
    Bw: np.ndarray  # (q, n, p)
    w_upper: np.ndarray  # (p,)
    w_lower: np.ndarray  # (p,)
    zdd_vertices_mps2: tuple[float, ...]  # the z̈_p value behind each vertex
    track_half_length_m: float

    @property
    def n(self) -> int:
        return self.A.shape[1]

    @property
    def m(self) -> int:
        return self.Bu.shape[2]

    @property
    def p(self) -> int:
        return self.Bw.shape[2]

    @property
    def q(self) -> int:
        return self.A.shape[0]

    def with_disturbance(self, w_upper: np.ndarray, w_lower: np.ndarray) -> Polytope:
        return Polytope(
            self.A, self.Bu, self.Bw, np.asarray(w_upper, float), np.asarray(w_lower, float),
            self.zdd_vertices_mps2, self.track_half_length_m,
        )


def force_per_torque(plant: PlantParams) -> float:
    """Ballscrew conversion of eq. (26): f = η_b·2π/p_d·τ, in N per N·m."""
    return plant.ballscrew_efficiency * 2 * math.pi / plant.ballscrew_pitch_m_per_rev


def state_matrix(plant: PlantParams, zdd_p_mps2: float) -> np.ndarray:
    """A of eq. (25) for one value of the platform's vertical acceleration, with the cart's
    viscous friction (0 in the paper) entering like a force against ẋ_c."""
    ms, mc, ls = plant.stick_mass_kg, plant.cart_mass_kg, plant.stick_half_length_m
    g_eff = plant.gravity_mps2 - zdd_p_mps2
    den = ms + 4 * mc
    b = plant.viscous_friction_N_per_mps
    A = np.zeros((4, 4))
    A[0, 1] = 1.0
    A[2, 3] = 1.0
    A[1, 1] = -4 * b / den
    A[1, 2] = -3 * ms * g_eff / den
    A[3, 1] = 3 * b / (den * ls)
    A[3, 2] = 3 * (ms + mc) * g_eff / (den * ls)
    return A


def input_matrix(plant: PlantParams) -> np.ndarray:
    """B_u of eq. (27), torque in."""
    ms, mc, ls = plant.stick_mass_kg, plant.cart_mass_kg, plant.stick_half_length_m
    den = ms + 4 * mc
    return force_per_torque(plant) * np.array([[0.0], [4 / den], [0.0], [-3 / (den * ls)]])


def disturbance_matrix(plant: PlantParams) -> np.ndarray:
    """B_w = [B_u, e_2] of eq. (28): the actuator band enters like torque, ẍ_p like ẍ_c."""
    return np.hstack([input_matrix(plant), np.array([[0.0], [1.0], [0.0], [0.0]])])


def actuator_band_Nm(plant: PlantParams, compensation_Nm: float = 0.0) -> float:
    """The actuator band's half-width δ: the deadzone (what `compensation_Nm`, its inverse
    in the loop, leaves of it: |DZ_δ(u + δ̂ sign u) − u| ≤ |δ − δ̂| for every u), and
    Coulomb friction as torque."""
    return (abs(plant.deadzone_Nm - compensation_Nm)
            + plant.coulomb_friction_N / force_per_torque(plant))


def corner_plants(plant: PlantParams, intervals: PlantIntervals | None = None
                  ) -> list[PlantParams]:
    """`plant` at every corner of the intervals that shape A and B_u (just `plant` without
    any); the actuator band's intervals widen w instead (see `polytope`)."""
    given = {n: iv for n, iv in (intervals.given() if intervals else {}).items()
             if n not in BAND_KEYS}
    return [dataclasses.replace(plant, **dict(zip(given, corner, strict=True)))
            for corner in itertools.product(*given.values())]


BAND_KEYS = ("deadzone_Nm", "coulomb_friction_N")


def polytope(plant: PlantParams, platform: PlatformMotion,
             intervals: PlantIntervals | None = None, compensation_Nm: float = 0.0
             ) -> Polytope:
    """The polytope of eq. (30) and the disturbance bounds of eq. (29): q = 2 vertices (the
    extremes of z̈_p) at each corner of the parameter intervals, and the actuator band at its
    widest over them (the deadzone at either end of its interval, less `compensation_Nm`,
    the loop's inverse of it)."""
    zb = platform.z_accel_bound_mps2
    plants = corner_plants(plant, intervals)
    vertices = [(p, z) for p in plants for z in (-zb, zb)]
    A = np.stack([state_matrix(p, z) for p, z in vertices])
    Bu = np.stack([input_matrix(p) for p, _ in vertices])
    Bw = np.stack([disturbance_matrix(p) for p, _ in vertices])
    given = intervals.given() if intervals else {}
    deadzones = given.get("deadzone_Nm", (plant.deadzone_Nm,))
    coulomb = given.get("coulomb_friction_N", (plant.coulomb_friction_N,))[-1]
    band_Nm = max(actuator_band_Nm(dataclasses.replace(p, deadzone_Nm=d,
                                                       coulomb_friction_N=coulomb),
                                   compensation_Nm) for p in plants for d in deadzones)
    w_upper = np.array([band_Nm, platform.x_accel_bound_mps2])
    return Polytope(A, Bu, Bw, w_upper, -w_upper, tuple(z for _, z in vertices),
                    plant.track_half_length_m)


def rig_polytope(cfg: RigConfig) -> Polytope:
    """The config's polytope: [plant] and [platform], over [plant_intervals] where given,
    the band less [control] deadzone_compensation_Nm."""
    return polytope(cfg.plant, cfg.platform, cfg.plant_intervals,
                    cfg.control.deadzone_compensation_Nm)


Derivative = Callable[[Sequence[float], float, float, float], tuple[float, float, float, float]]


def cart_stick_dynamics(plant: PlantParams, friction_N: float = 0.0) -> Derivative:
    """ẋ of eqs. (21)–(22) as f(x, τ N*m, ẍ_p, z̈_p m/s²): the cart–stick dynamics, torque
    and platform in; `friction_N`, Coulomb friction at the cart (Karnopp: a cart slower
    than STICK_MPS stays put while the friction can hold it; ẍ_c is then exactly 0).

    Plain floats in and out, the plant's constants taken once: the simulator calls it 16
    times per loop period.
    """
    ms, mc, ls = plant.stick_mass_kg, plant.cart_mass_kg, plant.stick_half_length_m
    g = plant.gravity_mps2
    k = force_per_torque(plant)
    b = plant.viscous_friction_N_per_mps
    m, msls, ms34 = mc + ms, ms * ls, 0.75 * ms
    sin, cos, copysign = math.sin, math.cos, math.copysign

    def f(x: Sequence[float], tau_Nm: float, xdd_p_mps2: float, zdd_p_mps2: float
          ) -> tuple[float, float, float, float]:
        _, xc_dot, th, th_dot = x
        s, c = sin(th), cos(th)
        # [[m_c + m_s, m_s l_s cos θ], [3/4 m_s cos θ, m_s l_s]] [ẍ_c, θ̈]ᵀ = rhs
        a12, a21 = msls * c, ms34 * c
        r1 = k * tau_Nm + m * xdd_p_mps2 + msls * s * th_dot**2 - b * xc_dot
        r2 = ms34 * ((g - zdd_p_mps2) * s + xdd_p_mps2 * c)
        if friction_N:
            if abs(xc_dot) < STICK_MPS:
                th_dd_held = r2 / msls  # the stick on a cart that does not move
                hold_N = r1 - a12 * th_dd_held  # what friction must take to keep it so
                if abs(hold_N) <= friction_N:
                    return (xc_dot, 0.0, th_dot, th_dd_held)
                r1 -= copysign(friction_N, hold_N)
            else:
                r1 -= copysign(friction_N, xc_dot)
        det = m * msls - a12 * a21
        return (xc_dot, (r1 * msls - a12 * r2) / det, th_dot, (m * r2 - a21 * r1) / det)

    return f


def nonlinear_derivative(
    plant: PlantParams, x: Sequence[float], tau_Nm: float, xdd_p_mps2: float,
    zdd_p_mps2: float, friction_N: float = 0.0,
) -> tuple[float, float, float, float]:
    """ẋ of eqs. (21)–(22) once (`cart_stick_dynamics` for many calls)."""
    return cart_stick_dynamics(plant, friction_N)(x, tau_Nm, xdd_p_mps2, zdd_p_mps2)


def deadzone(tau_Nm: np.ndarray, delta_Nm: float) -> np.ndarray:
    """Figure 1's deadzone on an array of torques: 0 within ±δ, else τ ∓ δ."""
    return np.sign(tau_Nm) * np.maximum(np.abs(tau_Nm) - delta_Nm, 0.0)


def accelerations(plant: PlantParams, theta_rad: np.ndarray, thetadot_radps: np.ndarray,
                  force_N: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ẍ_c, θ̈ of eqs. (21)–(22) on arrays, the platform still, `force_N` at the cart (the
    ballscrew's, less friction): what `rtctl identify` fits to a recording."""
    ms, mc, ls, g = (plant.stick_mass_kg, plant.cart_mass_kg, plant.stick_half_length_m,
                     plant.gravity_mps2)
    s, c = np.sin(theta_rad), np.cos(theta_rad)
    r1 = force_N + ms * ls * s * thetadot_radps**2
    r2 = 0.75 * ms * g * s
    a11, a12, a21, a22 = mc + ms, ms * ls * c, 0.75 * ms * c, ms * ls
    det = a11 * a22 - a12 * a21
    return (r1 * a22 - a12 * r2) / det, (a11 * r2 - a21 * r1) / det


def rk4_step(f: Callable[[Sequence[float], float], Sequence[float]], x: Sequence[float],
             t: float, h: float) -> tuple[float, float, float, float]:
    """One classical Runge–Kutta step of ẋ = f(x, t) for the 4 states, from (x, t) over h.
    Unrolled on plain floats: the simulator takes 16 of these per loop period."""
    k1 = f(x, t)
    k2 = f((x[0] + 0.5 * h * k1[0], x[1] + 0.5 * h * k1[1], x[2] + 0.5 * h * k1[2],
            x[3] + 0.5 * h * k1[3]), t + 0.5 * h)
    k3 = f((x[0] + 0.5 * h * k2[0], x[1] + 0.5 * h * k2[1], x[2] + 0.5 * h * k2[2],
            x[3] + 0.5 * h * k2[3]), t + 0.5 * h)
    k4 = f((x[0] + h * k3[0], x[1] + h * k3[1], x[2] + h * k3[2], x[3] + h * k3[3]), t + h)
    c = h / 6.0
    return (x[0] + c * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0]),
            x[1] + c * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1]),
            x[2] + c * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2]),
            x[3] + c * (k1[3] + 2 * k2[3] + 2 * k3[3] + k4[3]))
