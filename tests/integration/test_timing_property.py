"""The timing certificate's promise over random patterns, in lockstep (issue 25).

Inside the gains' certified tolerance (stalls up to k periods, up to l replies of the drive,
the encoder or both lost in a row, each event at least N cycles after the last; and SYNCs
up to 0.3 of a period late, which the certificate does not cover) the loop holds: RUNNING
to the end, no end stop or fall, the true state back in x'Px <= tau_inv. One event past
the tolerance is stopped by its interlock (OVERRUN, ENCODER_STALE) before any end stop or
fall. Events closer together than N are not certified, and no interlock counts them: they
are not drawn here.
"""

from __future__ import annotations

import itertools
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rtctl.design import gains as gains_file
from rtctl.lockstep import LateCycle, MasterStall
from rtctl.runtime.commands import CommandName
from rtctl.vocabulary import Cause, Mode

from ..conftest import PAPER_GAINS
from .rig import Rig, sim_config

OBSERVER_GAINS = PAPER_GAINS.parent / "paper-observer.json"
GAINS = {"finite differences": PAPER_GAINS, "observer": OBSERVER_GAINS}
FIRST_S = 0.3  # plant s: the first event, after the capture
SETTLE_S = 1.0  # after the last event: back in the ultimate bound by then
X0 = np.array([0.01, 0.0, 0.01, 0.0])  # inside the ultimate bound
_serial = itertools.count()


@dataclass(frozen=True)
class Event:
    kind: str  # "stall", "late", "lost encoder", "lost drive", "lost both"
    at_s: float
    size: float  # periods stalled, fraction late, or replies lost

    def timing(self) -> list:
        if self.kind == "stall":
            return [MasterStall(self.at_s, int(self.size))]
        if self.kind == "late":
            return [LateCycle(self.at_s, self.size)]
        return []

    def faults(self) -> list[str]:
        if not self.kind.startswith("lost"):
            return []
        nodes = {"lost encoder": ["encoder"], "lost drive": ["drive"],
                 "lost both": ["encoder", "drive"]}[self.kind]
        return [f"drop@{self.at_s:.3f}:node={n},count={int(self.size)}" for n in nodes]

    def length_cycles(self) -> int:
        return int(self.size) if self.kind != "late" else 1


def certified(name: str):
    gain = gains_file.load(GAINS[name])
    return gain, gain.timing


@st.composite
def inside(draw, cert, at_most: int = 5) -> list[Event]:
    events, t = [], FIRST_S
    for _ in range(draw(st.integers(1, at_most))):
        kind = draw(st.sampled_from(["stall", "late", "lost encoder", "lost drive",
                                     "lost both"]))
        if kind == "stall":
            size = float(draw(st.integers(1, cert.max_stall_periods)))
        elif kind == "late":
            size = draw(st.floats(0.05, 0.3))
        else:
            size = float(draw(st.integers(1, cert.max_lost_replies)))
        ev = Event(kind, round(t, 3), size)
        events.append(ev)
        # The next one N normal cycles after this one's block, and a few cycles' slack for
        # where in a period a step lands.
        gap = cert.min_spacing_cycles + ev.length_cycles() + draw(st.integers(5, 40))
        t += gap / 1000.0
    return events


@st.composite
def past(draw, cert) -> tuple[list[Event], Cause]:
    before = draw(st.one_of(st.just([]), inside(cert, at_most=2)))
    t = (before[-1].at_s + 0.08) if before else FIRST_S
    kind = draw(st.sampled_from(["stall", "lost encoder", "lost drive", "lost both"]))
    if kind == "stall":
        # Past the certificate, short of the drive's own 20 ms RPDO deadline.
        size, cause = draw(st.integers(cert.max_stall_periods + 1, 18)), Cause.OVERRUN
    else:
        size = draw(st.integers(cert.max_lost_replies + 1, cert.max_lost_replies + 10))
        cause = Cause.ENCODER_STALE
    return [*before, Event(kind, round(t, 3), float(size))], cause


def run(name: str, events: list[Event], seconds: float):
    """The rig on the sim config with these gains and events, armed, for `seconds` of plant
    time; returns the rig (closed) and the true states."""
    with tempfile.TemporaryDirectory(prefix="rtctl-timing-") as work:
        cfg = sim_config(f"timing-{next(_serial)}")
        rig = Rig(cfg, Path(work), GAINS[name], x0=X0,
                  faults=tuple(f for e in events for f in e.faults()),
                  timing=tuple(sorted((x for e in events for x in e.timing()),
                                      key=lambda x: x.at_s)))
        try:
            rig.loop.submit(CommandName.ARM, timeout=10)
            rig.run(round(seconds * cfg.control.rate_hz))
            return rig, rig.truth().copy()
        finally:
            rig.close()


def physics_events(rig: Rig) -> list[tuple[float, str]]:
    return [(t, e) for t, e in rig.sim.events
            if e.startswith(("crash", "the cart met the end stop", "fallen"))]


@pytest.mark.slow
@pytest.mark.parametrize("name", GAINS)
def test_every_pattern_inside_the_certified_tolerance_is_held(name):
    gain, cert = certified(name)
    P, tau_inv = gain.cert.P, gain.cert.tau_inv

    @settings(max_examples=30, deadline=None, derandomize=True,
              suppress_health_check=[HealthCheck.too_slow])
    @given(inside(cert))
    def held(events):
        seconds = events[-1].at_s + SETTLE_S
        rig, truth = run(name, events, seconds)
        assert rig.loop.sup.mode == Mode.RUNNING, (events, rig.daemon.events)
        assert not physics_events(rig), (events, physics_events(rig))
        x = truth[-100:, 1:5]
        xPx = np.einsum("ij,jk,ik->i", x, P, x)
        assert xPx.max() <= tau_inv, (
            f"true state not back in x'Px <= {tau_inv:g} {SETTLE_S:g} s after {events}: "
            f"{xPx.max():.3f}")

    held()


@pytest.mark.slow
@pytest.mark.parametrize("name", GAINS)
def test_one_event_past_the_tolerance_is_stopped_by_its_interlock(name):
    _, cert = certified(name)

    @settings(max_examples=10, deadline=None, derandomize=True,
              suppress_health_check=[HealthCheck.too_slow])
    @given(past(cert))
    def stopped(pattern):
        events, cause = pattern
        rig, _ = run(name, events, events[-1].at_s + 0.1)
        assert rig.loop.sup.mode == Mode.FAULT and rig.loop.sup.cause == cause, (
            events, rig.daemon.events)
        assert not physics_events(rig), (events, physics_events(rig))

    stopped()
