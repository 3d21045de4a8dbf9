# Over 450 lines: one selector loop, its connection states, its admission, and the client.
"""The local control socket: the daemon's only command path (DESIGN.md §8).

A Unix stream socket (0660), one JSON object per line each way: `{"cmd": "status"}` →
`{"ok": true, ...}`. Who connects is the kernel's word (SO_PEERCRED), not the file mode's:
root, the daemon's user and members of the socket's group at bind are admitted, anyone else
refused; every command that acts is logged with its uid and pid. One server thread
multiplexes every connection (`selectors`, non-blocking sockets), so no client can starve
another:

- at most MAX_CONNECTIONS connections may be still sending their request; a newcomer
  evicts the oldest of them, so a new client (`stop`) is always heard;
- a request must be complete (its newline) within READ_DEADLINE_S of its connection, at
  most MAX_REQUEST_BYTES and nested at most MAX_DEPTH deep, checked on the raw bytes
  before the JSON parser sees them;
- each complete request is answered from its own thread (at most MAX_IN_FLIGHT at once,
  `stop` exempt), so a slow command (a gain install) never holds up another;
- a request carries its sender's deadline (`"deadline_s"`: this host's CLOCK_MONOTONIC) and
  is refused, never carried out, once it has passed;
- anything a request breaks is answered (`{"ok": false, "error": ...}`) and logged, and the
  server goes on. The thread stamps `heartbeat_s` at every wake-up (at least every
  SELECT_TIMEOUT_S): the daemon pings the systemd watchdog only while it is recent.
"""

from __future__ import annotations

import contextlib
import grp
import json
import logging
import math
import os
import pwd
import queue
import selectors
import socket
import stat
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rtctl.design.gain_text import MAX_FILE_BYTES
from rtctl.errors import USER_ERRORS, ExitStatus, RtctlError, UnavailableError
from rtctl.runtime.commands import SOCKET_COMMANDS, CommandName

log = logging.getLogger("rtctl")

# A gain file of the largest size, JSON-escaped in a gains_install; parsing more holds the GIL
MAX_REQUEST_BYTES = 4 * MAX_FILE_BYTES
MAX_DEPTH = 16  # a request is an object of strings and numbers: depth 1
MAX_CONNECTIONS = 64  # still sending their request
MAX_IN_FLIGHT = 32  # requests being answered, `stop` not counted
READ_DEADLINE_S = 5.0  # connection to newline: the CLI sends its request in one write
WRITE_DEADLINE_S = 5.0  # answer ready to the client's close
DEFAULT_DEADLINE_S = 5.0  # for a request that names no deadline of its own
MAX_DEADLINE_S = 600.0  # further ahead is not this host's CLOCK_MONOTONIC
SELECT_TIMEOUT_S = 0.25
GROUPS_TTL_S = 10.0  # a user's groups as the group database has them, read again after this
# The commands that act on the rig or its gains: each is logged with who sent it.
AUDITED = frozenset({CommandName.ARM, CommandName.STOP, CommandName.RESET,
                     CommandName.GAINS_INSTALL, CommandName.GAINS_ROLLBACK, CommandName.EXCITE})
_UCRED = struct.Struct("3i")  # struct ucred (socket(7)): pid, uid, gid
REPLY_GRACE_S = 0.5  # the client waits this long past its deadline for the answer to travel

# Bracket depth steps as int8 (+1 opens, -1 closes); every other byte is deleted.
_STEPS = bytes.maketrans(b"[{]}", b"\x01\x01\xff\xff")
_NOT_BRACKETS = bytes(b for b in range(256) if b not in b"[]{}")


class ControlError(RtctlError):
    """The daemon could not be reached or did not answer properly."""

    exit_status = ExitStatus.NO_DAEMON


Handler = Callable[[dict[str, Any]], dict[str, Any]]


@dataclass(frozen=True)
class Peer:
    """A client as the kernel saw it connect (SO_PEERCRED), whatever it says of itself."""

    pid: int
    uid: int
    gid: int

    @classmethod
    def of(cls, sock: socket.socket) -> Peer:
        return cls(*_UCRED.unpack(sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED,
                                                  _UCRED.size)))


def group_name(gid: int) -> str:
    try:
        return grp.getgrgid(gid).gr_name
    except KeyError:
        return str(gid)


class Admission:
    """Who may use the socket: root, the daemon's own user, and the members of the socket's
    group as it was at bind (a chmod or chgrp of the file since admits nobody new)."""

    def __init__(self, gid: int) -> None:
        self.gid = gid
        self.uid = os.geteuid()
        self._groups: dict[tuple[int, int], tuple[float, frozenset[int]]] = {}

    def refusal(self, peer: Peer, now_s: float) -> str | None:
        """None if `peer` is admitted, else the error it is answered with."""
        if peer.uid in (0, self.uid) or self.gid in self._groups_of(peer, now_s):
            return None
        return (f"refused: uid {peer.uid} (pid {peer.pid}) is not in the control socket's "
                f"group {group_name(self.gid)} (gid {self.gid}); nothing carried out")

    def _groups_of(self, peer: Peer, now_s: float) -> frozenset[int]:
        key = (peer.uid, peer.gid)
        cached = self._groups.get(key)
        if cached is None or now_s - cached[0] > GROUPS_TTL_S:
            try:
                groups = frozenset(os.getgrouplist(pwd.getpwuid(peer.uid).pw_name, peer.gid))
            except KeyError:  # a uid without a name: its primary group only
                groups = frozenset({peer.gid})
            cached = self._groups[key] = (now_s, groups)
        return cached[1]


def nesting_depth(data: bytes) -> int:
    """The deepest bracket nesting of a JSON text, brackets inside strings not counted."""
    import numpy as np  # the server's (the daemon has it loaded); `rtctl status` never waits for it
    # Escapes gone (backslash pairs first, as a parser reads them), every quote is a real one.
    plain = data.replace(b"\\\\", b"").replace(b'\\"', b"")
    outside = b"".join(plain.split(b'"')[::2])  # the even pieces lie outside strings
    steps = np.frombuffer(outside.translate(_STEPS, delete=_NOT_BRACKETS), dtype=np.int8)
    return int(steps.cumsum(dtype=np.int64).max(initial=0))


def parse_request(data: bytes, now_s: float) -> dict[str, Any]:
    """One request line → a dict with "cmd" and an absolute "deadline_s"; ControlError if bad."""
    if len(data) > MAX_REQUEST_BYTES:
        raise ControlError(f"request larger than {MAX_REQUEST_BYTES} bytes")
    depth = nesting_depth(data)
    if depth > MAX_DEPTH:
        raise ControlError(f"request nested {depth} deep; at most {MAX_DEPTH} is accepted")
    try:
        request = json.loads(data.decode("utf-8"))
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, UnicodeDecodeError, digits
        raise ControlError(f"request is not one JSON object per line: {exc}") from None
    if not isinstance(request, dict) or request.get("cmd") not in SOCKET_COMMANDS:
        raise ControlError(f"request needs \"cmd\" in {[str(c) for c in SOCKET_COMMANDS]}")
    if not isinstance(request.get("percentiles", False), bool):
        raise ControlError("\"percentiles\" must be true or false (status: the loop's timing "
                           "percentiles too)")
    deadline = request.get("deadline_s")
    if deadline is None:
        deadline = now_s + DEFAULT_DEADLINE_S
    elif isinstance(deadline, bool) or not isinstance(deadline, int | float) or \
            not math.isfinite(deadline):
        raise ControlError("\"deadline_s\" must be a finite number: CLOCK_MONOTONIC seconds")
    elif deadline <= now_s:
        raise ControlError(f"{request['cmd']}: its deadline passed {now_s - deadline:.3f} s "
                           "before the request was read; not carried out")
    elif deadline > now_s + MAX_DEADLINE_S:
        raise ControlError(f"\"deadline_s\" {deadline:.3f} is more than {MAX_DEADLINE_S:g} s "
                           f"after this host's CLOCK_MONOTONIC ({now_s:.3f} s)")
    return {**request, "deadline_s": float(deadline)}


@dataclass(eq=False)
class _Conn:
    sock: socket.socket
    opened_s: float
    peer: Peer
    refused: bool = False  # answered at accept, never read
    inbox: bytearray = field(default_factory=bytearray)
    outbox: bytes = b""
    # "reading", "answering" (a thread has it), "writing", then "draining": the answer is
    # out, and what the client still sends is read and dropped until it closes (closing
    # on unread bytes would reset the connection before the client read the answer).
    state: str = "reading"


class ControlServer:
    def __init__(self, path: str | Path, handler: Handler) -> None:
        self.path = Path(path)
        self.handler = handler
        self.heartbeat_s = time.monotonic()
        self._sock: socket.socket | None = None
        self._inode: int | None = None
        self.admission: Admission | None = None
        self._thread: threading.Thread | None = None
        self._closing = threading.Event()
        self._conns: dict[int, _Conn] = {}  # by fd, oldest first
        self._in_flight = 0
        self._answers: queue.SimpleQueue[tuple[_Conn, dict[str, Any], bool]] = \
            queue.SimpleQueue()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)

    def start(self) -> ControlServer:
        return self.bind().serve()

    def bind(self) -> ControlServer:
        """Take the socket path (refused, nothing deleted, if it is not a stale socket)."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UnavailableError(f"control socket {self.path}: cannot create its directory: "
                               f"{exc.strerror}") from None
        try:
            mode = self.path.lstat().st_mode
        except FileNotFoundError:
            mode = None
        if mode is not None:
            if not stat.S_ISSOCK(mode):
                raise UnavailableError(f"control socket {self.path} exists and is not a socket: "
                                   "refusing to replace it; remove it or pass another --socket")
            self._refuse_if_in_use()
            self.path.unlink()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.bind(str(self.path))
        except OSError as exc:
            sock.close()
            raise UnavailableError(f"control socket {self.path}: cannot bind: {exc.strerror}"
                               ) from None
        os.chmod(self.path, 0o660)
        st = self.path.lstat()
        self._inode, self.admission = st.st_ino, Admission(st.st_gid)
        sock.listen(socket.SOMAXCONN)  # a flood waits in the kernel, not at the client
        sock.setblocking(False)
        self._sock = sock
        return self

    def serve(self) -> ControlServer:
        """Answer requests from now on (in the server thread)."""
        self._thread = threading.Thread(target=self._serve, name="rtctl-control", daemon=True)
        self._thread.start()
        return self

    def alive(self, max_age_s: float) -> bool:
        """The server thread runs and woke up within `max_age_s`."""
        return (self._thread is not None and self._thread.is_alive()
                and time.monotonic() - self.heartbeat_s <= max_age_s)

    def _refuse_if_in_use(self) -> None:
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.connect(str(self.path))
        except OSError:
            return  # a stale socket from a daemon that died
        finally:
            probe.close()
        raise UnavailableError(f"control socket {self.path} is in use: is another rtctl running?")

    def stop(self) -> None:
        self._closing.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._sock is not None:
            self._sock.close()
        with contextlib.suppress(OSError):
            if self._inode is not None and self.path.lstat().st_ino == self._inode:
                self.path.unlink()  # ours still: a socket put there since is not
        self._wake_r.close()
        self._wake_w.close()

    def _wake(self) -> None:
        with contextlib.suppress(OSError):  # full: a wake-up is pending anyway
            self._wake_w.send(b"\0")

    # -- the server thread -----------------------------------------------------------------
    def _serve(self) -> None:
        try:
            self._select_loop()
        except Exception as exc:  # dead: the watchdog's pings stop, and systemd restarts us
            log.critical("event=control_dead error=%s: %s", type(exc).__name__, exc)

    def _select_loop(self) -> None:
        assert self._sock is not None
        with selectors.DefaultSelector() as sel:
            sel.register(self._sock, selectors.EVENT_READ)
            sel.register(self._wake_r, selectors.EVENT_READ)
            while not self._closing.is_set():
                events = sel.select(SELECT_TIMEOUT_S)
                self.heartbeat_s = now = time.monotonic()
                for key, mask in events:
                    if key.fileobj is self._sock:
                        self._accept(sel, now)
                    elif key.fileobj is self._wake_r:
                        with contextlib.suppress(BlockingIOError):
                            self._wake_r.recv(4096)
                    else:
                        conn = self._conns.get(key.fd)
                        if conn is not None:
                            self._guarded(sel, conn, mask, now)
                self._take_answers(sel)
                self._reap(sel, now)
            for conn in list(self._conns.values()):
                self._close(sel, conn)

    def _guarded(self, sel: selectors.BaseSelector, conn: _Conn, mask: int, now: float
                 ) -> None:
        """One connection's event; whatever it breaks is answered and logged, not spread."""
        try:
            if mask & selectors.EVENT_READ and conn.state == "reading":
                self._read(sel, conn, now)
            elif mask & selectors.EVENT_WRITE and conn.state == "writing":
                self._flush(sel, conn)
            elif mask & selectors.EVENT_READ and conn.state == "draining":
                self._drain(sel, conn)
        except Exception as exc:  # the server lives on; this client hears what broke
            log.error("event=control_error error=%s: %s", type(exc).__name__, exc)
            self._reply(sel, conn, {"ok": False, "error": f"internal error: "
                                                         f"{type(exc).__name__}: {exc}"})

    def _accept(self, sel: selectors.BaseSelector, now: float) -> None:
        assert self._sock is not None and self.admission is not None
        evicted, refused = 0, []
        while True:
            try:
                sock, _ = self._sock.accept()
            except (BlockingIOError, InterruptedError):
                break
            sock.setblocking(False)
            try:
                conn = _Conn(sock, now, Peer.of(sock))
            except OSError:  # gone before it could be asked who it is
                sock.close()
                continue
            why = self.admission.refusal(conn.peer, now)
            # Either kind of connection is bounded: a flood of them must not take every fd.
            alike = [c for c in self._conns.values() if (c.refused if why else
                                                         c.state == "reading")]
            if len(alike) >= MAX_CONNECTIONS:
                if why:
                    self._close(sel, alike[0])
                else:
                    evicted += 1
                    self._reply(sel, alike[0], {"ok": False, "error": "evicted: request "
                                                f"incomplete while {MAX_CONNECTIONS} others "
                                                "waited"})
            self._conns[sock.fileno()] = conn
            sel.register(sock, selectors.EVENT_READ)
            if why:
                conn.refused = True
                refused.append((conn, why))
        # One line per wake-up, not per connection: a flood must not log a flood. Logged
        # before the refusals are answered, so a refused client's answer means it is logged.
        if evicted:
            log.warning("event=control_evict evicted=%d connections=%d", evicted,
                        len(self._conns))
        if refused:
            last = refused[-1][0].peer
            log.warning("event=control_refused refused=%d uid=%d pid=%d: not in group %s",
                        len(refused), last.uid, last.pid, group_name(self.admission.gid))
        for conn, why in refused:
            if conn.sock.fileno() != -1:  # not closed since by a flood of later refusals
                self._reply(sel, conn, {"ok": False, "error": why})

    def _read(self, sel: selectors.BaseSelector, conn: _Conn, now: float) -> None:
        try:
            chunk = conn.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._close(sel, conn)
            return
        conn.inbox += chunk
        end = conn.inbox.find(b"\n")
        if end < 0 and chunk and len(conn.inbox) <= MAX_REQUEST_BYTES:
            return
        if end < 0 and not chunk and not conn.inbox:
            self._close(sel, conn)  # connected and left without a word
            return
        line = bytes(conn.inbox[:end] if end >= 0 else conn.inbox)
        try:
            request = parse_request(line, now)
        except ControlError as exc:
            self._reply(sel, conn, {"ok": False, "error": str(exc)})
            return
        if request["cmd"] != CommandName.STOP and self._in_flight >= MAX_IN_FLIGHT:
            self._reply(sel, conn, {"ok": False, "error": f"busy: {MAX_IN_FLIGHT} requests "
                                    "are being answered; not carried out"})
            return
        if request["cmd"] in AUDITED:
            log.info("event=control_command cmd=%s uid=%d pid=%d", request["cmd"],
                     conn.peer.uid, conn.peer.pid)
        conn.state = "answering"
        sel.unregister(conn.sock)
        counted = request["cmd"] != CommandName.STOP
        self._in_flight += counted
        threading.Thread(target=self._answer, args=(conn, request, counted), daemon=True,
                         name=f"rtctl-control-{request['cmd']}").start()

    def _answer(self, conn: _Conn, request: dict[str, Any], counted: bool) -> None:
        """A request's own thread: the handler's answer goes back to the server thread."""
        try:
            reply = self.handler(request)
        except USER_ERRORS as exc:
            reply = {"ok": False, "error": str(exc)}
        except Exception as exc:  # the daemon keeps running; the caller hears what broke
            log.error("event=control_error cmd=%s error=%s: %s", request["cmd"],
                      type(exc).__name__, exc)
            reply = {"ok": False, "error": f"internal error: {type(exc).__name__}: {exc}"}
        self._answers.put((conn, reply, counted))
        self._wake()

    def _take_answers(self, sel: selectors.BaseSelector) -> None:
        while True:
            try:
                conn, reply, counted = self._answers.get_nowait()
            except queue.Empty:
                return
            self._in_flight -= counted
            try:
                sel.register(conn.sock, selectors.EVENT_READ)  # unregistered while answering
                self._reply(sel, conn, reply)
            except (OSError, ValueError) as exc:  # the client left meanwhile
                log.warning("event=control_unanswered error=%s: %s", type(exc).__name__, exc)
                self._close(sel, conn)

    def _reply(self, sel: selectors.BaseSelector, conn: _Conn, reply: dict[str, Any]) -> None:
        try:
            text = json.dumps(reply)
        except (TypeError, ValueError) as exc:
            text = json.dumps({"ok": False, "error": f"internal error: the answer is not "
                                                     f"JSON: {exc}"})
        conn.outbox = (text + "\n").encode()
        conn.state = "writing"
        conn.opened_s = time.monotonic()  # the write deadline runs from here
        self._flush(sel, conn)

    def _flush(self, sel: selectors.BaseSelector, conn: _Conn) -> None:
        try:
            sent = conn.sock.send(conn.outbox)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError:
            self._close(sel, conn)  # the client left: nothing to answer
            return
        conn.outbox = conn.outbox[sent:]
        if conn.outbox:
            sel.modify(conn.sock, selectors.EVENT_WRITE)
            return
        try:
            conn.sock.shutdown(socket.SHUT_WR)
        except OSError:
            self._close(sel, conn)
            return
        conn.state = "draining"
        sel.modify(conn.sock, selectors.EVENT_READ)

    def _drain(self, sel: selectors.BaseSelector, conn: _Conn) -> None:
        try:
            if conn.sock.recv(65536):
                return
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            pass
        self._close(sel, conn)

    def _reap(self, sel: selectors.BaseSelector, now: float) -> None:
        for conn in list(self._conns.values()):
            if conn.state == "reading" and now - conn.opened_s > READ_DEADLINE_S:
                self._reply(sel, conn, {"ok": False, "error": f"request incomplete after "
                                                             f"{READ_DEADLINE_S:g} s"})
            elif conn.state in ("writing", "draining") and \
                    now - conn.opened_s > WRITE_DEADLINE_S:
                self._close(sel, conn)

    def _close(self, sel: selectors.BaseSelector, conn: _Conn) -> None:
        if conn.state != "answering":
            with contextlib.suppress(KeyError, ValueError):
                sel.unregister(conn.sock)
        self._conns.pop(conn.sock.fileno(), None)
        conn.sock.close()


def connect(path: str | Path, timeout: float) -> socket.socket:
    """A connection to the control socket, waiting (up to `timeout`) while its backlog is
    full: a Unix socket refuses at once then (EAGAIN), where a TCP one would wait."""
    deadline = time.monotonic() + timeout
    while True:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.settimeout(timeout)
        try:
            sock.connect(str(path))
            return sock
        except BlockingIOError:
            sock.close()
            if time.monotonic() >= deadline:
                raise ControlError(f"cannot connect to {path}: its backlog stayed full for "
                                   f"{timeout:g} s") from None
            time.sleep(0.005)
        except FileNotFoundError:
            sock.close()
            raise ControlError(f"no rtctl daemon at {path} (no such socket): is `rtctl run` "
                               "running, and is --socket / [paths] control_socket right?"
                               ) from None
        except PermissionError:
            sock.close()
            raise ControlError(f"{path}: permission denied: be in the rtctl group") from None
        except ConnectionRefusedError:
            sock.close()
            raise ControlError(f"no rtctl daemon at {path} ("
                               + ("a stale socket: its daemon is gone" if _is_socket(path)
                                  else "not a socket") + "): is `rtctl run` running, and is "
                               "--socket / [paths] control_socket right?") from None
        except OSError as exc:
            sock.close()
            raise ControlError(f"cannot connect to {path}: {exc.strerror or exc}") from None


def _is_socket(path: str | Path) -> bool:
    try:
        return stat.S_ISSOCK(os.stat(path).st_mode)
    except OSError:
        return False


def call(path: str | Path, request: dict[str, Any], timeout: float = 30.0) -> dict[str, Any]:
    """The CLI's side: one request, one answer; the daemon carries it out by `timeout` or
    not at all (the request says until when: "deadline_s" on this host's CLOCK_MONOTONIC)."""
    deadline = time.monotonic() + timeout
    with connect(path, timeout) as sock:
        data = b""
        try:
            sock.sendall((json.dumps({**request, "deadline_s": deadline}) + "\n").encode())
            while not data.endswith(b"\n"):
                sock.settimeout(max(1e-3, deadline + REPLY_GRACE_S - time.monotonic()))
                chunk = sock.recv(65536)
                if not chunk:
                    break
                data += chunk
        except TimeoutError:
            raise ControlError(f"the daemon did not answer within {timeout:g} s; what was "
                               "asked is not carried out after that") from None
        except OSError as exc:
            raise ControlError(f"{path}: the connection broke: {exc.strerror or exc}"
                               ) from None
    try:
        return json.loads(data)
    except json.JSONDecodeError:
        raise ControlError(f"the daemon's answer is not JSON: {data[:200]!r}") from None
