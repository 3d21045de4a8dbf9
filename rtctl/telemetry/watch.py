"""`rtctl watch`: the fleet over Zenoh, from any machine that reaches the router.

Rigs are found by their liveliness tokens (`rtctl/<rig>`), so a rig shows up when its
telemetry starts and is marked gone when it stops, without polling. Zenoh's threads feed a
`Fleet`; the main thread draws it: in a terminal one row per rig redrawn in place, in a pipe
a row per rig whose status changed, each second. Events, joins and leaves are lines above.

Whatever reaches it is bounded, as any Zenoh client may publish under rtctl/: at most
`max_rigs` rows (a newcomer takes the row of the rig gone longest, else it is ignored and
counted), a row gone for `forget_after_s` is forgotten, and at most MAX_PENDING_LINES lines
wait for one drawing.
"""

from __future__ import annotations

import shutil
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from rtctl.errors import ExitStatus
from rtctl.telemetry import keyspace, schema

TTY_PERIOD_S = 0.5
PIPE_PERIOD_S = 1.0
MAX_RIGS = 64
FORGET_AFTER_S = 600.0
MAX_PENDING_LINES = 1000
NUMBER = (int, float)
STATUS_FIELDS: dict[str, Any] = {
    "mode": str, "cause": str, "x_c_m": NUMBER, "theta_rad": NUMBER, "torque_cmd_Nm": NUMBER,
    "xPx": NUMBER, "wake_error_p50_us": NUMBER, "wake_error_p99_us": NUMBER, "cycles": int,
    "dropped_records": int}
EVENT_FIELDS: dict[str, Any] = {"t_s": NUMBER, "kind": str, "text": str}


@dataclass
class RigRow:
    status: dict | None = None
    up: bool = True
    since: float = field(default_factory=time.monotonic)  # of the last join or leave
    changed: bool = True
    # Its join said, from its liveliness token or from its first status, whichever came
    # first (a client's liveliness history can miss a token declared before it connected).
    heard: bool = False


def printable(text: str) -> str:
    return "".join(c if c.isprintable() else "?" for c in text)


def row_text(name: str, r: RigRow) -> str:
    if not r.up:
        return f"{name:12s} GONE      (left {time.monotonic() - r.since:.0f} s ago)"
    s = r.status
    if s is None:
        return f"{name:12s} UP        (no status yet)"
    cause = f" {s['cause']}" if s["cause"] != "NONE" else ""
    return (f"{name:12s} {s['mode']:8s}{cause}  x_c {s['x_c_m']:+.4f} m  theta "
            f"{s['theta_rad']:+.4f} rad  tau {s['torque_cmd_Nm']:+6.2f} N*m  x'Px "
            f"{s['xPx']:6.3f}  wake p50/p99 {s['wake_error_p50_us']:.0f}/"
            f"{s['wake_error_p99_us']:.0f} us  cycles {s['cycles']} dropped "
            f"{s['dropped_records']}")


class Fleet:
    """What the watcher knows of the rigs; written from Zenoh's threads, drawn from one."""

    def __init__(self, only: set[str] | None, max_rigs: int = MAX_RIGS,
                 forget_after_s: float = FORGET_AFTER_S) -> None:
        self.only = only
        self.max_rigs, self.forget_after_s = max_rigs, forget_after_s
        self.rows: dict[str, RigRow] = {}
        self.pending: list[str] = []  # event and join/leave lines not yet printed
        self.statuses = 0
        self.ignored = 0  # messages and tokens of rigs that found no row
        self._ignored_said = 0
        self._dropped_lines = 0
        self._lock = threading.Lock()
        self._drawn = 0  # rows of the last in-place drawing
        self._refused: set[tuple[str, str]] = set()  # at most 2 x max_rigs

    def _follows(self, name: str) -> bool:
        return self.only is None or name in self.only

    def _say(self, line: str) -> None:
        """A line for the next drawing (the lock held); beyond MAX_PENDING_LINES, counted."""
        if len(self.pending) < MAX_PENDING_LINES:
            self.pending.append(line)
        else:
            self._dropped_lines += 1

    def _has_room(self, name: str) -> bool:
        """`name` has a row, or can have one (the lock held): a free one, or the row of the
        rig gone longest, which is forgotten for it. Else the message is counted ignored."""
        if name in self.rows or len(self.rows) < self.max_rigs:
            return True
        gone = [(r.since, n) for n, r in self.rows.items() if not r.up]
        if not gone:
            self.ignored += 1
            return False
        _, oldest = min(gone)
        del self.rows[oldest]
        self._say(f"rig {oldest} forgotten (gone longest) to make room for {name}: "
                  f"--max-rigs {self.max_rigs}")
        return True

    def liveliness(self, sample) -> None:
        import zenoh

        name = printable(keyspace.rig_of(sample.key_expr))
        if not self._follows(name):
            return
        up = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            if (not up and name not in self.rows) or not self._has_room(name):
                return  # a rig without a row leaving: nothing to show, nothing to make room
            row = self.rows.setdefault(name, RigRow(up=not up))
            if row.up != up or not row.heard:
                row.up, row.since, row.changed, row.heard = up, time.monotonic(), True, True
                self._say(f"rig {name} {'is up' if up else 'left'}")

    def status(self, sample) -> None:
        name = printable(keyspace.rig_of(sample.key_expr))
        if not self._follows(name):
            return
        s = self._message(name, "status", sample, STATUS_FIELDS)
        if s is None:
            return
        with self._lock:
            if not self._has_room(name):
                return
            row = self.rows.setdefault(name, RigRow())
            row.status, row.changed = s, True
            self.statuses += 1
            if not row.heard:  # its status came first: that it is up is news all the same
                row.up, row.since, row.heard = True, time.monotonic(), True
                self._say(f"rig {name} is up")

    def event(self, sample) -> None:
        name = printable(keyspace.rig_of(sample.key_expr))
        if not self._follows(name):
            return
        e = self._message(name, "event", sample, EVENT_FIELDS)
        if e is not None:
            with self._lock:  # a line, not a row: bounded as lines are
                self._say(f"{name}: event {schema.when(e)} {e['kind']}: {e['text']}")

    def _message(self, name: str, what: str, sample, fields: dict[str, Any]) -> dict | None:
        """The message, if it is one of rtctl's; else None, and a line (once per rig and
        kind): whatever another Zenoh client puts under rtctl/ must not stop the view."""
        try:
            msg = keyspace.decode(sample)
            wrong = [k for k, t in fields.items() if not isinstance(msg.get(k), t)
                     or isinstance(msg.get(k), bool)] if isinstance(msg, dict) else ["{...}"]
        except (ValueError, RecursionError) as exc:  # not UTF-8 JSON, or nested past Python
            wrong = [f"not JSON ({type(exc).__name__})"]
        if not wrong:  # strings printable: no escape sequences from another client
            return {k: printable(v) if isinstance(v, str) else v for k, v in msg.items()}
        with self._lock:
            if (name, what) in self._refused:
                pass
            elif len(self._refused) < 2 * self.max_rigs:
                self._refused.add((name, what))
                self._say(f"{name}: ignoring {what} messages that are not rtctl's (said once): "
                          f"{', '.join(wrong)} missing or wrong")
            else:
                self.ignored += 1
        return None

    def note(self, line: str) -> None:
        with self._lock:
            self._say(line)

    def _forget_gone(self, now: float) -> None:
        """Rows gone for forget_after_s, forgotten (the lock held)."""
        for name in [n for n, r in self.rows.items()
                     if not r.up and now - r.since > self.forget_after_s]:
            del self.rows[name]
            self._say(f"rig {name} forgotten: gone over {self.forget_after_s:g} s")

    def draw(self, tty: bool) -> str:
        """What to write now: new lines, then the rows (all of them redrawn over the last
        drawing in a terminal; in a pipe, the ones that changed)."""
        with self._lock:
            self._forget_gone(time.monotonic())
            if self._dropped_lines:
                self.pending.append(f"({self._dropped_lines} lines not shown: more than "
                                    f"{MAX_PENDING_LINES} since the last drawing)")
                self._dropped_lines = 0
            if self.ignored != self._ignored_said:
                self.pending.append(f"ignored so far: {self.ignored} messages of rigs beyond "
                                    f"--max-rigs {self.max_rigs} (no row free: none gone)")
                self._ignored_said = self.ignored
            lines, self.pending = self.pending, []
            names = sorted(self.rows)
            shown = [n for n in names if tty or self.rows[n].changed]
            rows = [row_text(n, self.rows[n]) for n in shown]
            for n in names:
                self.rows[n].changed = False
        if not tty:
            return "".join(line + "\n" for line in [*lines, *rows])
        width = shutil.get_terminal_size().columns
        rows = [row[:width - 1] for row in rows]
        # Up to the first row drawn last time, clear to the end, write anew.
        erase = f"\x1b[{self._drawn}F\x1b[J" if self._drawn else ""
        self._drawn = len(rows)
        return erase + "".join(line + "\n" for line in [*lines, *rows])


def watch(rigs: list[str] | None, connect: str, seconds: float | None = None,
          max_rigs: int = MAX_RIGS, forget_after_s: float = FORGET_AFTER_S,
          login: tuple[str, str] | None = None, root_ca: str | None = None) -> int:
    import zenoh

    try:
        zenoh.Config.from_json5(keyspace.client_config(connect, login, root_ca))
    except zenoh.ZError as exc:
        print(f"rtctl watch: --connect {connect!r}: {keyspace.reason(exc)}", file=sys.stderr)
        return ExitStatus.BAD_INPUT
    fleet = Fleet(set(rigs) if rigs else None, max_rigs, forget_after_s)
    what = ", ".join(f"rtctl/{r}" for r in rigs) if rigs else "every rig"
    tty = sys.stdout.isatty()
    period = TTY_PERIOD_S if tty else PIPE_PERIOD_S
    end = None if seconds is None else time.monotonic() + seconds
    session, declared, waiting_said, router_up = None, [], False, True
    try:
        while end is None or time.monotonic() < end:
            if session is None:
                try:
                    session = zenoh.open(zenoh.Config.from_json5(
                        keyspace.client_config(connect, login, root_ca)))
                except zenoh.ZError as exc:
                    if not waiting_said:
                        print(f"waiting for the Zenoh router at {connect} (`rtctl router`; "
                              "one started with --credentials also refuses a wrong or missing "
                              f"--user login): {keyspace.reason(exc)}", flush=True)
                        waiting_said = True
                    time.sleep(keyspace.RETRY_S)
                    continue
                declared = [
                    session.liveliness().declare_subscriber(keyspace.RIGS, fleet.liveliness,
                                                            history=True),
                    session.declare_subscriber(f"{keyspace.RIGS}/status", fleet.status),
                    session.declare_subscriber(f"{keyspace.RIGS}/events", fleet.event)]
                print(f"watching {what} via {connect} (Ctrl-C to stop)", flush=True)
            # Reached: its router (or, with --connect to a rig's peer, that peer) is linked.
            reached = bool(list(session.info.routers_zid()) or list(session.info.peers_zid()))
            if reached != router_up:
                router_up = reached
                fleet.note(f"the router at {connect} is " + (
                    "reached" if reached else "lost: rigs shown as left may be running on"))
            sys.stdout.write(fleet.draw(tty))
            sys.stdout.flush()
            time.sleep(period)
    except KeyboardInterrupt:
        pass
    finally:
        sys.stdout.write(fleet.draw(tty))  # what came since the last drawing
        sys.stdout.flush()
        for d in declared:
            d.undeclare()
        if session is not None:
            session.close()
    if fleet.statuses == 0:
        print(f"rtctl watch: no status from {what} via {connect}", file=sys.stderr)
        return ExitStatus.FAILED
    return ExitStatus.OK
