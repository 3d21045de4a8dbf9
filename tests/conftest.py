"""Shared fixtures: the paper's rig, its polytope, and the designs that tests reuse."""

from __future__ import annotations

from pathlib import Path

import pytest

from rtctl import gains
from rtctl.config import load_config
from rtctl.plant import polytope

ROOT = Path(__file__).resolve().parent.parent
PAPER_GAINS = ROOT / "configs" / "gains" / "paper.json"


@pytest.fixture(scope="session")
def cfg():
    return load_config()


@pytest.fixture(scope="session")
def model(cfg):
    return polytope(cfg.plant, cfg.platform)


@pytest.fixture(scope="session")
def paper_gain():
    return gains.load(PAPER_GAINS)


@pytest.fixture(scope="session")
def opts(cfg):
    synth = pytest.importorskip("rtctl.synth")
    return synth.SynthOptions(gamma0=cfg.design.gamma0, weight_tau_inv=cfg.design.weight_tau_inv,
                              weight_Y=cfg.design.weight_Y, margin=cfg.design.lmi_margin)


@pytest.fixture(scope="session")
def ours(model, opts):
    """Our optimum of problem (33)."""
    from rtctl import synth
    return synth.synthesize(model, opts)
