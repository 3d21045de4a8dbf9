"""Identification over a family of simulated rigs (rtctl/sim/family.py), not the one the
round trip was tuned on: for every draw each interval holds its truth to ±10 % (a friction
next to none aside); a refusal names what the data lack. A confident interval that misses
the truth fails.

A few fixed seeds here (hypothesis, derandomized); tools/identify_family.py runs many,
with the design and balance after each."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rtctl.apps.demo import balance
from rtctl.apps.identify import load_segments
from rtctl.apps.round_trip import SETTLE_S
from rtctl.config import load_config
from rtctl.design.identify import (
    ADEQUATE,
    MIN_MOVING_S,
    PARAMETERS,
    REST_GUARD_S,
    IdentificationError,
    identify,
)
from rtctl.design.plant import force_per_torque
from rtctl.design.workflow import encoder_counts
from rtctl.sim.family import RANGES, Rig, draw, too_wide
from rtctl.sim.simulator import true_plant

EXCITE_S = 60.0  # the round trip's
# What a refusal must name: a parameter the data do not pin down, the motion the model
# does not explain, or too little of it (friction held the cart).
REFUSAL = re.compile(r"do not determine (" + "|".join(PARAMETERS) + r")|does not explain|"
                     r"too little motion: the cart moved faster than [0-9.]+ m/s")


def noisy_rig() -> Rig:
    """A draw, with 1.5 counts of encoder noise (its own is next to none)."""
    return Rig(7, {**draw(7).sim, "encoder_noise_counts": 1.5})


def test_a_drawn_rig_is_the_simulator_s_truth(tmp_path):
    assert all(lo <= draw(7).sim[k] <= hi for k, (lo, hi) in RANGES.items())
    rig = noisy_rig()
    cfg = load_config(rig.write_config(tmp_path / "rig.toml"))
    truth, p, s = true_plant(cfg), cfg.plant, cfg.sim
    assert truth.stick_half_length_m == pytest.approx(p.stick_half_length_m
                                                      * s.stick_half_length_scale)
    # The motor's Coulomb friction is the cart's, through the ballscrew.
    assert truth.coulomb_friction_N == pytest.approx(s.coulomb_friction_Nm
                                                     * force_per_torque(p))
    assert s.encoder_noise_counts == rig.sim["encoder_noise_counts"] > 0


def test_the_config_s_encoder_noise_reaches_the_recording(tmp_path):
    rig = noisy_rig()
    config = rig.write_config(tmp_path / "rig.toml")
    quiet = balance(2.0, None, quiet=True, silent=True, config=config, record_dir=tmp_path / "a",
                    sim_changes={"encoder_noise_counts": 0.0})
    noisy = balance(2.0, None, quiet=True, silent=True, config=config, record_dir=tmp_path / "b")
    rough = [_roughness(Path(r.recording), cfg=load_config(config)) for r in (quiet, noisy)]
    assert rough[1] > 3 * rough[0], rough  # 1.5 counts against rounding alone


def _roughness(mcap: Path, cfg) -> float:
    (seg, *_) = load_segments([mcap], cfg.control.rate_hz)
    return float(np.std(np.diff(seg.theta_rad, 2)))


@pytest.mark.slow
@settings(max_examples=3, derandomize=True, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(seed=st.integers(0, 2**16))
def test_on_any_rig_of_the_family_every_interval_holds_the_truth_to_10_percent(tmp_path, seed):
    rig = draw(seed)
    where = tmp_path / f"seed-{seed}"
    cfg = load_config(rig.write_config(where.with_suffix(".toml")))
    run = balance(SETTLE_S + EXCITE_S + 0.5, None, quiet=True, silent=True,
                  config=Path(cfg.source), record_dir=where,
                  excite={"seconds": EXCITE_S, "delay_s": SETTLE_S})
    assert run.balanced and run.recording, f"{rig.describe()}: the recording run failed"
    segments = load_segments([Path(run.recording)], cfg.control.rate_hz)
    truth = true_plant(cfg)
    try:
        ident = identify(segments, cfg.plant, cfg.control.rate_hz, encoder_counts(cfg)[1])
    except IdentificationError as exc:
        assert REFUSAL.search(str(exc)), f"{rig.describe()}: a refusal that names nothing: {exc}"
        pytest.fail(f"{rig.describe()}: refused, where the cart reference should move any "
                    f"rig of the family: {exc}")
    missed = [f"{n} [{e.low:.5g}, {e.high:.5g}] against {getattr(truth, n):.5g}"
              for n, e in ident.estimates.items()
              if not e.held and not e.low <= getattr(truth, n) <= e.high]
    assert not missed, f"{rig.describe()}: confident and wrong: {missed}"
    wide = too_wide(ident, run.excitation["cart_speed_mps"])
    assert not wide, f"{rig.describe()}: wider than the family's promise: {wide}"


@pytest.mark.slow
def test_a_drawn_rig_with_three_times_the_deadzone_is_recovered_redesigned_and_balanced(
        tmp_path):
    """Seed 1: deadzone x2.9 and Coulomb friction, a band of 0.072 N*m, beyond which problem
    (33) has no solution within the 8 N*m limit; identified, the deadzone inverted, the
    design over what its interval leaves verified and balancing 20 s from the paper's x0."""
    from rtctl.apps.round_trip import round_trip

    rig = draw(1)
    assert rig.sim["deadzone_scale"] > 2.8
    done = round_trip(rig.write_config(tmp_path / "rig.toml"), tmp_path, EXCITE_S)
    assert done.identification is not None, done.refused
    assert not done.missed and done.verified and done.balanced, (done.missed, done.stopped)


def test_a_cart_that_friction_holds_is_refused_for_too_little_motion_naming_how_long_it_moved(
        tmp_path):
    """A drawn rig with the family's most Coulomb friction (0.02 N*m at the motor), excited
    by a PRBS alone: it moves the cart past 0.02 m/s for little more than the release from
    x0, too little to fit (such fits missed their truth on drawn rigs); refused, saying how
    long it moved and what would move it."""
    rig = Rig(3, {**draw(3).sim, "coulomb_friction_Nm": 0.02})
    segments, cfg = _recorded(rig, tmp_path, {"cart_speed_mps": 0.0})
    with pytest.raises(IdentificationError) as e:
        identify(segments, cfg.plant, cfg.control.rate_hz, encoder_counts(cfg)[1])
    said = str(e.value)
    moved = re.search(r"too little motion: the cart moved faster than 0.02 m/s \(and "
                      rf"{REST_GUARD_S:g} s or more from slower\) for ([0-9.]+) s of the 1[89] s",
                      said)
    assert moved and float(moved.group(1)) < MIN_MOVING_S, said
    assert "held by Coulomb friction" in said and "`rtctl commission`" in said, said
    assert re.search(r"fitted to all of it, the cart's residual is [0-9]+ times the encoders' "
                     rf"noise \(at most {ADEQUATE:g} times is a fit\)", said), said


def test_the_default_excitation_s_cart_reference_moves_that_cart_and_identifies_its_rig(
        tmp_path):
    """The same rig, the default excitation: the loop follows the cart reference past the
    friction, and every interval holds its truth at 10 % or better."""
    rig = Rig(3, {**draw(3).sim, "coulomb_friction_Nm": 0.02})
    segments, cfg = _recorded(rig, tmp_path, {})
    ident = identify(segments, cfg.plant, cfg.control.rate_hz, encoder_counts(cfg)[1])
    truth = true_plant(cfg)
    for name, e in ident.estimates.items():
        if e.held:
            continue
        true = getattr(truth, name)
        assert e.low <= true <= e.high, f"{name} [{e.low:.5g}, {e.high:.5g}] against {true:.5g}"
        assert (e.high - e.low) / 2 <= 0.1 * abs(e.value), f"{name} [{e.low:.5g}, {e.high:.5g}]"
    assert ident.rest_below_mps > 0  # the cart's rests at the turns left out


def _recorded(rig: Rig, where: Path, excite: dict) -> tuple[list, object]:
    """15 s of `excite` (an "excite" request's keys) on `rig`, balanced by K*."""
    cfg = load_config(rig.write_config(where / "rig.toml"))
    run = balance(SETTLE_S + 15.0 + 0.5, None, quiet=True, silent=True,
                  config=Path(cfg.source), record_dir=where,
                  excite={"seconds": 15.0, "delay_s": SETTLE_S, **excite})
    assert run.balanced and run.recording, rig.describe()
    return load_segments([Path(run.recording)], cfg.control.rate_hz), cfg
