"""The rig as separate processes on SocketCAN vcan0: `rtctl sim` and `rtctl run`, the CLI
for commands, candump as an independent observer of the bus.

Everything runs in real time, stretched by RTCTL_HIL_SLOWDOWN (tools/vcan-vm sets it from
how the VM runs: 1 on a kernel with vcan, more under TCG, where Python is ~17x slower).
Plant time is what the sim and the loop agree on; wall time is plant time x SLOWDOWN.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from rtctl.runtime import control

from ..host_clock import HostClock, as_a_device
from ..steady_loop import wait_for_steady_loop

ROOT = Path(__file__).resolve().parent.parent.parent
# The gains the rig starts with: the paper's K* with the observer, the default estimator.
START_GAINS = ROOT / "configs" / "gains" / "paper-observer.json"
SLOWDOWN = float(os.environ.get("RTCTL_HIL_SLOWDOWN", "1"))
# Under TCG a process needs ~30 s to import numpy, scipy, canopen and zenoh.
START_S = 300.0
RPDO = 0x201
DRIVE_TPDO = 0x181
EMCY_DRIVE = 0x081


def rtctl(*args: str) -> list[str]:
    return [sys.executable, "-m", "rtctl.apps.cli", *args]


class Candump:
    """`candump -L vcan0` into a file: every frame with the kernel's timestamp."""

    def __init__(self, path: Path) -> None:
        self.path = path
        with open(path, "w") as f:
            # A 4 MB socket buffer: a busy guest must not make the observer drop frames.
            self.proc = subprocess.Popen(["candump", "-L", "-r", str(4 << 20), "vcan0"],
                                         stdout=f)

    def frames(self) -> list[tuple[float, int, bytes]]:
        """(1700000000.123456) vcan0 181#3702... → (t, cob, data)."""
        out = []
        for line in self.path.read_text().splitlines():
            stamp, _, frame = line.split()
            cob, _, data = frame.partition("#")
            out.append((float(stamp.strip("()")), int(cob, 16), bytes.fromhex(data)))
        return out

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGINT)
        self.proc.wait(timeout=30)


# The paper's x0 with the cart at the centre: from x0 itself the cart sits 13 mm inside the
# soft limit's predicted stop, which every other test's fault would race.
CENTRED_X0 = (0.0, 0.0, -0.014, 0.128)


def for_a_slow_guest(sim_toml: str, x0: tuple[float, float, float, float] | None = None
                     ) -> str:
    """A sim.toml's text as the slowed guest runs it (HIL rig and systemd service alike):
    the supervisor's streak tolerances, and x0 in place of the paper's if given."""
    if x0 is not None:
        sim_toml, n = re.subn(r"(?m)^x0 = .*$", f"x0 = {list(x0)}", sim_toml)
        assert n == 1, "the sim config has no one x0 line to replace"
    if SLOWDOWN > 1:
        # A slowed VM's scheduler stalls a few % of cycles past their period, in bursts:
        # streaks of 100 late or 10 missing cycles, not 5 and 3, before the supervisor
        # calls it an overrun or a stale encoder. The drive's own deadlines are unchanged.
        # 25 was too few: a CI run's guest ran 25 late in a row after 8.6 s of the balance
        # (174 of 9570 late, its cyclictest's worst 34 ms); late here is 1 ms of plant time.
        # Looser than the gains' timing certificate: waived, as a slowed guest needs.
        sim_toml += ("\n[supervisor]\noverrun_streak = 100\nstale_cycles = 10\n"
                     "waive_timing_certificate = true\n")
    return sim_toml


class HilRig:
    def __init__(self, work: Path, *, telemetry: str | None, clock: HostClock,
                 x0: tuple[float, float, float, float] | None = None) -> None:
        """telemetry: an inline Zenoh json5 config (with recording), or None for none.
        clock: the guest's cyclictest, for the figures a failure prints.
        x0: where the simulator starts (and `catch` puts) the plant, if not the paper's."""
        self.work = work
        self.clock = clock
        self.socket = work / "control.sock"
        self.config = work / "hil.toml"
        tele = (f"[telemetry]\nzenoh_config = '{telemetry}'\nrecord = true\n" if telemetry
                else "[telemetry]\nenabled = false\n")
        sim_toml = (ROOT / "configs/sim.toml").read_text().split("[telemetry]")[0]
        self.config.write_text(for_a_slow_guest(sim_toml, x0) + tele)
        self.sim_log, self.daemon_log = work / "sim.log", work / "daemon.log"
        self._logs = [open(self.sim_log, "w"), open(self.daemon_log, "w")]  # noqa: SIM115
        # Real-time priority, so the CLI's and the gain verifier's seconds of numpy do not
        # delay the simulated devices.
        self.sim = subprocess.Popen(
            [*as_a_device(), *rtctl("sim", "--config", str(self.config), "--slowdown",
                                    repr(SLOWDOWN), "--faults-from-stdin")],
            cwd=ROOT, stdin=subprocess.PIPE, text=True, stdout=self._logs[0],
            stderr=subprocess.STDOUT)
        self.daemon = self._start_daemon()
        self.wait(lambda s: True, START_S, "the daemon's loop to run")
        self.settle()

    def settle(self) -> None:
        """Wait out the new processes' first seconds, then clear what they tripped."""
        wait_for_steady_loop(self.status)
        if self.status()["mode"] == "FAULT":
            assert self.command("reset")["ok"], self.tail()
        self.wait(lambda s: s["mode"] == "IDLE", 60, "IDLE once the loop has settled")

    def _start_daemon(self) -> subprocess.Popen:
        return subprocess.Popen(
            rtctl("run", "--config", str(self.config), "--slowdown", repr(SLOWDOWN),
                  "--gains", str(START_GAINS), "--state-dir", str(self.work / "state"),
                  "--socket", str(self.socket)),
            cwd=ROOT, text=True, stdout=self._logs[1], stderr=subprocess.STDOUT)

    # -- talking to it ---------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        return control.call(self.socket, {"cmd": "status"}, timeout=30)

    def command(self, name: str) -> dict[str, Any]:
        return control.call(self.socket, {"cmd": name}, timeout=30)

    def cli(self, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
        return subprocess.run(rtctl(*args, "--config", str(self.config), "--socket",
                                    str(self.socket)),
                              cwd=ROOT, capture_output=True, text=True, timeout=timeout)

    def figures(self) -> str:
        """The guest's clock and load, and the loop's own count of its late cycles."""
        try:
            loop = self.status()["loop"]
        except control.ControlError as exc:
            return f"guest: {self.clock.figures()}; the daemon did not answer ({exc})"
        return (f"guest: {self.clock.figures()}; loop: {loop['cycles']} cycles, {loop['late']} "
                f"late, {loop['skipped_deadlines']} deadlines skipped (stalls over a period)")

    def put_back(self, catch: str = "catch") -> None:
        """The stick put back by `catch` (a jump of the reading, which the implausibility
        check sees), the fault reset: IDLE, in a loop that is on time again."""
        self.inject(catch)
        time.sleep(0.2 * SLOWDOWN)
        if self.status()["mode"] == "FAULT":
            end = time.monotonic() + 30 + SLOWDOWN
            while not (reply := self.command("reset"))["ok"]:  # refused while the cause lasts
                assert time.monotonic() < end, reply
                time.sleep(0.5)
            self.wait(lambda s: s["mode"] == "IDLE", 30 + SLOWDOWN, "IDLE after reset")
        # Whatever the last trip left (a stalled guest) may not be over: arm on time.
        wait_for_steady_loop(self.status, first_s=0.0)

    def inject(self, step: str) -> None:
        """A fault step into the running simulator: `FAULT[:name=value,...]`, due now."""
        assert self.sim.stdin is not None
        self.sim.stdin.write(step + "\n")
        self.sim.stdin.flush()

    def wait(self, pred: Callable[[dict[str, Any]], bool], timeout_s: float, what: str
             ) -> dict[str, Any]:
        end = time.monotonic() + timeout_s
        last: dict[str, Any] = {}
        while time.monotonic() < end:
            if self.daemon.poll() is not None:
                pytest.fail(f"rtctl run exited ({self.daemon.returncode}) waiting for {what}:"
                            f"\n{self.tail()}")
            try:
                last = self.status()
            except control.ControlError:
                last = {}
            if last.get("ok") and pred(last):
                return last
            time.sleep(1.0)
        pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}; last status "
                    f"{json.dumps(last)[:800]}\n{self.tail()}")

    def wait_plant(self, seconds: float, what: str) -> dict[str, Any]:
        """Let `seconds` of plant time pass (the loop's cycles are the clock)."""
        start = self.status()["cycle"]
        cycles = seconds * 1000.0
        return self.wait(lambda s: s["cycle"] - start >= cycles,
                         seconds * SLOWDOWN * 3 + 60, what)

    def tail(self, lines: int = 25) -> str:
        out = []
        for path in (self.daemon_log, self.sim_log):
            text = path.read_text(errors="replace").splitlines() if path.exists() else []
            out.append(f"--- {path.name} (last {lines} lines)\n" + "\n".join(text[-lines:]))
        return "\n".join(out)

    def close(self) -> None:
        for proc in (self.daemon, self.sim):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in (self.daemon, self.sim):
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for log in self._logs:
            log.close()
