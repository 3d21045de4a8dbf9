"""A whole rig (simulator + daemon, one process, the host-local bus) to attack."""

from __future__ import annotations

import itertools
import os
import time

import pytest

from rtctl.runtime.loop import ControlLoop

from ..conftest import PAPER_GAINS
from ..integration.conftest import channel, rig_factory  # noqa: F401
from ..integration.rig import Rig, sim_config

_channels = itertools.count()


def make_rig(work, *, lockstep: bool, gains=PAPER_GAINS) -> Rig:
    name = f"rtctl-hostile-{os.getpid()}-{next(_channels)}"
    return Rig(sim_config(name), work, gains, lockstep=lockstep)


def wait_running(loop: ControlLoop, timeout_s: float = 30.0) -> None:
    """Bounded: the loop has started cycling, or the test fails saying so."""
    end = time.monotonic() + timeout_s
    while loop.k < 10:
        assert time.monotonic() < end, f"the loop ran {loop.k} cycles in {timeout_s:g} s"
        time.sleep(0.01)


@pytest.fixture(scope="module")
def live_rig(tmp_path_factory):
    """The loop on the clock in a thread of its own, as `rtctl run` runs it."""
    rig = make_rig(tmp_path_factory.mktemp("live"), lockstep=False)
    rig.run_async()
    wait_running(rig.loop)
    yield rig
    rig.close()


@pytest.fixture
def held_rig(tmp_path):
    """Lockstep, the loop not running: it takes commands only when the test runs cycles."""
    rig = make_rig(tmp_path, lockstep=True)
    yield rig
    rig.close()
