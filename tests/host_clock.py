"""What the host's clock did while a test ran on it: cyclictest in the background (rt-tests),
asked for its figures so far when a test needs them for its message, and the load average.
A test whose result depends on the host's timing prints these when it fails; and the priority
its simulated devices run at."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path


def as_a_device() -> list[str]:
    """The command prefix that runs a simulated device's process at SCHED_FIFO 70, below the
    loop's 80, where this host lets us (root, chrt): a rig's devices answer a SYNC within
    microseconds whatever else the host runs, and so must theirs here, beside other work."""
    return ["chrt", "-f", "70"] if os.geteuid() == 0 and shutil.which("chrt") else []


# cyclictest's status line, as it prints it on SIGUSR1 or at its end.
STATUS = re.compile(r"T:\s*0 .*C:\s*(\d+) Min:\s*(\d+) Act:\s*(\d+) Avg:\s*(\d+) Max:\s*(\d+)")


class HostClock:
    """cyclictest at SCHED_FIFO `priority` (root only) waking every `interval_us`: its worst
    wake-up since it started is the longest the host held a ready thread off a CPU."""

    def __init__(self, out: Path, interval_us: int = 10_000, priority: int = 90) -> None:
        self.out = out
        self.interval_us = interval_us
        exe = shutil.which("cyclictest")
        self.proc: subprocess.Popen[bytes] | None = None
        if exe is None:
            return
        rt = ["-p", str(priority)] if os.geteuid() == 0 else []
        with open(out, "wb") as f:
            self.proc = subprocess.Popen([exe, "-q", *rt, "-i", str(interval_us)], stdout=f,
                                         stderr=subprocess.STDOUT)

    def figures(self) -> str:
        load = os.getloadavg()
        text = f"load average {load[0]:.2f} {load[1]:.2f} on {os.cpu_count()} CPUs"
        if self.proc is None:
            return f"{text}; cyclictest not installed (apt-get install rt-tests)"
        if self.proc.poll() is not None:
            return f"{text}; cyclictest exited ({self.proc.returncode}): {self._last()}"
        self.proc.send_signal(signal.SIGUSR1)
        time.sleep(0.2)
        return f"{text}; {self._last()}"

    def _last(self) -> str:
        lines = list(STATUS.finditer(self.out.read_text(errors="replace")))
        if not lines:
            return "cyclictest has printed no figures yet"
        cycles, _, _, avg, worst = (int(g) for g in lines[-1].groups())
        return (f"cyclictest every {self.interval_us / 1e3:g} ms: {cycles} wake-ups, "
                f"wake-up latency avg {avg} us, max {worst} us")

    def close(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            self.proc.wait(timeout=30)
