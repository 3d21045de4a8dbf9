"""The model-mismatch interlock (MODEL_MISMATCH, DESIGN.md §5) in lockstep: the world
wrong in a way no number the daemon reads shows, tripped before any end stop; and the
rigs the gains are for, over a seeded family, never tripping it."""

from __future__ import annotations

import dataclasses
import random
import shutil

import numpy as np
import pytest

from rtctl.runtime.commissioning import CommissioningStore, Record
from rtctl.vocabulary import Cause, Mode

from ..conftest import PAPER_GAINS
from .wrong_rig import WRONG, commission_the_wrong_rig

OBSERVER_GAINS = PAPER_GAINS.parent / "paper-observer.json"
END_STOP_M = 0.15  # the simulated track's end stops, true metres
CENTRED_X0 = (0.0, 0.0, -0.014, 0.128)  # the paper's x0 with the cart at the centre


@pytest.fixture(scope="module")
def commissioned(tmp_path_factory):
    return commission_the_wrong_rig(tmp_path_factory)


def wrong_rig(commissioned, rig_factory, tmp_path, record=None, x0=None, **sim):
    """The commissioned wrong rig, with another record made current if given."""
    shutil.copytree(commissioned[0], tmp_path / "state", symlinks=True)
    if record is not None:
        CommissioningStore(tmp_path / "state" / "commissioning").add(record)
    return rig_factory(gains=OBSERVER_GAINS, rig={"name": "sim-wrong"}, sim={**WRONG, **sim},
                       commissioning={"required": True}, x0=x0)


def first_trip(rig, cycles: int) -> tuple[Cause, float]:
    """Arm, run; the first fault's cause and when (s after the arm). Fails if the cart met
    an end stop in the whole run, the drive's quick stop after the trip included."""
    reply = rig.request("arm")
    assert reply["ok"], reply
    records = rig.run(cycles)
    faults = np.flatnonzero(records["mode"] == Mode.FAULT)
    assert len(faults), f"no fault in {cycles} cycles; {rig.daemon.events[-4:]}"
    i = faults[0]
    met = np.abs(rig.truth()[:, 1]).max()
    assert met < END_STOP_M, f"the cart met an end stop (|x_c| {met:.4f} m): {rig.sim.events}"
    return Cause(int(records["cause"][i])), float(records["t_s"][i] - records["t_s"][0])


@pytest.mark.parametrize("scale", [1e-3, 1e-2, 1e-1])
def test_a_record_whose_scale_is_off_trips_model_mismatch_before_an_end_stop(
        commissioned, rig_factory, tmp_path, monkeypatch, scale):
    """The issue's reproduction (its m_per_count 1000x too small; without the interlock the
    cart met the end stop at 7 m/s, torque at -8 N*m, while the daemon said x_c = 0), with
    the start-up check against pitch and feed constant taken out: as a slipping coupling
    or a drive's wrong factor group would leave the record looking right."""
    _, record = CommissioningStore(commissioned[0] / "commissioning").current()
    off = dataclasses.replace(record, cart=dataclasses.replace(
        record.cart, m_per_count=record.cart.m_per_count * scale))
    monkeypatch.setattr(Record, "config_problems", lambda self, cfg: [])
    rig = wrong_rig(commissioned, rig_factory, tmp_path, record=off)
    cause, after_s = first_trip(rig, 2000)
    assert cause == Cause.MODEL_MISMATCH, rig.loop.sup.cause_figures
    assert after_s < 0.2, f"tripped {after_s:.3f} s after the arm"  # seen: 88-113 ms


def test_a_stick_sign_flipped_after_commissioning_trips_model_mismatch_before_an_end_stop(
        commissioned, rig_factory, tmp_path):
    """The record says the stick counts the other way; the encoder has been turned round
    since. From the centre (from the paper's x0, 13 mm inside the soft limit's stop point,
    SOFT_TRACK is first, at 27 ms)."""
    rig = wrong_rig(commissioned, rig_factory, tmp_path, x0=CENTRED_X0,
                    stick_sign_flipped=not WRONG["stick_sign_flipped"])
    cause, after_s = first_trip(rig, 2000)
    assert cause == Cause.MODEL_MISMATCH, rig.loop.sup.cause_figures
    assert after_s < 0.1, f"tripped {after_s:.3f} s after the arm"  # seen: 49 ms
    assert "stick" in rig.loop.sup.cause_figures


def drawn_rig(seed: int) -> dict:
    """A rig the paper's K* with the observer is for: masses within ±10 %, up to 4 counts
    of encoder noise, Coulomb friction up to 0.01 N*m, the platform at 0-100 %."""
    r = random.Random(seed)
    return {"cart_mass_scale": r.uniform(0.9, 1.1), "stick_mass_scale": r.uniform(0.9, 1.1),
            "encoder_noise_counts": r.choice([0.0, 1.0, 2.0, 4.0]),
            "coulomb_friction_Nm": r.uniform(0.0, 0.01), "platform_scale": r.uniform(0.0, 1.0),
            "seed": seed}


@pytest.mark.parametrize("seed", range(4))
def test_over_a_family_of_right_rigs_model_mismatch_never_trips(rig_factory, seed):
    """The paper's whole x0 transient and platform motion, 8 s; the innovations' means
    peaked under a third of the limits over seeds 0-11 (stick 1.6e-3 of 5e-3 rad)."""
    sim = drawn_rig(seed)
    rig = rig_factory(gains=OBSERVER_GAINS, sim=sim)
    assert rig.request("arm")["ok"]
    records = rig.run(8000)
    sup = rig.loop.sup
    assert Cause.MODEL_MISMATCH not in {Cause(int(c)) for c in records["cause"]}, (
        sim, sup.cause_figures)
    assert sup.mode == Mode.RUNNING, (sim, sup.cause.name, sup.cause_figures)
