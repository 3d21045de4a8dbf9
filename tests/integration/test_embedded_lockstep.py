"""`rtctl run --embedded-sim --lockstep`: the simulator keeps the loop's clock (one period
per SYNC), so the run balances the paper's scenario as `rtctl demo` does, at whatever speed
this machine gives it, and stops cleanly on SIGTERM."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from rtctl.runtime.control import call

from ..conftest import PAPER_GAINS, ROOT

PLANT_S = 20.0  # as long as `rtctl demo` runs the paper's scenario
WALL_TIMEOUT_S = 240.0  # lockstep runs ~3x real time here; a loaded 2-core machine, slower


def test_embedded_sim_in_lockstep_balances_20_s_without_heartbeat_lost(tmp_path):
    config = tmp_path / "sim.toml"
    config.write_text((ROOT / "configs/sim.toml").read_text()
                      .replace('zenoh_config = "zenoh-loopback.json5"', "enabled = false"))
    sock = tmp_path / "c.sock"
    log_path = tmp_path / "daemon.log"
    with open(log_path, "w") as log_file:
        proc = subprocess.Popen([sys.executable, "-m", "rtctl.apps.cli", "run", "--config",
                                 str(config), "--embedded-sim", "--lockstep", "--arm",
                                 "--gains", str(PAPER_GAINS), "--state-dir",
                                 str(tmp_path / "state"), "--socket", str(sock)],
                                cwd=ROOT, stdout=log_file, stderr=subprocess.STDOUT)
    try:
        end = time.monotonic() + WALL_TIMEOUT_S
        status: dict = {}
        while True:
            if proc.poll() is not None:
                pytest.fail(f"the daemon exited ({proc.returncode}):\n{log_path.read_text()}")
            if sock.exists():
                status = call(sock, {"cmd": "status"}, timeout=30)
                assert status["ok"], status
                assert status["mode"] != "FAULT", (status["cause"], status["cause_text"])
                if status["cycle"] / status["rate_hz"] >= PLANT_S:
                    break
            if time.monotonic() > end:
                pytest.fail(f"{PLANT_S:g} s of plant time not reached in {WALL_TIMEOUT_S:g} s "
                            f"of wall time: {status.get('cycle')} cycles")
            time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    out = log_path.read_text()
    assert rc == 0, out
    assert status["mode"] == "RUNNING" and status["cause"] == "NONE", status
    state = status["state"]
    assert abs(state["x_c_m"]) < 0.13 and abs(state["theta_rad"]) < 0.05, state
    assert status["xPx"] <= 1.0, status  # back inside the certified set
    assert "HEARTBEAT_LOST" not in out and "Traceback" not in out, out
    assert "torque_Nm=0.000" in out  # the simulated drive ended with no torque
