"""`rtctl bench` runs and reports every figure: a short run, with no cyclictest on PATH.

The figures themselves are this machine's (the README's table says which run); what is
held here is the report's shape, that each figure was measured, and that the runs it
times did what they say (cycles, plant time).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.realtime]

SECONDS = 1.0
PERCENTILES = {"p50", "p99", "p99.9", "max", "n"}
CPU_PARTS = {"loop_thread", "daemon_other_threads", "telemetry_process", "simulator", "total"}
CPU_RUN = {"mode", "cycles", "plant_s", "wall_s", "real_time_factor", "final_mode", "balanced",
           "late", "cpu_us_per_cycle", "threads_us_per_cycle"}
SECTIONS = {"quick", "seconds", "date", "machine", "cpu", "jitter", "cost", "top_rate",
            "telemetry", "synthesis", "bus", "goals"}


def finite(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> tuple[dict, str, str]:
    work = tmp_path_factory.mktemp("bench")
    # Only the interpreter's directory: no cyclictest (nor anything else from /usr/bin).
    env = {**os.environ, "PATH": str(Path(sys.executable).parent)}
    assert not any((Path(d) / "cyclictest").exists() for d in env["PATH"].split(os.pathsep))
    r = subprocess.run([sys.executable, "-m", "rtctl.apps.cli", "bench", "--quick",
                        "--seconds", str(SECONDS), "-o", str(work / "r.json")], cwd=work,
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"rtctl bench exited {r.returncode}:\n{r.stderr[-3000:]}"
    return (json.loads((work / "r.json").read_text()), (work / "r.md").read_text(), r.stdout)


def test_the_report_has_every_section(report) -> None:
    rep, md, out = report
    assert set(rep) == SECTIONS
    assert rep["quick"] is True and rep["seconds"] == SECONDS
    assert set(rep["machine"]) == {"host", "kernel", "cpus", "python"}
    assert rep["machine"]["cpus"] >= 1
    assert "CPU per cycle (us)" in md and "| goal | verdict | measured |" in md
    assert md.strip() in out  # the table printed is the table written


def test_cpu_per_cycle_is_measured_for_each_part_in_each_mode(report) -> None:
    cpu = report[0]["cpu"]
    assert set(cpu) == {"lockstep", "realtime", "realtime_sim_process"}
    for mode, run in cpu.items():
        assert set(run) == CPU_RUN, mode
        assert run["mode"] == mode
        assert run["cycles"] == round(SECONDS * 1000), (mode, run["cycles"])
        assert run["plant_s"] == pytest.approx(SECONDS)
        assert finite(run["wall_s"]) and run["wall_s"] > 0
        assert run["real_time_factor"] == pytest.approx(run["plant_s"] / run["wall_s"])
        parts = run["cpu_us_per_cycle"]
        assert set(parts) == CPU_PARTS, mode
        assert all(finite(v) and v >= 0 for v in parts.values()), (mode, parts)
        # Each part really ran: the loop, the simulator and the telemetry process all work
        # every cycle (the daemon's other threads may be idle that long).
        for part in ("loop_thread", "simulator", "telemetry_process"):
            assert parts[part] > 0, (mode, part, parts)
        assert parts["total"] == pytest.approx(sum(v for k, v in parts.items() if k != "total"))
        assert all(finite(v) for v in run["threads_us_per_cycle"].values())
    # In lockstep nothing waits for the clock: faster than real time on any machine.
    assert cpu["lockstep"]["real_time_factor"] > 1.0
    assert cpu["lockstep"]["late"] == 0


def test_without_cyclictest_its_figures_say_why_and_the_rest_is_measured(report) -> None:
    rep = report[0]
    j = rep["jitter"]
    assert set(j) == {"cyclictest_us", "loop_us", "ratio_loop_over_cyclictest", "sched_fifo",
                      "realtime"}
    assert "cyclictest not found" in j["cyclictest_us"]["error"]
    assert j["ratio_loop_over_cyclictest"] == {}
    assert set(j["loop_us"]) == PERCENTILES | {"over_1ms"}
    for name, p in rep["cost"].items():
        if name == "cpu_share_of_process":
            assert finite(p) and p > 0
            continue
        assert set(p) == PERCENTILES, name
        assert all(finite(v) for v in p.values()), name
        assert p["n"] > 0
    goals = {g: v for g, v, _ in rep["goals"]}
    assert goals["wake p99 <= 1.0 x cyclictest p99"] == "not measured"
    assert set(goals.values()) <= {"met", "NOT met", "not measured"}


def test_top_rate_telemetry_synthesis_and_bus_are_reported(report) -> None:
    rep = report[0]
    steps = rep["top_rate"]["steps"]
    assert steps and steps[0]["rate_hz"] == 1000
    assert all(0 <= st["late_fraction"] <= 1 and 0 <= st["missing_fraction"] <= 1
               for st in steps)
    t = rep["telemetry"]
    assert set(t) == {"records_per_s_zenoh_and_mcap", "drops_at_1kHz", "loop_wake_p99_us_on",
                      "loop_wake_p99_us_off", "ratio_on_over_off"}
    assert t["records_per_s_zenoh_and_mcap"] > 100
    assert t["drops_at_1kHz"] is not None and t["drops_at_1kHz"] >= 0
    s = rep["synthesis"]["(33) CLARABEL"]
    assert s["certificate_passes"] and finite(s["wall_s_median"])
    b = rep["bus"]
    assert b["frames_per_cycle"] == 4 and b["bits_per_cycle"] == 380
    assert b["bus_limit_hz"] == pytest.approx(b["bitrate"] / 380)
