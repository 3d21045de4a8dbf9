"""Fixtures for runs on the host-local bus (`rtctl_local`, rtctl.sim.localbus): a fresh
channel per test."""

from __future__ import annotations

import itertools
import os
import signal
import subprocess

import can
import canopen
import pytest

from rtctl.sim.node import EDS_DIR
from rtctl.sim.simulator import Simulator

_channels = itertools.count()


@pytest.fixture
def channel() -> str:
    return f"rtctl-test-{os.getpid()}-{next(_channels)}"


@pytest.fixture
def sim_factory(cfg, channel):
    """Start a simulator on the test's channel; stopped at teardown."""
    started: list[Simulator] = []

    def make(**kwargs) -> Simulator:
        sim = Simulator(kwargs.pop("cfg", cfg), can.Bus(interface="rtctl_local", channel=channel),
                        **kwargs)
        started.append(sim.start())
        return sim

    yield make
    for sim in started:
        sim.stop()


@pytest.fixture
def master(channel):
    """An independent CANopen master: the canopen library itself, on the same bus."""
    net = canopen.Network(can.Bus(interface="rtctl_local", channel=channel))
    net.NOTIFIER_CYCLE = 0.05
    net.connect()
    yield net
    net.disconnect()


@pytest.fixture
def raw_bus(channel):
    """A plain python-can bus to send and watch frames as an observer would (candump)."""
    bus = can.Bus(interface="rtctl_local", channel=channel)
    yield bus
    bus.shutdown()


@pytest.fixture
def observer(channel):
    """Records every frame on the bus from now on, like candump; call it for the list."""
    bus = can.Bus(interface="rtctl_local", channel=channel)
    reader = can.BufferedReader()
    notifier = can.Notifier(bus, [reader], timeout=0.05)
    seen: list[can.Message] = []

    def get() -> list[can.Message]:
        while (msg := reader.get_message(timeout=0)) is not None:
            seen.append(msg)
        return seen

    yield get
    notifier.stop()
    bus.shutdown()


def drive_node(net: canopen.Network, node_id: int = 1) -> canopen.BaseNode402:
    node = canopen.BaseNode402(node_id, str(EDS_DIR / "cia402_drive.eds"))
    net.add_node(node)
    return node


def encoder_node(net: canopen.Network, node_id: int = 2) -> canopen.RemoteNode:
    node = canopen.RemoteNode(node_id, str(EDS_DIR / "cia406_encoder.eds"))
    net.add_node(node)
    return node


def drain(bus: can.BusABC) -> None:
    """Forget what is queued, so that what follows is fresh."""
    while bus.recv(timeout=0) is not None:
        pass


def frames(bus: can.BusABC, seconds: float) -> list[can.Message]:
    """Everything seen on the bus for `seconds` (wall time)."""
    import time
    out, end = [], time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        msg = bus.recv(timeout=left)
        if msg is not None:
            out.append(msg)
    return out


@pytest.fixture
def rig_factory(channel, tmp_path, host_clock):
    """Build a Rig (simulator + daemon) on this test's channel; closed at teardown."""
    from ..conftest import PAPER_GAINS
    from .rig import Rig, sim_config

    made = []

    def make(gains=PAPER_GAINS, lockstep=True, faults=(), x0=None, timing=(), **tables):
        rig = Rig(sim_config(channel, **tables), tmp_path, gains, lockstep=lockstep,
                  faults=faults, x0=x0, clock=host_clock, timing=timing)
        made.append(rig)
        return rig

    yield make
    for rig in made:
        rig.close()


@pytest.fixture
def procs():
    """Processes a test starts: SIGTERM (then SIGKILL) at its end, last started first."""
    started: list[subprocess.Popen] = []
    yield started
    for p in reversed(started):
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
