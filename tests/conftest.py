"""Shared fixtures: the paper's rig, its polytope, and the designs that tests reuse."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from rtctl.config import load_config
from rtctl.design import gains
from rtctl.design.plant import polytope

from .host_clock import HostClock

ROOT = Path(__file__).resolve().parent.parent
PAPER_GAINS = ROOT / "configs" / "gains" / "paper.json"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """A test the host's timing can spoil says so in its name (on_the_host_clock): it is
    a `realtime` test too, which tools/test runs beside nothing but the lockstep tests, at
    nice 19."""
    for item in items:
        if "on_the_host_clock" in item.name:
            item.add_marker(pytest.mark.realtime)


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
    synth = pytest.importorskip("rtctl.design.synth")
    return synth.SynthOptions(gamma0=cfg.design.gamma0, weight_tau_inv=cfg.design.weight_tau_inv,
                              weight_Y=cfg.design.weight_Y, margin=cfg.design.lmi_margin)


@pytest.fixture(scope="session")
def ours(model, opts):
    """Our optimum of problem (33)."""
    from rtctl.design import synth
    return synth.synthesize(model, opts)


@pytest.fixture(scope="session")
def host_clock(tmp_path_factory):
    """cyclictest for the whole session (in the HIL suite, in the guest): what the host's clock
    did, for the failure messages of the tests on it."""
    # In a slowed guest a stall worth telling is slowdown times longer, and each wake-up
    # costs as much more: cyclictest wakes less often there.
    slowdown = float(os.environ.get("RTCTL_HIL_SLOWDOWN", "1"))
    clock = HostClock(tmp_path_factory.mktemp("clock") / "cyclictest.log",
                      interval_us=int(10_000 * max(1.0, slowdown / 5)))
    yield clock
    print(f"\nthe host's clock over this session: {clock.figures()}")
    clock.close()
