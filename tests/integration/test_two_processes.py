"""`rtctl sim` and `rtctl run` as two processes on the host-local bus, as the README shows
them: on the host's clock, the paper's whole 20 s scenario with K* and the observer, the
default estimator (the HIL guest, 20x slower, runs its first 8 s on SocketCAN).

Slowed 2x: at 1x this host's own wake-up latency (cyclictest p99 0.7 ms while the suite
runs) makes late cycles an OVERRUN; what is tested here is the two processes' bus. The
host stalls the daemon now and then (24 ms seen: 12 periods of plant time, the drive
holding its torque): with finite differences such a stall near the paper's x0 can send
the cart at 0.7 m/s and rightly trip SOFT_TRACK; the observer holds 25 ms stalls every
0.6 s of wall time."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from rtctl.runtime import control
from rtctl.sim.localbus import INTERFACE

from ..conftest import ROOT
from ..host_clock import as_a_device
from ..steady_loop import wait_for_steady_loop

# Alone: beside the nice-19 lockstep workers, with the devices at SCHED_FIFO 70, one CI run
# of two still tripped MODEL_MISMATCH (11 replies missing, 2 deadlines skipped in 3,153
# cycles: the observer's innovations 0.043 mm against 0.03 mm).
pytestmark = [pytest.mark.slow, pytest.mark.alone]

BALANCE_S = 20.0  # of plant time, after the arm: the paper's whole scenario
SLOWDOWN = 2.0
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
                      # missing cycles, not 5 and 3, before an OVERRUN or a stale encoder:
                      # looser than the gains' timing certificate, so waived.
                      "[supervisor]\noverrun_streak = 100\nstale_cycles = 10\n"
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
        while (now := status())["mode"] in ("ARMED", "RUNNING") and (
                now["cycle"] - armed_at < BALANCE_S * 1000):
            assert daemon.poll() is None, (tmp_path / "daemon.log").read_text()[-3000:]
            assert time.monotonic() < end + SLOWDOWN * BALANCE_S + 60, f"stuck: {now}"
            time.sleep(0.2)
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
    left = tmp_path / "can" / channel
    assert not left.exists() or not any(left.iterdir()), list(left.iterdir())  # both shut down
