"""`enter_realtime(whole_process=True)`: the loop's thread at its priority, every other
thread of the process SCHED_FIFO 1, below the simulated devices (70) and IRQ threads (50)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

CHILD = """
import json, os, threading
from rtctl.runtime.realtime import HELPER_PRIORITY, enter_realtime
started, done = threading.Event(), threading.Event()
def helper():
    started.set()
    done.wait(30)
t = threading.Thread(target=helper); t.start(); started.wait(30)
state = enter_realtime(60, whole_process=True)
def sched(tid):
    return [os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority]
print(json.dumps({"loop": sched(0), "helper": sched(t.native_id), "fifo": state.fifo,
                  "summary": state.summary(), "expected": HELPER_PRIORITY}))
done.set(); t.join()
"""


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root (CAP_SYS_NICE) here")
def test_the_other_threads_run_sched_fifo_1_below_every_other_real_time_task():
    # A child process of its own: the test runner must not become SCHED_FIFO.
    out = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    assert got["fifo"], got["summary"]
    assert got["loop"] == [os.SCHED_FIFO, 60]
    assert got["helper"] == [os.SCHED_FIFO, 1] and got["expected"] == 1
    assert "the process's 1 other thread SCHED_FIFO 1" in got["summary"]
