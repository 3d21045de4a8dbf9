"""The telemetry process as the daemon keeps it: started SCHED_OTHER, its first line (where
it records, or why not) awaited, restarted within a second if it dies, stopped at the end.
The process itself is `rtctl/telemetry/process.py`."""

from __future__ import annotations

import logging
import selectors
import subprocess
import sys
import threading

from rtctl.processes import ordinary

log = logging.getLogger("rtctl")
# The daemon's wait for the process's first line (its recording) before it goes on without.
FIRST_LINE_TIMEOUT_S = 20.0


class TelemetryProcess:
    """The daemon's side: start the process, restart it when it dies, stop it."""

    def __init__(self, args: list[str], restart_delay_s: float = 1.0) -> None:
        self.args = args
        self.restart_delay_s = restart_delay_s
        self.proc: subprocess.Popen | None = None
        self.restarts = 0
        self.recording: str | None = None
        self.first_line = ""
        self._stop = threading.Event()
        self._watch: threading.Thread | None = None

    def start(self) -> TelemetryProcess:
        self._spawn()
        self._watch = threading.Thread(target=self._watchdog, name="rtctl-telemetry-watch",
                                       daemon=True)
        self._watch.start()
        return self

    def _spawn(self) -> None:
        extra = ["--skip-backlog"] if self.restarts else []
        # A restart comes from the watch thread, SCHED_FIFO under `rtctl run`: not inherited.
        self.proc = subprocess.Popen(ordinary([sys.executable, "-m", "rtctl.telemetry.process",
                                               *self.args, *extra]),
                                     stdout=subprocess.PIPE, text=True)
        if "--record-dir" in self.args:
            self.first_line = self._first_line()
            path = self.first_line.removeprefix("recording to ")
            self.recording = path if path != self.first_line else None

    def _first_line(self) -> str:
        """The process's "recording to PATH" or "recording off: why"; or, if it says nothing
        in FIRST_LINE_TIMEOUT_S or dies first, a line saying so (start-up never hangs here)."""
        assert self.proc is not None and self.proc.stdout is not None
        with selectors.DefaultSelector() as sel:
            sel.register(self.proc.stdout, selectors.EVENT_READ)
            if not sel.select(FIRST_LINE_TIMEOUT_S):
                return (f"recording unknown: the telemetry process (pid {self.proc.pid}) said "
                        f"nothing in {FIRST_LINE_TIMEOUT_S:g} s")
        line = self.proc.stdout.readline().strip()
        return line or (f"recording off: the telemetry process (pid {self.proc.pid}) exited "
                        f"with {self.proc.wait()} before it started recording")

    def _watchdog(self) -> None:
        while not self._stop.wait(self.restart_delay_s):
            if self.proc is not None and self.proc.poll() is not None:
                log.warning("telemetry process exited (%s); restarting", self.proc.returncode)
                self.restarts += 1
                self._spawn()

    def stop(self) -> None:
        self._stop.set()
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
