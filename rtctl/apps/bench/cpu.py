"""CPU per control cycle, part by part, on one workload: the paper's scenario balanced by
the demo's gains with telemetry and recording on (`rtctl bench`, section "cpu").

Three ways to run it: in one process in lockstep (the demo, the tests), in one process on
the clock (`rtctl demo --realtime`, `rtctl run --embedded-sim`), and on the clock with the
simulator in a process of its own (`rtctl sim` beside the daemon, on the host-local bus).
Each thread's CPU comes from its own clock (pthread_getcpuclockid), each process's from
/proc; the simulator's share of the loop's thread (it answers a SYNC in the sender's
thread, `rtctl.sim.localbus`) is timed around its frame handler.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from rtctl.apps.demo import DEMO_GAINS
from rtctl.config import load_config
from rtctl.runtime.commands import CommandName
from rtctl.runtime.daemon import Daemon
from rtctl.sim.localbus import INTERFACE
from rtctl.sim.service import SIM_CONFIG
from rtctl.sim.simulator import Simulator, on_local_bus
from rtctl.vocabulary import Mode

MODES = ("lockstep", "realtime", "realtime_sim_process")
SIM_READY_TIMEOUT_S = 30.0


def _process_cpu_s(pid: int) -> float:
    """utime + stime of a process, s (/proc/PID/stat, fields 14 and 15)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _threads_cpu_s(skip: set[int]) -> dict[str, float]:
    """CPU s of each live thread of this process but `skip` (idents), by name."""
    out: dict[str, float] = {}
    for t in threading.enumerate():
        if t.ident is None or t.ident in skip:
            continue
        try:
            cpu = time.clock_gettime(time.pthread_getcpuclockid(t.ident))
        except (OSError, ProcessLookupError):
            continue  # ended meanwhile
        out[t.name] = out.get(t.name, 0.0) + cpu
    return out


class _TimedHandler:
    """The simulator's frame handler, timed on the calling thread's CPU clock."""

    def __init__(self, sim: Simulator) -> None:
        self.sim = sim
        self.cpu_s = 0.0

    def __call__(self, msg: Any) -> None:
        t0 = time.thread_time()
        self.sim.handle_frame(msg)
        self.cpu_s += time.thread_time() - t0


def _start_sim_process(cfg_path: Path, channel: str, work: Path) -> subprocess.Popen[bytes]:
    """`rtctl sim` on the host-local bus; ready once it has joined the channel."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "rtctl.apps.cli", "sim", "--config", str(cfg_path),
         "--interface", INTERFACE, "--channel", channel],
        stdout=subprocess.DEVNULL, stderr=open(work / "sim.log", "wb"))  # noqa: SIM115
    from rtctl.sim.localbus import bus_dir
    end = time.monotonic() + SIM_READY_TIMEOUT_S
    while not any(bus_dir(channel).glob(f"{proc.pid}-*")):
        if proc.poll() is not None or time.monotonic() > end:
            proc.kill()
            raise RuntimeError(f"rtctl sim did not join channel {channel}: "
                               f"{(work / 'sim.log').read_text()[-500:]}")
        time.sleep(0.05)
    return proc


def measure(mode: str, seconds: float) -> dict[str, Any]:
    """One run of `seconds` of plant time in `mode` (MODES): wall time, real-time factor,
    the loop's figures and CPU per cycle (us) of each part."""
    work = Path(tempfile.mkdtemp(prefix="rtctl-bench-cpu-"))
    cfg, sim_bus = on_local_bus(load_config(SIM_CONFIG), "rtctl-bench")
    cfg = dataclasses.replace(cfg, telemetry=dataclasses.replace(
        cfg.telemetry, record=True, record_dir=str(work / "rec")))
    lockstep = mode == "lockstep"
    sim: Simulator | None = None
    sim_proc = None
    timed = None
    if mode == "realtime_sim_process":
        sim_bus.shutdown()
        sim_proc = _start_sim_process(SIM_CONFIG, cfg.bus.channel, work)
    else:
        sim = Simulator(cfg, sim_bus, lockstep=lockstep, tick_s=0.01)
        sim.start()
        timed = _TimedHandler(sim)
        sim_bus.handle_in_sender(timed)
    daemon = Daemon(cfg, config_path=SIM_CONFIG, gains_file=DEMO_GAINS, lockstep=lockstep,
                    state_dir=work / "state", control_socket=work / "c.sock",
                    telemetry_log_level="WARNING", ring_capacity=1 << 16)
    try:
        daemon.start()
        loop = daemon.loop
        assert loop is not None
        cycles = round(seconds * cfg.control.rate_hz)
        stop = threading.Event()
        loop_cpu: list[float] = []

        def run() -> None:
            c0 = time.thread_time()
            daemon.run(stop, cycles, whole_process=True)  # as `rtctl run` and the demo
            loop_cpu.append(time.thread_time() - c0)

        runner = threading.Thread(target=run, name="rtctl-loop", daemon=True)
        me = threading.get_ident()
        loop.submit(CommandName.ARM, timeout=10)  # taken at the first cycle
        others0 = _threads_cpu_s({me})
        tele_pid = daemon.telemetry.proc.pid if daemon.telemetry is not None else None
        tele0 = _process_cpu_s(tele_pid) if tele_pid else 0.0
        sim0 = _process_cpu_s(sim_proc.pid) if sim_proc is not None else 0.0
        wall0 = time.monotonic()
        runner.start()
        runner.join()
        wall = time.monotonic() - wall0
        sim1 = _process_cpu_s(sim_proc.pid) if sim_proc is not None else 0.0
        others1 = _threads_cpu_s({me, runner.ident or 0})
        time.sleep(1.0)  # the telemetry process drains the ring's last records
        tele1 = _process_cpu_s(tele_pid) if tele_pid else 0.0
        k = max(loop.k, 1)
        sim_in_loop = timed.cpu_s if timed is not None else 0.0
        others = {n: 1e6 * (others1[n] - others0.get(n, 0.0)) / k for n in others1}
        # The simulator's own: its clock thread, and the notifier of its bus (named by it).
        mine = f"({os.path.basename(sim_bus.path)})"
        sim_threads = sum(v for n, v in others.items() if n == "rtctl-sim" or mine in n)
        per_cycle = {
            "loop_thread": 1e6 * (loop_cpu[0] - sim_in_loop) / k,
            "daemon_other_threads": sum(others.values()) - sim_threads,
            "telemetry_process": 1e6 * (tele1 - tele0) / k,
            "simulator": (1e6 * sim_in_loop / k + sim_threads) if sim_proc is None
            else 1e6 * (sim1 - sim0) / k,
        }
        per_cycle["total"] = sum(per_cycle.values())
        st = loop.stats.summary()
        return {"mode": mode, "cycles": loop.k, "plant_s": loop.k / cfg.control.rate_hz,
                "wall_s": wall, "real_time_factor": loop.k / cfg.control.rate_hz / wall,
                "final_mode": loop.sup.mode.name,
                "balanced": loop.sup.mode in (Mode.RUNNING, Mode.IDLE)
                and loop.sup.cause.name == "NONE",
                "late": st["late"], "cpu_us_per_cycle": per_cycle,
                "threads_us_per_cycle": others}
    finally:
        daemon.close()
        if sim is not None:
            sim.stop()
        if sim_proc is not None:
            sim_proc.terminate()
            try:
                sim_proc.wait(10)
            except subprocess.TimeoutExpired:
                sim_proc.kill()


def cpu_section(seconds: float) -> dict[str, Any]:
    """Each mode once, `seconds` of plant time each."""
    return {mode: measure(mode, seconds) for mode in MODES}
