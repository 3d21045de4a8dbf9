"""A whole rig in one process: the simulator and the daemon on one host-local channel."""

from __future__ import annotations

import dataclasses
import sys
import threading
from pathlib import Path

import can
import numpy as np

from rtctl.config import RigConfig, load_config
from rtctl.lockstep import LockstepSchedule, TimingFault
from rtctl.ring import RingReader
from rtctl.runtime.daemon import Daemon
from rtctl.runtime.service import GIL_SWITCH_INTERVAL_S
from rtctl.sim.faults import parse_step
from rtctl.sim.service import SIM_CONFIG
from rtctl.sim.simulator import Simulator

from ..host_clock import HostClock

SIM_WAKE_WALL_S = 0.002


def sim_config(channel: str, **tables) -> RigConfig:
    """configs/sim.toml on a host-local channel, with tables replaced field by field."""
    cfg = load_config(SIM_CONFIG)
    cfg = dataclasses.replace(cfg, bus=dataclasses.replace(cfg.bus, interface="rtctl_local",
                                                           channel=channel))
    # No telemetry process unless a test asks for one (configs/sim.toml turns it on).
    telemetry = tables.pop("telemetry", None)
    tables["telemetry"] = {"enabled": False} if telemetry is None else {"enabled": True,
                                                                        **telemetry}
    for table, fields in tables.items():
        cfg = dataclasses.replace(cfg, **{table: dataclasses.replace(getattr(cfg, table),
                                                                     **fields)})
    return cfg


class Rig:
    def __init__(self, cfg: RigConfig, work: Path, gains: Path, *, lockstep: bool = True,
                 faults: tuple[str, ...] = (), x0=None, clock: HostClock | None = None,
                 timing: tuple[TimingFault, ...] = ()) -> None:
        """clock: the session's cyclictest, for host_figures (the tests on the host's clock);
        timing: the master's stalls and late cycles, replayed in lockstep."""
        self.cfg = cfg
        self.clock = clock
        rate = cfg.control.rate_hz
        # On the clock the loop, the simulated devices and their threads share one GIL, as
        # in `rtctl run --embedded-sim`, which hands it over as often.
        self._switch_interval = sys.getswitchinterval()
        if not lockstep:
            sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        assert lockstep or not timing, "the master's timing faults replay in lockstep"
        schedule = LockstepSchedule(1.0 / rate, timing) if lockstep else None
        # The simulator's thread wakes every SIM_WAKE_WALL_S of wall time, however slowed: a
        # stop of this whole process moves the plant through STALL_READS wakes of it (8 ms of
        # wall time, 1 ms of plant at 8x) with the torque held, then the plant stands still.
        # Woken every 2 ms of plant time instead, a stop at 8x ran it 8 ms open loop: a held
        # 2.5 N*m of the finite-difference loop's chatter threw the cart to 1.1 m/s.
        self.sim = Simulator(cfg, can.Bus(interface="rtctl_local", channel=cfg.bus.channel),
                             lockstep=lockstep, scenario=[parse_step(f) for f in faults],
                             x0=x0, tick_s=SIM_WAKE_WALL_S / cfg.loop.slowdown,
                             truth_capacity=int(40 * rate),
                             slowdown=cfg.loop.slowdown, schedule=schedule)
        self.sim.start()
        self.daemon = Daemon(cfg, config_path=None, gains_file=gains, lockstep=lockstep,
                             state_dir=work / "state", control_socket=work / "control.sock",
                             realtime=not lockstep, schedule=schedule)
        self.daemon.start()
        self.loop = self.daemon.loop
        self.reader = RingReader(self.daemon.ring)
        self.records: list[np.ndarray] = []
        self.stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False

    def run_async(self, cycles: int | None = None) -> threading.Thread:
        self._thread = threading.Thread(target=self.daemon.run, args=(self.stop, cycles),
                                        daemon=True)
        self._thread.start()
        return self._thread

    def run(self, cycles: int) -> np.ndarray:
        """Run `cycles` more cycles in this thread; returns every record so far."""
        self.daemon.loop.run(self.stop, cycles)
        return self.collect()

    def collect(self) -> np.ndarray:
        self.records.append(self.reader.read())
        return np.concatenate(self.records)

    def request(self, name: str, **args) -> dict:
        """A command between cycles (the loop is not running in another thread)."""
        from rtctl.runtime.loop import Command
        cmd = Command(name, args)
        self.loop.commands.put(cmd)
        self.loop._take_commands()
        return cmd.reply

    def host_figures(self) -> str:
        """What the host did to the loop (late cycles, skipped deadlines, the longest stall,
        replies), and to its own clock: for the failure of a test on the host's clock."""
        st = self.loop.stats.summary()
        stall_ms = st["wake_error_us"]["max"] / 1000 / self.loop.slowdown if st["cycles"] else 0
        host = self.clock.figures() if self.clock else "(no cyclictest for this rig)"
        return (f"host: {host}; loop: {st['late']} of {st['cycles']} cycles "
                f"late, {st['skipped_deadlines']} deadlines skipped, longest stall "
                f"{stall_ms:.1f} ms of plant time (the drive's deadline is "
                f"{self.cfg.bus.rpdo_timeout_ms} ms); replies crossed {st['replies_crossed']}, "
                f"discarded {st['replies_discarded']}, missing {st['drive_tpdo_missing']}/"
                f"{st['encoder_tpdo_missing']}; events {self.daemon.events[-6:]}")

    def truth(self) -> np.ndarray:
        return self.sim.truth[:self.sim.truth_count]

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        self.daemon.close()
        self.sim.stop()
        sys.setswitchinterval(self._switch_interval)
