"""`rtctl demo` as a user runs it: a summary, a recording, exit status 0 when balanced."""

from __future__ import annotations

import subprocess
import sys

from rtctl.telemetry.report import info


def test_demo_balances_and_records(tmp_path):
    r = subprocess.run([sys.executable, "-m", "rtctl.apps.cli", "demo", "--seconds", "4",
                        "--quiet"], cwd=tmp_path, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    out = r.stdout
    assert "BALANCED" in out and "faults: none" in out
    assert "max |x_c| 0.118" in out and "entered the ultimate bound" in out
    recordings = list((tmp_path / "recordings").glob("sim-*.mcap"))
    assert len(recordings) == 1 and str(recordings[0]) in out
    assert "faults: 0" in info(recordings[0])


def test_demo_with_a_gain_that_cannot_balance_exits_non_zero(tmp_path):
    bad = tmp_path / "bare.json"
    bad.write_text('{"K": [[1.0, 1.0, 1.0, 1.0]]}')  # no certificate: refused at start
    r = subprocess.run([sys.executable, "-m", "rtctl.apps.cli", "demo", "--seconds", "2", "--quiet",
                        "--gains", str(bad)], cwd=tmp_path, capture_output=True, text=True,
                       timeout=180)
    assert r.returncode != 0
    assert "Traceback" not in r.stderr
