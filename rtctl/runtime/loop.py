"""The fixed-rate cycle: read → update → write, on absolute deadlines (DESIGN.md §3).

t_k = t_0 + kT·S on CLOCK_MONOTONIC (S, the slowdown, is 1 on a rig; a slow VM stretches the
wall-clock period while the estimator and the supervisor keep plant time kT): sleep to
`spin_us` before the deadline, spin the rest. Then, each cycle:
- the rig (`rtctl_drivers.rig`, the frames' owner) sends SYNC (or, with the kernel's broadcast
  manager, sees it come) and reads the two TPDOs within a budget, each decoded with the time
  of the SYNC it answers;
- the update (`rtctl.runtime.update`, no I/O) turns them into a torque and a controlword:
  estimate, u = Kx, supervisor;
- the rig writes the RPDO; the cycle's record goes into the telemetry ring.
In lockstep (tests, the fast demo) the clock is kT and nothing sleeps.

Commands from the control socket and gain swaps arrive on a queue and are taken at the
cycle boundary, after the RPDO, so they never delay one.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rtctl.lockstep import LockstepSchedule
from rtctl.ring import (
    FLAG_DISCARDED,
    FLAG_DRIVE_CROSSED,
    FLAG_DRIVE_MISSING,
    FLAG_ENCODER_CROSSED,
    FLAG_ENCODER_MISSING,
    FLAG_LATE,
    FLAG_SATURATED,
    RingWriter,
)
from rtctl.runtime.commands import MODE_COMMANDS, CommandName
from rtctl.runtime.estimator import Estimator, Observer
from rtctl.runtime.excitation import Excitation
from rtctl.runtime.supervisor import Request
from rtctl.runtime.update import ActiveGains, Update
from rtctl.vocabulary import DESCRIPTIONS, Cause, Mode
from rtctl_drivers import cia402
from rtctl_drivers.device import DeviceWatch
from rtctl_drivers.rig import CanRig, CycleTiming, Reading

STATS_WINDOW = 1 << 16
# The watchdog is fed by a loop that has met this many deadlines in a row (10 ms at 1 kHz):
# a loop starved of the CPU meets one now and then, and that is no sign of health.
WATCHDOG_ON_TIME_CYCLES = 10


@dataclass
class Command:
    """A request from another thread, answered by the loop at a cycle boundary.

    A request its sender stopped waiting for is withdrawn, never carried out later: an
    `arm` that timed out must not arm the rig behind the operator's back.
    """

    name: str
    args: dict[str, Any] = field(default_factory=dict)
    done: threading.Event = field(default_factory=threading.Event)
    reply: dict[str, Any] = field(default_factory=dict)
    # "pending", then "taken" by the loop or "withdrawn" by a sender that gave up: whichever
    # comes first, under the lock.
    state: str = "pending"
    deadline_s: float = math.inf  # CLOCK_MONOTONIC; not taken after it, however late the wait
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def wait(self, timeout: float) -> dict[str, Any]:
        if not self.done.wait(timeout):
            with self._lock:
                if self.state == "pending":
                    self.state = "withdrawn"
                withdrawn = self.state == "withdrawn"  # by us, or by the loop past the deadline
            if withdrawn:
                return {"ok": False, "error": f"the loop did not answer within {timeout:g} s; "
                                              "the request was withdrawn, not carried out"}
            self.done.wait()  # the loop has it: a cycle boundary's work, it ends soon
        return self.reply

    def take(self) -> bool:
        """The loop's side: claim the command unless its sender has withdrawn it."""
        with self._lock:
            if self.state == "pending":
                self.state = "taken" if time.monotonic() < self.deadline_s else "withdrawn"
            return self.state == "taken"


class CycleStats:
    """Per-cycle timing in preallocated arrays (the last STATS_WINDOW cycles) and counters."""

    NAMES = ("wake_error_us", "sync_to_tpdo_us", "compute_us", "send_us", "react_us")

    def __init__(self) -> None:
        self.arrays = {n: np.zeros(STATS_WINDOW) for n in self.NAMES}
        self.cycles = 0
        self.late = 0
        self.drive_missing = 0
        self.encoder_missing = 0
        self.crossed = 0  # replies used in a later cycle than their SYNC's
        self.discarded = 0  # replies never used: superseded by a newer one, or duplicates
        self.skipped = 0  # deadlines lost to a stall longer than a period
        # Since the last stats_line: O(1) on the loop thread, where the watchdog's line is
        # made (a percentile over the window costs ~1.5 ms there).
        self.worst_wake_us = 0.0

    def percentiles(self) -> dict[str, dict[str, float]]:
        n = min(self.cycles, STATS_WINDOW)
        out = {}
        for name, arr in self.arrays.items():
            if n == 0:
                out[name] = {}
                continue
            a = arr[:n]
            p50, p99, p999 = np.percentile(a, [50, 99, 99.9])
            out[name] = {"p50": float(p50), "p99": float(p99), "p99.9": float(p999),
                         "max": float(a.max())}
        return out

    def summary(self, percentiles: bool = True) -> dict[str, Any]:
        """The counters, and (milliseconds of numpy over the window) the percentiles."""
        return {"cycles": self.cycles, "late": self.late, "drive_tpdo_missing": self.drive_missing,
                "encoder_tpdo_missing": self.encoder_missing, "replies_crossed": self.crossed,
                "replies_discarded": self.discarded, "skipped_deadlines": self.skipped,
                **(self.percentiles() if percentiles else {})}


class ControlLoop:
    """The 1 kHz cycle (DESIGN.md §3): SYNC, read the two TPDOs, update, write the RPDO.

    The frames are the `rig`'s (counts and per-mille decoded to m, rad and N*m there), the
    decision the `update`'s; the loop keeps the schedule, the statistics and the record.
    Times are plant time (s) except where named wall: a loop slowed `slowdown` times waits
    `wall_period` = slowdown / rate_hz s of wall time per cycle. Other threads talk to it
    only through `request` (answered at a cycle boundary) and read `stats` and `slots`.
    """

    def __init__(self, *, rig: CanRig, update: Update, ring: RingWriter, timing: CycleTiming,
                 spin_us: float = 200.0, schedule: LockstepSchedule | None = None) -> None:
        self.rig = rig
        self.update = update
        self.ring = ring
        self.timing = timing
        self.period, self.wall_period = timing.period_s, timing.wall_period_s
        self.slowdown, self.lockstep = timing.slowdown, timing.lockstep
        # Lockstep's clock, shared with a simulator in this process (its timing faults).
        self.schedule = schedule or LockstepSchedule(self.period)
        self.spin = spin_us * 1e-6
        # The update's parts, by the names the daemon, the status and the tests use.
        self.sup, self.slots = update.sup, update.slots
        self.commands: queue.SimpleQueue[Command] = queue.SimpleQueue()
        self.stats = CycleStats()
        self.k = 0
        self.t0 = 0.0
        self.watches: list[DeviceWatch] = []
        self.started = threading.Event()
        self.stopped = threading.Event()
        self.on_mode_change: Callable[[Mode, Mode, Cause], None] | None = None
        # The systemd watchdog: called every `watchdog_every` cycles while the loop meets
        # its deadlines (no overrun streak), from the loop itself, so a stuck loop is silent.
        # A ping falling due in a late cycle goes out once the loop is back on time, not a
        # whole interval later (two such misses in a row would be a kill by WatchdogSec).
        self.watchdog: Callable[[ControlLoop], None] | None = None
        self.watchdog_every = 0
        self._since_ping = 0
        self._late_streak = 0
        self._on_time_streak = 0
        self._skipped_now = False

    @property
    def gains(self) -> ActiveGains:
        return self.update.gains

    @property
    def estimator(self) -> Estimator | Observer:
        """The update's, which a gain swap may replace."""
        return self.update.estimator

    # -- clock -----------------------------------------------------------------------------
    def now(self) -> float:
        """The loop's clock: k·T (and the periods stalls took) in lockstep, CLOCK_MONOTONIC
        otherwise."""
        return self.schedule.cycle_s(self.k) if self.lockstep else time.monotonic()

    # -- running ---------------------------------------------------------------------------
    def run(self, stop: threading.Event, cycles: int | None = None,
            stop_at: int | None = None) -> None:
        """Cycle until `stop` is set or cycle `stop_at` comes (then a controlled stop), or
        `cycles` have run. `stop_at` is lockstep's end: the same cycle every run."""
        self.stopped.clear()
        self.started.set()
        self.t0 = time.monotonic() - self.k * self.wall_period
        end = None if cycles is None else self.k + cycles
        stopping_since: int | None = None
        while end is None or self.k < end:
            if (stop.is_set() or self.k == stop_at) and stopping_since is None:
                stopping_since = self.k
                self.sup.request(Request.STOP, self.slots)
            if stopping_since is not None and (
                    self.sup.mode in (Mode.IDLE, Mode.FAULT) or self.k - stopping_since > 200):
                break
            self.cycle()
        self.stopped.set()

    def cycle(self) -> None:
        k = self.k
        deadline = self.t0 + k * self.wall_period
        wake_error = self._wait(deadline)
        t_sync = time.monotonic()
        if not self.rig.bcm:
            self.rig.sync(self._plant_time(t_sync), self._due_time(k))
        r = self.rig.read(t_sync, self.timing.read_budget_s, self.lockstep)
        t_read = time.monotonic()
        torque_cmd, cw = self._update(r)
        t_update = time.monotonic()
        self.rig.write(cw, torque_cmd, heartbeat=self.timing.heartbeat_due(k))
        t_sent = time.monotonic()
        self._record(k, wake_error, t_sync, t_read, t_update, t_sent, r, torque_cmd, cw)
        self._take_commands()
        if self.watchdog is not None:
            self._since_ping += 1
            if (self._since_ping >= self.watchdog_every
                    and self._on_time_streak >= WATCHDOG_ON_TIME_CYCLES):
                self._since_ping = 0
                self.watchdog(self)
        self.k = k + 1

    def _due_time(self, k: int) -> float:
        """The plant time (s) cycle k's SYNC is due on the schedule (skipped deadlines
        counted), however late it goes out."""
        if self.lockstep:
            return self.schedule.cycle_s(k)
        return (self.t0 + k * self.wall_period) / self.slowdown

    def _plant_time(self, t_monotonic: float) -> float:
        return self.schedule.sync_s() if self.lockstep else t_monotonic / self.slowdown

    def _wait(self, deadline: float) -> float:
        """Sleep, then spin, to the deadline; returns how late we woke (s)."""
        if self.lockstep:
            missed = self.schedule.begin_cycle(self.k)
            if missed:  # the master's stall, replayed: as a stall on the clock is counted
                self.stats.skipped += missed
                self._late_streak += missed
                self._skipped_now = True
            return 0.0
        if self.rig.bcm:
            self.rig.wait_for_sync(deadline + self.wall_period)
            return time.monotonic() - deadline
        now, period = time.monotonic(), self.wall_period
        while True:
            if deadline - now > self.spin:
                time.sleep(deadline - now - self.spin)
            while (now := time.monotonic()) < deadline:
                pass
            if now - deadline <= period:
                return now - deadline
            # Held off past whole periods (mostly as the sleep ends, where a stolen CPU
            # lands): those SYNCs are lost. Not replayed back to back (the drive would see
            # a burst) nor sent periods late on their own slot (a late sample passed off
            # as on time): counted, and the next slot still ahead is waited for, so the
            # devices keep sampling on the period grid.
            missed = int((now - deadline) / period) + 1
            self.t0 += missed * period
            self.stats.skipped += missed
            self._late_streak += missed
            self._skipped_now = True  # this cycle is late, although its new deadline is not
            deadline += missed * period

    # -- update ----------------------------------------------------------------------------
    def _update(self, r: Reading) -> tuple[float, int]:
        emcy = sum(w.emcy_count for w in self.watches)
        mode_before, cause_before = self.sup.mode, self.sup.cause
        torque_Nm, cw = self.update(r, self._heartbeat_age(), emcy, self._late_streak)
        if self.sup.mode != mode_before and self.sup.cause == Cause.EMCY:
            # What the supervisor counted, the watches have the words of.
            self.sup.cause_figures = "; ".join(w.last_emcy for w in self.watches if w.last_emcy)
        if self.sup.mode != mode_before and self.on_mode_change is not None:
            self.on_mode_change(mode_before, self.sup.mode, self.sup.cause or cause_before)
        return torque_Nm, cw

    def _heartbeat_age(self) -> float:
        """Plant seconds since the quietest device's last heartbeat (or since the start)."""
        if not self.watches:
            return 0.0
        now = self.now()
        start = self.t0 if not self.lockstep else 0.0
        wall_age = max(now - (w.last_heartbeat if w.last_heartbeat is not None else start)
                       for w in self.watches)
        return wall_age if self.lockstep else wall_age / self.slowdown

    # -- record ----------------------------------------------------------------------------
    def _record(self, k: int, wake_error: float, t_sync: float, t_read: float,
                t_update: float, t_sent: float, r: Reading, torque_cmd: float, cw: int
                ) -> None:
        st = self.stats
        i = k % STATS_WINDOW
        late = self._skipped_now or (
            (t_sent - (self.t0 + k * self.wall_period)) > self.wall_period
            and not self.lockstep)
        self._skipped_now = False
        wake_us, tpdo_us = wake_error * 1e6, (r.t_last - t_sync) * 1e6
        compute_us, send_us = (t_update - t_read) * 1e6, (t_sent - t_update) * 1e6
        st.arrays["wake_error_us"][i] = wake_us
        st.worst_wake_us = max(st.worst_wake_us, wake_us)
        st.arrays["sync_to_tpdo_us"][i] = tpdo_us
        st.arrays["compute_us"][i] = compute_us
        st.arrays["send_us"][i] = send_us
        st.arrays["react_us"][i] = (t_sent - r.t_last) * 1e6
        st.cycles += 1
        flags = 0
        if not r.got_drive:
            st.drive_missing += 1
            flags |= FLAG_DRIVE_MISSING
        if not r.got_encoder:
            st.encoder_missing += 1
            flags |= FLAG_ENCODER_MISSING
        if r.drive_crossed:
            st.crossed += 1
            flags |= FLAG_DRIVE_CROSSED
        if r.encoder_crossed:
            st.crossed += 1
            flags |= FLAG_ENCODER_CROSSED
        if r.discarded:
            st.discarded += r.discarded
            flags |= FLAG_DISCARDED
        if late:
            st.late += 1
            flags |= FLAG_LATE
            self._late_streak += 1
            self._on_time_streak = 0
        else:
            self._late_streak = 0
            self._on_time_streak += 1
        s = self.slots
        if torque_cmd != s.u and self.sup.mode == Mode.RUNNING:
            flags |= FLAG_SATURATED
        x = self.estimator.x
        self.ring.write(self.now() if self.lockstep else t_sync, x[0], x[1], x[2], x[3],
                        r.cart_m, r.stick_rad, s.u, s.excitation_Nm, torque_cmd,
                        r.torque_actual_Nm, s.xPx, wake_us, tpdo_us, compute_us, send_us,
                        r.statusword, cw, int(self.sup.mode), int(self.sup.cause), flags,
                        self.gains.version)

    # -- commands --------------------------------------------------------------------------
    def _take_commands(self) -> None:
        while not self.commands.empty():
            cmd = self.commands.get_nowait()
            if not cmd.take():
                continue
            try:
                cmd.reply = self._execute(cmd)
            except Exception as exc:  # a bad request must not stop the loop
                cmd.reply = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
            cmd.done.set()

    def _execute(self, cmd: Command) -> dict[str, Any]:
        if cmd.name in MODE_COMMANDS:
            ok, message = self.sup.request(Request[cmd.name.upper()], self.slots)
            return {"ok": ok, "message" if ok else "error": message, "mode": self.sup.mode.name}
        if cmd.name == CommandName.SWAP_GAINS:
            before = self.gains
            self.update.gains = cmd.args["gains"]
            # Taken after this cycle's RPDO: the next cycle is the first with the new gains.
            reply = {"ok": True, "message": f"gains {before.id} -> {self.gains.id} from cycle "
                                            f"{self.k + 1}", "cycle": self.k + 1}
            room = cmd.args.get("excitation_allowance_Nm", 0.0)
            if (e := self.update.excitation) is not None and (why := e.hold_to(room,
                                                                              self.gains.id)):
                reply["excitation_stopped"] = why
            return reply
        if cmd.name == CommandName.START_EXCITATION:
            return self._start_excitation(cmd.args["excitation"])
        if cmd.name == CommandName.STATUS:
            return {"ok": True, **self.status()}
        return {"ok": False, "error": f"unknown command {cmd.name!r}"}

    def _start_excitation(self, e: Excitation) -> dict[str, Any]:
        mode, running = self.sup.mode, self.update.excitation
        if mode not in (Mode.ARMED, Mode.RUNNING):
            return {"ok": False, "error": f"excite: the loop is {mode.name}; arm it first (an "
                                          "excitation is added while balancing)"}
        if running is not None and running.active:
            return {"ok": False, "error": "excite: an excitation is already running "
                                          f"({running.status()['done_cycles']} of "
                                          f"{running.cycles} cycles); nothing changed"}
        self.update.excitation = e
        return {"ok": True, "message": f"excitation {e.describe()} for {e.cycles} cycles from "
                                       f"cycle {self.k + 1 + e.delay_cycles}"
                                       + (" (once RUNNING)" if mode == Mode.ARMED else "")}

    def status(self) -> dict[str, Any]:
        """The loop's side of `rtctl status`: plain values only. The percentiles of the
        timing arrays (3 ms of numpy here) are the asker's job: see `Daemon.handle`."""
        s = self.slots
        return {
            "mode": self.sup.mode.name, "cause": self.sup.cause.name,
            "cause_text": DESCRIPTIONS[self.sup.cause],
            "cause_figures": self.sup.cause_figures,
            "gains": self.gains.id, "gains_version": self.gains.version,
            "cycle": self.k, "rate_hz": 1.0 / self.period, "slowdown": self.slowdown,
            "state": {"x_c_m": s.xc, "xdot_c_mps": s.xc_dot, "theta_rad": s.theta,
                      "thetadot_radps": self.estimator.x[3]},
            "xPx": s.xPx, "tau_inv": self.gains.tau_inv, "torque_cmd_Nm": self.sup.torque_Nm,
            "statusword": f"0x{self.rig.reading.statusword:04X}",
            "drive_state": cia402.power_state(self.rig.reading.statusword),
            "saturated_cycles": self.sup.saturated_cycles,
            "left_set_events": self.sup.left_set_events,
            "excitation": self.update.excitation.status() if self.update.excitation else None,
        }

    def request(self, name: str, timeout: float = 2.0, **args: Any) -> dict[str, Any]:
        """From another thread: queue a command and wait for the loop's answer."""
        if self.stopped.is_set():
            return {"ok": False, "error": "the loop is not running"}
        return self.submit(name, timeout, **args).wait(timeout)

    def submit(self, name: str, timeout: float = 2.0, **args: Any) -> Command:
        """Queue a command, taken at the next cycle boundary (in the first cycle, if the loop
        has not started: what makes a lockstep run the same every time); `.wait` it."""
        cmd = Command(name, args, deadline_s=time.monotonic() + timeout)
        self.commands.put(cmd)
        return cmd


def stats_line(loop: ControlLoop) -> str:
    """One line for a live view or the watchdog's STATUS=: mode, state, torque, and the
    loop's figures, with the worst wake-up error since the previous line."""
    s = loop.slots
    st = loop.stats
    worst, st.worst_wake_us = st.worst_wake_us, 0.0
    return (f"t={loop.k * loop.period:7.2f} s  {loop.sup.mode.name:8s} x_c={s.xc:+.4f} m "
            f"theta={s.theta:+.4f} rad  tau={loop.sup.torque_Nm:+6.2f} N*m  "
            f"x'Px={s.xPx:5.2f}  wake max={worst:6.0f} us  late={st.late} "
            f"missing={st.drive_missing}/{st.encoder_missing} crossed={st.crossed} "
            f"discarded={st.discarded}")
