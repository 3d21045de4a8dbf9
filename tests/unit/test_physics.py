"""The simulator's physics: linear agreement, energy, the actuator band, the track ends."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.linalg import expm

from rtctl.config import PlantParams, PlatformMotion
from rtctl.design.plant import force_per_torque, state_matrix
from rtctl.platform import CsvProfile, PlatformProfile, Sinusoid
from rtctl.sim.physics import ActuatorBand, Physics


@dataclasses.dataclass
class Constant(PlatformProfile):
    xdd: float = 0.0
    zdd: float = 0.0

    def accel(self, t_s: float) -> tuple[float, float]:
        return self.xdd, self.zdd


def physics(x0, profile=None, band="none", substeps=10, plant=None) -> Physics:
    plant = plant or PlantParams()
    return Physics(plant, profile or Constant(), ActuatorBand(band, plant.deadzone_Nm),
                   np.array(x0, float), substeps=substeps)


def test_small_angle_response_matches_the_linear_model():
    x0 = np.array([0.0, 0.0, 1e-5, 0.0])
    p = physics(x0)
    A = state_matrix(PlantParams(), 0.0)
    for _ in range(500):  # 0.5 s at 1 ms
        p.step(1e-3, 0.0)
    linear = expm(A * 0.5) @ x0
    assert p.x == pytest.approx(linear, rel=1e-4, abs=1e-12)
    # The growth rate is the unstable eigenvalue sqrt(A[3,2]): theta = theta0 cosh(lambda t).
    lam = float(np.max(np.linalg.eigvals(A).real))
    assert lam == pytest.approx(math.sqrt(A[3, 2]))
    assert p.x[2] / x0[2] == pytest.approx(math.cosh(lam * 0.5), rel=1e-4)


def energy(p: Physics, g_eff: float) -> float:
    """Kinetic + potential energy of cart and stick; the model is frictionless."""
    pl = p.plant
    xc_dot, th, th_dot = p.x[1], p.x[2], p.x[3]
    ms, mc, ls = pl.stick_mass_kg, pl.cart_mass_kg, pl.stick_half_length_m
    vx, vz = xc_dot + ls * math.cos(th) * th_dot, -ls * math.sin(th) * th_dot
    kinetic = 0.5 * mc * xc_dot**2 + 0.5 * ms * (vx**2 + vz**2) + ms * ls**2 / 6 * th_dot**2
    return kinetic + ms * g_eff * ls * math.cos(th)


def test_energy_of_the_frictionless_model_drifts_less_than_1e_6_over_10_s():
    # A platform accelerating at 2g in the paper's sign convention turns gravity around:
    # the stick then hangs and swings for the whole 10 s instead of falling at once.
    g = PlantParams().gravity_mps2
    p = physics([0.0, 0.0, 0.6, 0.0], profile=Constant(zdd=2 * g))
    e0 = energy(p, -g)
    swing = e0 - energy(dataclasses.replace(p, x=np.zeros(4)), -g)
    for _ in range(10_000):
        p.step(1e-3, 0.0)
    # Measured: ~5e-14 of the swing energy with RK4 at 0.1 ms; bound 1e-6 of it.
    assert abs(energy(p, -g) - e0) / swing < 1e-6
    assert not p.crashed and not p.fallen
    assert abs(p.x[2]) > 0.1  # still swinging


@pytest.mark.parametrize("kind", ["deadzone", "hysteresis", "backlash", "quantization", "none"])
def test_band_nonlinearities_stay_within_delta(kind):
    delta = 0.0228
    band = ActuatorBand(kind, delta)
    t = np.linspace(0, 4, 4001)
    u = 0.1 * np.sin(2 * np.pi * t) + 0.03 * np.sin(17 * t)
    out = np.array([band(float(v)) for v in u])
    assert np.max(np.abs(out - u)) <= delta + 1e-12
    if kind != "none":
        assert np.max(np.abs(out - u)) > 0.5 * delta  # the band is really used


def test_deadzone_passes_nothing_inside_and_shifts_outside():
    band = ActuatorBand("deadzone", 0.0228)
    assert band(0.02) == 0.0 and band(-0.0228) == 0.0
    assert band(0.1) == pytest.approx(0.1 - 0.0228)
    assert band(-0.1) == pytest.approx(-0.1 + 0.0228)


def test_backlash_holds_until_the_play_is_taken_up():
    band = ActuatorBand("backlash", 0.02)
    assert band(0.05) == pytest.approx(0.03)
    assert band(0.04) == pytest.approx(0.03)  # reversing within the play: output holds
    assert band(0.0) == pytest.approx(0.02)


def test_cart_hitting_the_end_stop_is_a_crash_event():
    p = physics([0.14, 0.5, 0.0, 0.0])
    for _ in range(100):
        p.step(1e-3, 0.0)
    assert p.crashed and p.x[0] == pytest.approx(0.15) and p.x[1] == 0.0
    assert any("crash" in text for _, text in p.events)


def test_an_end_stop_met_slowly_stops_the_cart_without_a_crash():
    p = physics([0.149, 0.03, 0.0, 0.0])
    for _ in range(100):
        p.step(1e-3, 0.05)  # pressing on
    assert not p.crashed and p.at_end_stop and p.x[0] == pytest.approx(0.15)
    assert [text for _, text in p.events if "met the end stop" in text]


def at_the_cart(plant: PlantParams, friction_Nm: float) -> PlantParams:
    """The plant with Coulomb friction of friction_Nm at the motor, as the cart feels it."""
    return dataclasses.replace(plant, coulomb_friction_N=friction_Nm * force_per_torque(plant))


def held_cart(tau_Nm: float, friction_Nm: float, seconds: float = 0.5) -> Physics:
    """From rest, upright, on a still platform: nothing but the torque moves the cart."""
    p = physics([0.0, 0.0, 0.0, 0.0], band="deadzone", substeps=4)
    p.plant = at_the_cart(p.plant, friction_Nm)
    for _ in range(round(seconds / 1e-3)):
        p.step(1e-3, tau_Nm)
    return p


def test_coulomb_friction_holds_the_cart_until_the_torque_exceeds_deadzone_plus_friction():
    delta = PlantParams().deadzone_Nm
    assert held_cart(delta + 0.049, 0.05).x[0] == 0.0  # stuck: not a creep
    moving = held_cart(delta + 0.051, 0.05)
    assert moving.x[0] > 0 and moving.x[1] > 0
    # Once moving, it slows at the friction's rate and comes to rest, exactly.
    p = physics([0.0, 0.05, 0.0, 0.0], substeps=4)
    p.plant = at_the_cart(p.plant, 0.05)
    for _ in range(200):
        p.step(1e-3, 0.0)
    assert p.x[1] == 0.0 and 0 < p.x[0] < 0.002


def test_a_falling_stick_is_reported():
    p = physics([0.0, 0.0, 0.05, 0.0])
    for _ in range(2000):
        p.step(1e-3, 0.0)
    assert p.fallen and abs(p.x[2]) == pytest.approx(math.pi / 2)
    assert [text for _, text in p.events if "fallen" in text]


def test_paper_platform_motion_and_its_scale():
    s = Sinusoid(PlatformMotion())
    peak = max(abs(s.accel(t)[0]) for t in np.linspace(0, 10, 1001))
    assert peak == pytest.approx(0.1 * (2 * math.pi / 10) ** 2, rel=1e-3)
    s.scale = 3.0
    assert max(abs(s.accel(t)[1]) for t in np.linspace(0, 10, 1001)) == pytest.approx(3 * peak,
                                                                                      rel=1e-3)


def test_csv_profile_is_differentiated_twice(tmp_path):
    t = np.linspace(0, 10, 2001)
    rows = "\n".join(f"{a},{0.1 * math.sin(2 * math.pi * a / 10)},{0.8}" for a in t)
    path = tmp_path / "motion.csv"
    path.write_text("t_s,x_p_m,z_p_m\n" + rows + "\n")
    prof = CsvProfile(path)
    expected = Sinusoid(PlatformMotion()).accel(2.5)[0]
    assert prof.accel(2.5)[0] == pytest.approx(expected, rel=1e-3)
    assert prof.accel(2.5)[1] == pytest.approx(0.0, abs=1e-9)


def test_bad_csv_profile_is_named(tmp_path):
    from rtctl.config import ConfigError
    path = tmp_path / "bad.csv"
    path.write_text("t_s,x_p_m,z_p_m\n0,0,0\n0,1,1\n")
    with pytest.raises(ConfigError, match=r"bad\.csv"):
        CsvProfile(path)


@pytest.mark.parametrize("seed", range(4))
def test_one_rk4_step_per_period_away_from_events_is_within_1e_10_of_64_substeps(seed):
    # The paper's plant on the moving platform under exact state feedback (no encoders, no
    # rounding: nothing that amplifies a 1e-12 difference into a count), from a random
    # state near the paper's x0: the simulator's stepping against a reference of 64 RK4
    # substeps per period.
    from rtctl.config import load_config
    from rtctl.sim.physics import COARSE_STEP_S
    cfg = load_config()
    rng = np.random.default_rng(seed)
    x0 = np.array([-0.117, 0.0, -0.014, 0.128]) * rng.uniform(0.5, 1.2, 4)
    K = np.array([4.78, 11.38, 21.39, 4.44])
    profile = Sinusoid(cfg.platform)
    fast = Physics(cfg.plant, profile, ActuatorBand("deadzone", cfg.plant.deadzone_Nm),
                   x0.copy(), substeps=4)
    ref = Physics(cfg.plant, profile, ActuatorBand("deadzone", cfg.plant.deadzone_Nm),
                  x0.copy(), substeps=1, step_s=COARSE_STEP_S / 64)
    worst = np.zeros(4)
    for _ in range(5000):  # 5 s
        fast.step(1e-3, float(K @ fast.x))  # each its own loop: the stick is unstable
        ref.step(1e-3, float(K @ ref.x))
        worst = np.maximum(worst, np.abs(fast.x - ref.x))
    assert abs(fast.t_s - ref.t_s) < 1e-9  # 320000 additions of h against 5000
    assert worst[0] < 1e-10 and worst[2] < 1e-10, worst  # m, rad (measured: 3e-13)
    assert worst[1] < 1e-9 and worst[3] < 1e-9, worst  # m/s, rad/s


def test_a_step_that_meets_the_end_stop_is_taken_in_substeps():
    # 1 m/s toward the end: the coarse step would carry the cart 1 mm past it; in
    # substeps the stop is met within a quarter period, as the uniform substeps did.
    p = physics([0.1495, 1.0, 0.0, 0.0], substeps=4)
    p.step(1e-3, 0.0)
    assert p.crashed and p.x[0] == pytest.approx(0.15) and p.x[1] == 0.0
    t_hit = p.events[0][0]
    assert t_hit == pytest.approx(0.5e-3)  # the substep that crossed 0.15 m
