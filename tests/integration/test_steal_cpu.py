"""tools/steal-cpu, the reproducible stolen-CPU load (issue 25): it really holds a thread
off its CPU in bursts, and under it the real-time loop with either estimator balances or
is stopped by an interlock, never driven into an end stop. Bounded: each load stops by
itself within seconds."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

from ..conftest import PAPER_GAINS, ROOT

pytestmark = pytest.mark.realtime  # on the host's clock
STEAL = ROOT / "tools" / "steal-cpu"
OBSERVER_GAINS = PAPER_GAINS.parent / "paper-observer.json"
PROBE = """
import os, time
os.sched_setaffinity(0, {0})
end = time.monotonic() + %f
last, gaps = time.monotonic(), []
while (now := time.monotonic()) < end:
    if now - last > 0.003:
        gaps.append(now - last)
    last = now
    time.sleep(0.0002)
print(len(gaps))
"""

needs_fifo = pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO bursts need root")


def test_the_tool_refuses_a_duty_over_half_and_an_unbounded_run():
    for args, said in ((["--burst-ms", "30", "--every-ms", "50", "--seconds", "1"],
                        "over 50% of --every-ms"),
                       (["--burst-ms", "1", "--every-ms", "50", "--seconds", "601"],
                        "--seconds: must be in (0, 600]"),
                       (["--burst-ms", "1", "--every-ms", "50", "--seconds", "1",
                         "--cpus", "999"], "this process may use")):
        r = subprocess.run([sys.executable, str(STEAL), *args], capture_output=True,
                           text=True, timeout=30)
        assert r.returncode == 2 and said in r.stderr, r.stderr


@needs_fifo
def test_the_bursts_hold_a_thread_off_its_cpu():
    """5 ms bursts every 50 ms for 1 s on CPU 0: a thread pinned there sees them as gaps
    of over 3 ms, about 20 (the host's own noise adds few)."""
    probe = subprocess.Popen([sys.executable, "-c", PROBE % 1.2], stdout=subprocess.PIPE,
                             text=True)
    steal = subprocess.run([sys.executable, str(STEAL), "--burst-ms", "5", "--every-ms", "50",
                            "--cpus", "0", "--seconds", "1"], capture_output=True, text=True,
                           timeout=30)
    gaps = int(probe.communicate(timeout=30)[0])
    assert steal.returncode == 0, steal.stderr
    assert re.search(r"cpu 0: 20 bursts, median 5\.\d\d ms", steal.stdout), steal.stdout
    assert 15 <= gaps <= 40, f"{gaps} gaps over 3 ms in the probe's 1.2 s (20 bursts ran)"


@needs_fifo
@pytest.mark.slow
@pytest.mark.parametrize("gains", [OBSERVER_GAINS, PAPER_GAINS],
                         ids=["observer", "finite differences"])
def test_under_stolen_cpu_the_loop_balances_or_an_interlock_stops_it(gains):
    """3 ms bursts every 100 ms on every CPU, above the loop's priority: the loop is held
    off (late cycles), and the run either balances or ends in a named fault, no end stop
    hit. How often each estimator balances is measured in issue 25's note, not here."""
    steal = subprocess.Popen([sys.executable, str(STEAL), "--burst-ms", "3", "--every-ms",
                              "100", "--seconds", "12"], stdout=subprocess.PIPE, text=True)
    try:
        demo = subprocess.run([sys.executable, "-m", "rtctl.apps.cli", "demo", "--realtime",
                               "--seconds", "5", "--quiet", "--gains", str(gains)],
                              capture_output=True, text=True, cwd=ROOT, timeout=120)
    finally:
        steal.terminate()  # ours, by PID; it also stops by itself
        steal.communicate(timeout=30)
    out = demo.stdout
    late = re.search(r"loop: \d+ cycles, (\d+) late", out)
    assert late and int(late.group(1)) >= 1, f"the bursts did not hold the loop off:\n{out}"
    assert "CRASHED" not in out, out
    balanced = out.rstrip().endswith("\nBALANCED")
    faulted = re.search(r"^faults: (?!none)", out, re.M)
    assert balanced or faulted, out
