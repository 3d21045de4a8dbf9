"""`rtctl sim` and `rtctl run` as two processes on the host-local bus, as the README shows
them: on the host's clock, the paper's whole 20 s scenario with K* and the observer, the
default estimator (the HIL guest, 20x slower, runs its first 8 s on SocketCAN).

Slowed 2x: at 1x this host's own wake-up latency (cyclictest p99 0.7 ms while the suite
runs) makes late cycles an OVERRUN; what is tested here is the two processes' bus. The
host stalls the daemon now and then (24 ms seen: 12 periods of plant time, the drive
holding its torque): with finite differences such a stall near the paper's x0 can send
the cart at 0.7 m/s and rightly trip SOFT_TRACK; the observer holds 25 ms stalls every
0.6 s of wall time. The simulator is stopped alone too (SIGSTOP, as a host that takes its
CPU): the daemon's SYNCs meanwhile keep its plant moving (`PlantClock.at_stamp`); a plant
that stood still instead is a slipping coupling, and MODEL_MISMATCH trips."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import pytest

from rtctl.runtime import control
from rtctl.sim.clock import STALL_READS
from rtctl.sim.localbus import INTERFACE

from ..conftest import ROOT
from ..host_clock import as_a_device
from ..steady_loop import wait_for_steady_loop

pytestmark = pytest.mark.slow

BALANCE_S = 20.0  # of plant time, after the arm: the paper's whole scenario
SLOWDOWN = 2.0
# The simulator stopped alone, at these cycles after the arm, for SIM_STOP_S of wall time
# each: 20 periods without a reply (stale_cycles is 60 here), 12 ms of plant time past the
# simulator's own stall detection (4 ticks of 2 ms, slowed 2x).
SIM_STOPS = (3000, 7000, 11000, 15000)
SIM_STOP_S = 0.04
SIM_TICK_S = 0.002  # rtctl sim's clock thread wakes this often (wall s, before the slowdown)
START_S = 60.0  # two Python start-ups, the daemon's checks, on a loaded 2-core host


def test_on_the_host_clock_rtctl_sim_and_rtctl_run_as_two_processes_balance_slowed_2x(
        tmp_path, host_clock):
    channel = f"two-{os.getpid()}"
    config = tmp_path / "local.toml"
    config.write_text(f'[rig]\nname = "sim"\n[bus]\ninterface = "{INTERFACE}"\n'
                      f'channel = "{channel}"\n[commissioning]\nrequired = false\n'
                      "[telemetry]\nenabled = false\n"
                      # As the slowed HIL guest (tests/hil/hilrig.py): this host stalls a
                      # process for ms now and then, in bursts; streaks of 100 late or 10
                      # (here: 60, the simulator's stops) missing cycles, not 5 and 3,
                      # before an OVERRUN or a stale encoder: looser than the gains' timing
                      # certificate, so waived.
                      "[supervisor]\noverrun_streak = 100\nstale_cycles = 60\n"
                      "waive_timing_certificate = true\n")
    env = {**os.environ, "RTCTL_CAN_DIR": str(tmp_path / "can")}
    logs = {name: open(tmp_path / f"{name}.log", "w") for name in ("sim", "daemon")}  # noqa: SIM115
    # The devices as on a rig: they answer a SYNC whatever else the host runs.
    sim = subprocess.Popen([*as_a_device(), sys.executable, "-m", "rtctl", "sim", "--interface",
                            INTERFACE, "--channel", channel, "--slowdown", str(SLOWDOWN)],
                           cwd=ROOT, env=env, stdout=logs["sim"], stderr=subprocess.STDOUT)
    daemon = None
    sock = tmp_path / "c.sock"
    try:
        end = time.monotonic() + START_S
        while not any((tmp_path / "can" / channel).glob(f"{sim.pid}-*")):
            assert sim.poll() is None and time.monotonic() < end, (
                f"rtctl sim did not join the channel: {(tmp_path / 'sim.log').read_text()}")
            time.sleep(0.05)
        daemon = subprocess.Popen(
            [sys.executable, "-m", "rtctl", "run", "--config", str(config), "--gains",
             str(ROOT / "configs/gains/paper-observer.json"), "--slowdown",
             str(SLOWDOWN), "--state-dir", str(tmp_path / "state"), "--socket", str(sock)],
            cwd=ROOT, env=env,
            stdout=logs["daemon"], stderr=subprocess.STDOUT)
        while not sock.exists():
            assert daemon.poll() is None and time.monotonic() < end, (
                (tmp_path / "daemon.log").read_text()[-3000:])
            time.sleep(0.1)

        def status() -> dict:
            return control.call(sock, {"cmd": "status"}, timeout=10)

        # Armed once the two new processes' first seconds are over (as the HIL does).
        wait_for_steady_loop(status, window_s=2.0, first_s=2.0, limit_s=60.0)
        assert control.call(sock, {"cmd": "arm"}, timeout=10)["ok"]
        armed_at = status()["cycle"]
        stops = list(SIM_STOPS)
        while (now := status())["mode"] in ("ARMED", "RUNNING") and (
                now["cycle"] - armed_at < BALANCE_S * 1000):
            assert daemon.poll() is None, (tmp_path / "daemon.log").read_text()[-3000:]
            assert time.monotonic() < end + SLOWDOWN * BALANCE_S + 60, f"stuck: {now}"
            if stops and now["cycle"] - armed_at >= stops[0]:
                stops.pop(0)
                sim.send_signal(signal.SIGSTOP)
                try:
                    time.sleep(SIM_STOP_S)
                finally:
                    sim.send_signal(signal.SIGCONT)
            time.sleep(0.05)
        assert now["mode"] == "RUNNING", (
            f"{now['mode']} ({now['cause']}: {now['cause_text']}; {now['cause_figures']}) "
            f"{now['cycle'] - armed_at} cycles after the arm; loop {now['loop']}; host: "
            f"{host_clock.figures()}")
        assert now["xPx"] <= 1.0, f"x'Px {now['xPx']:.3f} at the end: outside the ellipsoid"
    finally:
        for proc in (daemon, sim):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()
        for f in logs.values():
            f.close()
    assert daemon.returncode == 0, (tmp_path / "daemon.log").read_text()[-2000:]
    sim_log = (tmp_path / "sim.log").read_text()
    held = re.search(r"the plant stood still ([0-9.]+) s of plant time over (\d+) stall", sim_log)
    assert held, sim_log[-2000:]
    # Each stop seen, and next to nothing lost: the master's SYNCs ran through them. (What
    # the plant may lose is where the host held both processes at once.)
    would_lose_s = len(SIM_STOPS) * (SIM_STOP_S - STALL_READS * SIM_TICK_S * SLOWDOWN) / SLOWDOWN
    assert int(held[2]) >= len(SIM_STOPS), sim_log[-2000:]
    assert float(held[1]) < 0.25 * would_lose_s, (
        f"the plant stood still {held[1]} s of plant time, of the {would_lose_s:.3f} s the "
        f"simulator's stops alone would lose; host: {host_clock.figures()}")
    left = tmp_path / "can" / channel
    assert not left.exists() or not any(left.iterdir()), list(left.iterdir())  # both shut down
