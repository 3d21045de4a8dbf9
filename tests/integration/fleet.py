"""The fleet's processes for the tests: `rtctl router` on a free loopback port, lockstep
rigs as its Zenoh clients, and a process's stdout read line by line."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from rtctl.telemetry import keyspace

from ..conftest import PAPER_GAINS, ROOT
from ..zenoh_peer import free_port

# Lockstep daemons start in seconds; three on two cores, with their telemetry processes.
START_S = 90.0


class Lines:
    """A process's stdout, line by line, from a thread: `wait_for` a line, or fail."""

    def __init__(self, proc: subprocess.Popen, what: str) -> None:
        self.proc, self.what, self.lines = proc, what, []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, pattern: str, timeout: float) -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            hit = next((ln for ln in list(self.lines) if re.search(pattern, ln)), None)
            if hit is not None:
                return hit
            if self.proc.poll() is not None and not self.lines:
                break
            time.sleep(0.1)
        raise AssertionError(f"{self.what}: no line matching {pattern!r} in {timeout:g} s "
                             f"(exit {self.proc.poll()}); it printed:\n"
                             + "\n".join(self.lines[-40:]))


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "rtctl.apps.cli", *args]


def start_rig(tmp: Path, name: str, router: str, login: tuple[str, str] | None = None
              ) -> subprocess.Popen:
    text = (ROOT / "configs/sim.toml").read_text()
    text = text.replace('name = "sim"', f'name = "{name}"').replace(
        'zenoh_config = "zenoh-loopback.json5"',
        f"zenoh_config = '{keyspace.client_config(router, login)}'\nrecord = false")
    config = tmp / f"{name}.toml"
    config.write_text(text)
    return subprocess.Popen(cli("run", "--config", str(config), "--embedded-sim", "--lockstep",
                                "--no-realtime", "--arm", "--gains", str(PAPER_GAINS),
                                "--state-dir", str(tmp / name), "--socket",
                                str(tmp / f"{name}.sock")),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def start_router(procs: list[subprocess.Popen], *args: str) -> str:
    """`rtctl router` on a free loopback port, listening; its endpoint."""
    router = f"tcp/127.0.0.1:{free_port()}"
    procs.append(r := subprocess.Popen(cli("router", "--listen", router, *args),
                                       stdout=subprocess.PIPE, text=True))
    Lines(r, "rtctl router").wait_for("listening on", 30)
    return router


def ctrl_c(proc: subprocess.Popen, what: str, timeout_s: float = 30.0) -> int:
    """SIGINT, and its exit status; not gone in `timeout_s`: SIGABRT, which faulthandler
    answers with every thread's stack on stderr, and an AssertionError that shows them."""
    proc.send_signal(signal.SIGINT)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGABRT)
        proc.wait(timeout=30)
        raise AssertionError(f"{what} did not stop in {timeout_s:g} s after SIGINT; its threads "
                             f"at SIGABRT:\n{proc.stderr.read()[-6000:]}") from None
