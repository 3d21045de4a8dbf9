"""The fixed-rate cycle: read → update → write, on absolute deadlines (DESIGN.md §3).

t_k = t_0 + kT·S on CLOCK_MONOTONIC (S, the slowdown, is 1 on a rig; a slow VM stretches the
wall-clock period while the estimator and the supervisor keep plant time kT): sleep to
`spin_us` before the deadline, spin the rest; SYNC goes out (or, with the kernel's
broadcast manager, comes in); the TPDOs are read within a budget, each paired with the
SYNC it answers (`rtctl.runtime.sync_pairing`) and sampled at that SYNC's time; a missing one is
held by the estimator and counted (a cycle without both commands zero torque); the
estimator, u = Kx and the supervisor run on plain floats; the RPDO goes out; the cycle's
record goes into the telemetry ring. In lockstep (tests, the fast demo) the clock is kT
and nothing sleeps.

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

import can
import numpy as np

from drivers import cia402, cia406
from drivers.canopen_ids import (
    STATE_OPERATIONAL,
    SYNC_ID,
    heartbeat_data,
    heartbeat_id,
    rpdo1_id,
    tpdo1_id,
)
from drivers.device import DeviceWatch
from drivers.units import Units
from rtctl.runtime.commands import MODE_COMMANDS, CommandName
from rtctl.runtime.estimator import Estimator
from rtctl.runtime.supervisor import DESCRIPTIONS, Cause, Mode, Request, Slots, Supervisor
from rtctl.runtime.sync_pairing import NONE, ReplyCount, SyncLog
from rtctl.telemetry.ring import (
    FLAG_DISCARDED,
    FLAG_DRIVE_CROSSED,
    FLAG_DRIVE_MISSING,
    FLAG_ENCODER_CROSSED,
    FLAG_ENCODER_MISSING,
    FLAG_LATE,
    FLAG_SATURATED,
    RingWriter,
)

LOCKSTEP_READ_TIMEOUT_S = 0.5
STATS_WINDOW = 1 << 16


@dataclass(frozen=True)
class ActiveGains:
    """What u = Kx and the capture window need, as flat float tuples for the hot path."""

    K: tuple[float, ...]
    P: tuple[float, ...]
    tau_inv: float
    version: int
    id: str

    @classmethod
    def of(cls, K: np.ndarray, P: np.ndarray, tau_inv: float, version: int, gid: str
           ) -> ActiveGains:
        return cls(tuple(float(v) for v in np.ravel(K)), tuple(float(v) for v in np.ravel(P)),
                   float(tau_inv), version, gid)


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

    Times are plant time (s) except where named wall: a loop slowed `slowdown` times waits
    `wall_period` = slowdown / rate_hz s of wall time per cycle. Torque is N*m, positions
    m and rad; `units` turns counts and per-mille into them. Other threads talk to it only
    through `request` (answered at a cycle boundary) and read `stats` and `slots`.
    """

    def __init__(self, *, bus: can.BusABC, rate_hz: float, units: Units, gains: ActiveGains,
                 estimator: Estimator, supervisor: Supervisor, ring: RingWriter,
                 drive_id: int, encoder_id: int, master_id: int, heartbeat_ms: int,
                 read_budget_fraction: float = 0.6, spin_us: float = 200.0,
                 lockstep: bool = False, sync_source: str = "loop", slowdown: float = 1.0
                 ) -> None:
        self.bus = bus
        self.period = 1.0 / rate_hz  # plant time
        self.slowdown = slowdown
        self.wall_period = self.period * slowdown
        self.units = units
        self.gains = gains
        self.estimator = estimator
        self.sup = supervisor
        self.ring = ring
        self.lockstep = lockstep
        self.sync_source = sync_source
        self.budget = read_budget_fraction * self.wall_period
        self.spin = spin_us * 1e-6
        self.drive_cob, self.encoder_cob = tpdo1_id(drive_id), tpdo1_id(encoder_id)
        self.heartbeat_every = max(1, round(heartbeat_ms / 1000 / self.period))
        self.commands: queue.SimpleQueue[Command] = queue.SimpleQueue()
        self.stats = CycleStats()
        self.slots = Slots()
        self.k = 0
        self.t0 = 0.0
        self.watches: list[DeviceWatch] = []
        self.started = threading.Event()
        self.stopped = threading.Event()
        self.on_mode_change: Callable[[Mode, Mode, Cause], None] | None = None
        # The systemd watchdog: called every `watchdog_every` cycles while the loop meets
        # its deadlines (no overrun streak), from the loop itself, so a stuck loop is silent.
        self.watchdog: Callable[[ControlLoop], None] | None = None
        self.watchdog_every = 0
        # Frames built once and reused: only their bytes change.
        self._sync = can.Message(arbitration_id=SYNC_ID, data=b"", is_extended_id=False)
        self._rpdo = can.Message(arbitration_id=rpdo1_id(drive_id), data=bytearray(4),
                                 is_extended_id=False)
        self._heartbeat = can.Message(arbitration_id=heartbeat_id(master_id),
                                      data=heartbeat_data(STATE_OPERATIONAL),
                                      is_extended_id=False)
        # A reply is late, not lost, for as long as the supervisor does not call its device
        # stale.
        stale = supervisor.p.stale_cycles
        self.syncs = SyncLog(max(32, 2 * stale))
        self._drive_count = ReplyCount(self.syncs, stale)
        self._encoder_count = ReplyCount(self.syncs, stale)
        self._sync_pending = False  # bcm: a SYNC came during the last read; its cycle is due
        self._crossed_flags = self._discarded_now = 0
        self._last_cart_counts: int | None = None
        self._last_stick_counts: int | None = None
        self._primed = False  # both devices have answered at least once
        self._cart_t = self._stick_t = 0.0
        self._xc = self._th = 0.0
        self._statusword = 0
        self._torque_actual = 0.0
        self._late_streak = 0
        self._skipped_now = False

    # -- clock -----------------------------------------------------------------------------
    def now(self) -> float:
        """The loop's clock: k·T in lockstep, CLOCK_MONOTONIC otherwise."""
        return self.k * self.period if self.lockstep else time.monotonic()

    # -- running ---------------------------------------------------------------------------
    def run(self, stop: threading.Event, cycles: int | None = None) -> None:
        """Cycle until `stop` is set (then a controlled stop) or `cycles` have run."""
        self.stopped.clear()
        self.started.set()
        self.t0 = time.monotonic() - self.k * self.wall_period
        end = None if cycles is None else self.k + cycles
        stopping_since: int | None = None
        while end is None or self.k < end:
            if stop.is_set() and stopping_since is None:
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
        if self.sync_source == "loop":
            # Frames carry wall-clock stamps (python-can: time.time(); SocketCAN: the
            # kernel's receive time), and replies are paired with SYNCs by them.
            self.syncs.sent(time.time(), self._plant_time(t_sync))
            self.bus.send(self._sync)
        got_drive, got_encoder, t_last = self._read(t_sync)
        t_read = time.monotonic()
        torque_cmd, cw = self._update(got_drive, got_encoder)
        t_update = time.monotonic()
        self._write(cw, torque_cmd, k)
        t_sent = time.monotonic()
        self._record(k, wake_error, t_sync, t_last, t_read, t_update, t_sent, got_drive,
                     got_encoder, torque_cmd, cw)
        self._take_commands()
        if self.watchdog is not None and k % self.watchdog_every == 0 and not self._late_streak:
            self.watchdog(self)
        self.k = k + 1

    def _plant_time(self, t_monotonic: float) -> float:
        return self.k * self.period if self.lockstep else t_monotonic / self.slowdown

    def _wait(self, deadline: float) -> float:
        """Sleep, then spin, to the deadline; returns how late we woke (s)."""
        if self.lockstep:
            return 0.0
        if self.sync_source == "bcm":
            return self._wait_for_sync(deadline)
        now, period = time.monotonic(), self.wall_period
        if now - deadline > period:
            # Stalled past whole periods: those SYNCs are lost. Do not replay them back to
            # back (the drive would see a burst); count them, and go on from the next one.
            missed = int((now - deadline) / period)
            self.t0 += missed * period
            self.stats.skipped += missed
            self._late_streak += missed
            self._skipped_now = True  # this cycle is late, although its new deadline is not
            deadline += missed * period
        if deadline - now > self.spin:
            time.sleep(deadline - now - self.spin)
        while (now := time.monotonic()) < deadline:
            pass
        return now - deadline

    def _wait_for_sync(self, deadline: float) -> float:
        """With the kernel broadcast manager producing SYNC, the cycle starts when it comes."""
        if self._sync_pending:
            self._sync_pending = False
            return time.monotonic() - deadline
        limit = deadline + self.wall_period
        while (left := limit - time.monotonic()) > 0:
            msg = self.bus.recv(timeout=left)
            if msg is not None and msg.arbitration_id == SYNC_ID:
                self._log_sync(msg)
                return time.monotonic() - deadline
        return time.monotonic() - deadline

    def _log_sync(self, msg: can.Message) -> None:
        self.syncs.sent(msg.timestamp, self._plant_time(time.monotonic()))

    # -- read ------------------------------------------------------------------------------
    def _read(self, t_sync: float) -> tuple[bool, bool, float]:
        """Read the TPDOs until both answer this cycle's SYNC or the budget is spent; each
        device's newest reply is used, sampled at the time of the SYNC it answers."""
        n = self.syncs.newest
        drive = encoder = NONE  # the SYNC each device's newest reply in hand answers
        drive_data = encoder_data = b""
        discarded = 0
        t_last = t_sync
        limit = t_sync + (LOCKSTEP_READ_TIMEOUT_S if self.lockstep else self.budget)
        bus = self.bus
        while drive < n or encoder < n:
            left = limit - time.monotonic()
            if left <= 0:
                break
            msg = bus.recv(timeout=left)
            if msg is None:
                break
            cob = msg.arbitration_id
            if cob == self.drive_cob and len(msg.data) == cia402.TPDO.size:
                j = self._drive_count.answers(msg.timestamp)
                discarded += j == NONE or drive != NONE
                if j != NONE:
                    drive, drive_data = j, msg.data
            elif cob == self.encoder_cob and len(msg.data) == cia406.TPDO.size:
                j = self._encoder_count.answers(msg.timestamp)
                discarded += j == NONE or encoder != NONE
                if j != NONE:
                    encoder, encoder_data = j, msg.data
            elif cob == SYNC_ID and self.sync_source == "bcm":
                self._log_sync(msg)  # the next cycle's SYNC, already here: that cycle is due
                self._sync_pending = True
                continue
            else:
                continue
            t_last = time.monotonic()
        if self.lockstep:  # the simulator answers at once here: what is not in is lost
            if drive < n:
                self._drive_count.lost(n)
            if encoder < n:
                self._encoder_count.lost(n)
        self._discarded_now = discarded
        self._crossed_flags = 0
        if drive != NONE:
            sw, pos, torque = cia402.TPDO.unpack_from(drive_data)
            self._statusword = sw
            self._torque_actual = self.units.torque_Nm(torque)
            self._cart(pos, self.syncs.plant_time(drive))
            if drive < n:
                self._crossed_flags |= FLAG_DRIVE_CROSSED
        if encoder != NONE:
            self._stick(cia406.TPDO.unpack_from(encoder_data)[0], self.syncs.plant_time(encoder))
            if encoder < n:
                self._crossed_flags |= FLAG_ENCODER_CROSSED
        return drive != NONE, encoder != NONE, t_last

    # Two SYNCs can come close together after a late cycle: one count over 20 µs would
    # look like 30 rad/s. The implausibility check sees the motion beyond this many counts,
    # over at least one period.
    QUANTIZATION_ALLOWANCE_COUNTS = 2

    def _cart(self, counts: int, t: float) -> None:
        xc = self.units.cart_m(counts)
        if self._last_cart_counts is not None and t > self._cart_t:
            beyond = abs(counts - self._last_cart_counts) - self.QUANTIZATION_ALLOWANCE_COUNTS
            self.slots.cart_speed_mps = max(0, beyond) * self.units.cart_m_per_count / max(
                t - self._cart_t, self.period)
        self._last_cart_counts, self._cart_t, self._xc = counts, t, xc

    def _stick(self, counts: int, t: float) -> None:
        th = self.units.stick_rad(counts)
        if self._last_stick_counts is not None and t > self._stick_t:
            moved = round(abs(th - self._th) / self.units.stick_rad_per_count)
            beyond = moved - self.QUANTIZATION_ALLOWANCE_COUNTS
            self.slots.stick_rate_radps = max(0, beyond) * self.units.stick_rad_per_count / max(
                t - self._stick_t, self.period)
        self._last_stick_counts, self._stick_t, self._th = counts, t, th

    # -- update ----------------------------------------------------------------------------
    def _update(self, got_drive: bool, got_encoder: bool) -> tuple[float, int]:
        s = self.slots
        s.drive_missing = 0 if got_drive else s.drive_missing + 1
        s.encoder_missing = 0 if got_encoder else s.encoder_missing + 1
        if not got_drive:
            s.cart_speed_mps = 0.0
        if not got_encoder:
            s.stick_rate_radps = 0.0
        # A missing reading is held by the estimator. Until both devices have answered
        # once there is nothing to hold: it starts afresh then.
        if not self._primed:
            self.estimator.reset()
            self._primed = self._last_cart_counts is not None and \
                self._last_stick_counts is not None
        x = self.estimator.update(self._xc if got_drive else None,
                                  self._th if got_encoder else None, self._cart_t, self._stick_t)
        g = self.gains
        K, P = g.K, g.P
        u = K[0] * x[0] + K[1] * x[1] + K[2] * x[2] + K[3] * x[3]
        if not (got_drive and got_encoder):
            # No whole fresh state, no torque: a half state or a held torque does worse
            # (DESIGN.md §3 has the runs); past stale_cycles the supervisor stops the drive.
            u = 0.0
        xPx = 0.0
        for i in range(4):
            xi = x[i]
            row = 4 * i
            xPx += xi * (P[row] * x[0] + P[row + 1] * x[1] + P[row + 2] * x[2]
                         + P[row + 3] * x[3])
        s.xc, s.xc_dot, s.theta, s.xPx, s.u = x[0], x[1], x[2], xPx, u
        s.statusword = self._statusword
        s.heartbeat_age_s = self._heartbeat_age()
        s.emcy_count = sum(w.emcy_count for w in self.watches)
        s.late_streak = self._late_streak
        mode_before, cause_before = self.sup.mode, self.sup.cause
        self.sup.update(s)
        if self.sup.mode != mode_before and self.on_mode_change is not None:
            self.on_mode_change(mode_before, self.sup.mode, self.sup.cause or cause_before)
        cw = cia402.controlword_toward(self._statusword, self.sup.target)
        return self.sup.torque_Nm, cw

    def _heartbeat_age(self) -> float:
        """Plant seconds since the quietest device's last heartbeat (or since the start)."""
        if not self.watches:
            return 0.0
        now = self.now()
        start = self.t0 if not self.lockstep else 0.0
        wall_age = max(now - (w.last_heartbeat if w.last_heartbeat is not None else start)
                       for w in self.watches)
        return wall_age if self.lockstep else wall_age / self.slowdown

    # -- write -----------------------------------------------------------------------------
    def _write(self, cw: int, torque_Nm: float, k: int) -> None:
        cia402.RPDO.pack_into(self._rpdo.data, 0, cw, self.units.torque_per_mille(torque_Nm))
        self.bus.send(self._rpdo)
        if k % self.heartbeat_every == 0:
            self.bus.send(self._heartbeat)

    # -- record ----------------------------------------------------------------------------
    def _record(self, k: int, wake_error: float, t_sync: float, t_last: float, t_read: float,
                t_update: float, t_sent: float, got_drive: bool, got_encoder: bool,
                torque_cmd: float, cw: int) -> None:
        st = self.stats
        i = k % STATS_WINDOW
        late = self._skipped_now or (
            (t_sent - (self.t0 + k * self.wall_period)) > self.wall_period
            and not self.lockstep)
        self._skipped_now = False
        wake_us, tpdo_us = wake_error * 1e6, (t_last - t_sync) * 1e6
        compute_us, send_us = (t_update - t_read) * 1e6, (t_sent - t_update) * 1e6
        st.arrays["wake_error_us"][i] = wake_us
        st.worst_wake_us = max(st.worst_wake_us, wake_us)
        st.arrays["sync_to_tpdo_us"][i] = tpdo_us
        st.arrays["compute_us"][i] = compute_us
        st.arrays["send_us"][i] = send_us
        st.arrays["react_us"][i] = (t_sent - t_last) * 1e6
        st.cycles += 1
        flags = 0
        if not got_drive:
            st.drive_missing += 1
            flags |= FLAG_DRIVE_MISSING
        if not got_encoder:
            st.encoder_missing += 1
            flags |= FLAG_ENCODER_MISSING
        if self._crossed_flags:
            flags |= self._crossed_flags
            st.crossed += (self._crossed_flags & FLAG_DRIVE_CROSSED != 0) + (
                self._crossed_flags & FLAG_ENCODER_CROSSED != 0)
        if self._discarded_now:
            st.discarded += self._discarded_now
            flags |= FLAG_DISCARDED
        if late:
            st.late += 1
            flags |= FLAG_LATE
            self._late_streak += 1
        else:
            self._late_streak = 0
        s = self.slots
        if torque_cmd != s.u and self.sup.mode == Mode.RUNNING:
            flags |= FLAG_SATURATED
        x = self.estimator.x
        self.ring.write(self.now() if self.lockstep else t_sync, x[0], x[1], x[2], x[3], s.u,
                        torque_cmd, self._torque_actual, s.xPx, wake_us, tpdo_us,
                        compute_us, send_us, self._statusword, cw, int(self.sup.mode),
                        int(self.sup.cause), flags, self.gains.version)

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
            self.gains = cmd.args["gains"]
            # Taken after this cycle's RPDO: the next cycle is the first with the new gains.
            return {"ok": True, "message": f"gains {before.id} -> {self.gains.id} from cycle "
                                           f"{self.k + 1}", "cycle": self.k + 1}
        if cmd.name == CommandName.STATUS:
            return {"ok": True, **self.status()}
        return {"ok": False, "error": f"unknown command {cmd.name!r}"}

    def status(self) -> dict[str, Any]:
        """The loop's side of `rtctl status`: plain values only. The percentiles of the
        timing arrays (3 ms of numpy here) are the asker's job: see `Daemon.handle`."""
        s = self.slots
        return {
            "mode": self.sup.mode.name, "cause": self.sup.cause.name,
            "cause_text": DESCRIPTIONS[self.sup.cause],
            "gains": self.gains.id, "gains_version": self.gains.version,
            "cycle": self.k, "rate_hz": 1.0 / self.period, "slowdown": self.slowdown,
            "state": {"x_c_m": s.xc, "xdot_c_mps": s.xc_dot, "theta_rad": s.theta,
                      "thetadot_radps": self.estimator.x[3]},
            "xPx": s.xPx, "tau_inv": self.gains.tau_inv, "torque_cmd_Nm": self.sup.torque_Nm,
            "statusword": f"0x{self._statusword:04X}",
            "drive_state": cia402.power_state(self._statusword),
            "saturated_cycles": self.sup.saturated_cycles,
            "left_set_events": self.sup.left_set_events,
        }

    def request(self, name: str, timeout: float = 2.0, **args: Any) -> dict[str, Any]:
        """From another thread: queue a command and wait for the loop's answer."""
        if self.stopped.is_set():
            return {"ok": False, "error": "the loop is not running"}
        cmd = Command(name, args, deadline_s=time.monotonic() + timeout)
        self.commands.put(cmd)
        return cmd.wait(timeout)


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
