"""`rtctl sim` as a process: its log lines, its faults, a clean exit on SIGTERM."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

from rtctl.errors import ExitStatus

from ..conftest import ROOT


def start(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "rtctl.apps.cli", "sim", "--interface",
                             "virtual", "--channel", "cli-test", *args], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def test_sim_runs_logs_and_injects(tmp_path):
    scenario = tmp_path / "s.toml"
    scenario.write_text("[[step]]\nat_s = 0.1\nfault = 'drive_fault'\ncode = 0x2310\n")
    p = start("--seconds", "0.4", "--scenario", str(scenario), "--fault",
              "platform_scale@0.2:scale=2")
    out, _ = p.communicate(timeout=60)
    assert p.returncode == 0, out
    assert "NMT INITIALISING -> PRE-OPERATIONAL" in out
    assert "inject drive_fault(code=8976, duration_s=0.0)" in out
    assert "CiA 402 FAULT REACTION ACTIVE -> FAULT" in out
    assert "inject platform_scale(scale=2.0)" in out
    assert "stopped at t=0.4" in out
    assert "Traceback" not in out


def test_sim_exits_cleanly_on_sigterm():
    p = start()
    time.sleep(1.5)
    p.send_signal(signal.SIGTERM)
    out, _ = p.communicate(timeout=30)
    assert p.returncode == 0, out
    assert "stopped at t=" in out and "Traceback" not in out


def test_sim_bad_fault_is_one_line():
    p = start("--fault", "explode@1")
    out, _ = p.communicate(timeout=30)
    assert p.returncode == ExitStatus.BAD_INPUT
    assert "unknown fault 'explode'" in out and "Traceback" not in out


def test_sim_takes_the_configs_slowdown_and_refuses_a_bad_one(tmp_path):
    """One [loop] slowdown keeps the sim and the daemon together (the service in a VM)."""
    config = tmp_path / "slow.toml"
    config.write_text((ROOT / "configs/sim.toml").read_text().replace(
        "[loop]\n", "[loop]\nslowdown = 4\n"))
    p = start("--config", str(config), "--seconds", "0.1")
    out, _ = p.communicate(timeout=60)
    assert p.returncode == 0, out
    assert "real time, slowdown 4" in out
    assert "stopped at t=0.1" in out  # 0.1 s of plant time, 0.4 s of wall time
    p = start("--config", str(config), "--slowdown", "0.5")
    out, _ = p.communicate(timeout=30)
    assert p.returncode == ExitStatus.USAGE
    assert "argument --slowdown: must be >= 1 wall s per plant s" in out and "Traceback" not in out
    config.write_text((ROOT / "configs/sim.toml").read_text().replace(
        "[loop]\n", "[loop]\nslowdown = 0.5\n"))
    p = start("--config", str(config))
    out, _ = p.communicate(timeout=30)
    assert p.returncode == ExitStatus.BAD_INPUT
    assert "[loop] slowdown must be >= 1, got 0.5 (wall s per plant s)" in out


def test_faults_typed_on_stdin_are_injected_now():
    """`--faults-from-stdin`, as the HIL suite drives the simulator: each line a step due now;
    a bad line is named and the simulator goes on."""
    p = subprocess.Popen([sys.executable, "-m", "rtctl.apps.cli", "sim", "--interface",
                          "virtual", "--channel", "cli-stdin", "--seconds", "3",
                          "--faults-from-stdin"], cwd=ROOT, text=True, stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    out, _ = p.communicate("nonsense\nplatform_scale:scale=2\n", timeout=60)
    assert p.returncode == 0, out
    assert "inject platform_scale(scale=2.0)" in out, out
    assert "nonsense" in out and "Traceback" not in out, out
