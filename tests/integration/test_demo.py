"""`rtctl demo` as a user runs it: a summary, a recording, exit status 0 when balanced."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np

from rtctl.telemetry.report import PLOT_NEEDS, entered_at, info, load, release_s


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
    # The estimate's entry into the ultimate bound, as `rtctl plot` shows it: on the
    # recording's /state, timed from the release.
    said = float(re.search(r"estimate x\^ \(as rtctl plot shows it\) ([0-9.]+) s", out)[1])
    data = load(recordings[0], PLOT_NEEDS)
    state = [m for _, m in data["/state"]]
    t = np.array([m["t_s"] for m in state]) - release_s(state)
    entered = entered_at(t, np.array([m["xPx"] for m in state]), data["/gains"][-1][1]["tau_inv"])
    assert entered is not None and round(entered, 2) == said, (entered, said)


def test_demo_with_a_gain_that_cannot_balance_exits_non_zero(tmp_path):
    bad = tmp_path / "bare.json"
    bad.write_text('{"K": [[1.0, 1.0, 1.0, 1.0]]}')  # no certificate: refused at start
    r = subprocess.run([sys.executable, "-m", "rtctl.apps.cli", "demo", "--seconds", "2", "--quiet",
                        "--gains", str(bad)], cwd=tmp_path, capture_output=True, text=True,
                       timeout=180)
    assert r.returncode != 0
    assert "Traceback" not in r.stderr


def demo(tmp_path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rtctl.apps.cli", "demo", "--quiet", *args],
                          cwd=tmp_path, capture_output=True, text=True, timeout=180)


def test_the_demo_replays_the_master_s_stalls_and_late_cycles(tmp_path):
    """A stall of 3 periods and a SYNC 0.6 of a period late are held; a stall of 9 periods
    (one past the gains' timing certificate) is stopped by OVERRUN, and the exit status
    says so."""
    held = demo(tmp_path, "--seconds", "3", "--master-stall", "1.5:3", "--late-cycle", "2:0.6")
    assert held.returncode == 0 and "BALANCED" in held.stdout, held.stdout + held.stderr
    tripped = demo(tmp_path, "--seconds", "3", "--master-stall", "1.5:9")
    assert tripped.returncode == 1 and "OVERRUN" in tripped.stdout, tripped.stdout


def test_the_demo_refuses_timing_faults_it_cannot_replay(tmp_path):
    for args, said in ((["--master-stall", "2.0"], "expected AT_S:PERIODS"),
                       (["--master-stall", "2:0"], "at least 1 period"),
                       (["--late-cycle", "2:1.5"], "fraction of a period in (0, 1)"),
                       (["--late-cycle", "2:0.5", "--realtime"], "lockstep")):
        r = demo(tmp_path, *args)
        assert r.returncode == 2 and said in r.stderr, (args, r.stderr)
        assert "Traceback" not in r.stderr
    assert not (tmp_path / "recordings").exists(), "a refused demo records nothing"
