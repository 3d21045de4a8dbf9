"""python-can interface `rtctl_local`: a CAN bus between threads and processes of one host,
for machines whose kernel has no CAN (DESIGN.md §10).

Every bus of a channel listens on a SOCK_SEQPACKET Unix socket in the channel's directory
(`bus_dir`) and connects to every bus already there: a mesh, one packet per frame. A frame
sent goes to each peer whose filters accept it, the way the kernel filters a SocketCAN
socket: each bus tells its peers its filters. Connected sockets, not datagrams: a Unix
datagram socket's queue holds 10 frames (net.unix.max_dgram_qlen), a stalled reader would
lose replies that SocketCAN queues. A peer that still does not read loses frames (counted
in `overruns`), as a CAN controller does; it never blocks the sender.

Between buses of one process frames skip the socket: they go into the receiver's inbox,
or, where it takes them in the sender's thread (`handle_in_sender`), to its handler. The
simulator does that: it answers a SYNC before the loop's `send` returns, with no thread
hand-off, so a lockstep run costs what its two sides compute. Frames from other
processes still arrive through the socket.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import itertools
import logging
import os
import select
import socket
import struct
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

log = logging.getLogger("rtctl.localbus")
INTERFACE = "rtctl_local"
DIR_VARIABLE = "RTCTL_CAN_DIR"  # where the channels' directories are made
# A frame: kind, stamp (time.time()), id, flags, then the data bytes.
FRAME = struct.Struct("<BdIB")
FILTER = struct.Struct("<IIB")
KIND_FRAME, KIND_HELLO = 0, 1
EXTENDED, REMOTE, ERROR, FD, BRS, ESI = 1, 2, 4, 8, 16, 32
CONNECT_TIMEOUT_S = 1.0
ACCEPT_EVERY_S = 0.05  # a bus that only sends still takes in new peers this often
INBOX_FRAMES = 4096  # frames from this process a reader may leave unread (its overruns)
_serial = itertools.count()
# This process's buses by socket path: whose frames can be handed over in the sender's thread.
_HERE: dict[str, LocalBus] = {}
_HERE_LOCK = threading.Lock()


def canopen_handler(network: Any, label: str) -> Callable[[can.Message], None]:
    """A `handle_in_sender` handler that gives each frame to canopen `network`'s listeners,
    as its notifier thread would, but in the sender's thread; `label` names it in the log."""
    def handle(msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame:  # as canopen's MessageListener
            return
        try:
            network.notify(msg.arbitration_id, msg.data, msg.timestamp)
        except Exception:  # a listener's failure: never raised in the sender's thread
            log.exception("%s: frame 0x%03X not handled", label, msg.arbitration_id)
    return handle


def bus_dir(channel: str) -> Path:
    """The channel's directory: under $RTCTL_CAN_DIR, else the temp dir, per user."""
    if not channel or "/" in channel or channel in (".", ".."):
        raise ValueError(f"rtctl_local: channel {channel!r} must be a plain name")
    base = os.environ.get(DIR_VARIABLE) or os.path.join(tempfile.gettempdir(),
                                                        f"rtctl-can-{os.getuid()}")
    return Path(base) / channel


class _Peer:
    """Another bus of the channel: in this process (`local`), or behind a socket."""

    __slots__ = ("filters", "local", "sock")

    def __init__(self, sock: socket.socket | None, local: LocalBus | None = None) -> None:
        self.sock = sock
        self.local = local
        self.filters: _Filters | None = None  # a socket peer's, from its hello; None: all


class _Filters:
    """A bus's filters as the sender checks them: python-can's rule (the kernel's, on
    SocketCAN), with exact ids (the usual case: one COB-ID each) in a set."""

    __slots__ = ("exact", "masked")

    def __init__(self, filters: tuple[tuple[int, int, bool], ...]) -> None:
        full = {True: 0x1FFFFFFF, False: 0x7FF}
        self.exact = frozenset((i, e) for i, m, e in filters if m & full[e] == full[e])
        self.masked = tuple(f for f in filters if (f[0], f[2]) not in self.exact
                            or f[1] & full[f[2]] != full[f[2]])

    def accept(self, can_id: int, extended: bool) -> bool:
        if (can_id, extended) in self.exact:
            return True
        return bool(self.masked) and any(
            (can_id ^ fid) & mask == 0 and ext == extended for fid, mask, ext in self.masked)


class LocalBus(can.BusABC):
    """One node's socket on channel `channel` of this host (python-can's `BusABC`)."""

    def __init__(self, channel: str = "can0", can_filters: can.typechecking.CanFilters
                 | None = None, **kwargs: Any) -> None:
        self.channel_info = f"rtctl_local channel {channel}"  # and the socket's name, below
        self._filters_wire: tuple[tuple[int, int, bool], ...] | None = None
        self._accepted: _Filters | None = None  # what peers in this process check
        self._peers: list[_Peer] = []  # copied on change: send iterates it without a lock
        self._lock = threading.Lock()
        self._ready: list[socket.socket] = []
        self._handler: Callable[[can.Message], None] | None = None
        # Frames from this process's buses: no socket, and a pipe to wake a blocked reader.
        self._inbox: collections.deque[can.Message] = collections.deque()
        self._waiting = False
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._last_accept = 0.0
        self._closed = False
        self.overruns = 0  # frames a peer did not take (its queue was full)
        self.channel = channel
        directory = bus_dir(channel)
        directory.mkdir(parents=True, exist_ok=True, mode=0o700)
        self.path = str(directory / f"{os.getpid()}-{next(_serial)}")
        self.channel_info += f" ({os.path.basename(self.path)})"
        self._listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self._listener.setblocking(False)
        super().__init__(channel, can_filters=can_filters, **kwargs)
        # One bus of this process at a time appears and joins: a socket file of this
        # process is always a registered bus, so each pair is linked once, one way.
        with _HERE_LOCK:
            self._listener.bind(self.path)
            self._listener.listen(128)
            _HERE[self.path] = self
            for entry in sorted(os.listdir(directory)):
                other = str(directory / entry)
                if other == self.path:
                    continue
                bus = _HERE.get(other)
                if bus is not None:  # in this process: linked directly, no socket between us
                    bus._add(_Peer(None, self))
                    self._add(_Peer(None, bus))
                else:
                    self._connect(other)

    # -- peers -----------------------------------------------------------------------------
    def _connect(self, path: str) -> None:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        sock.settimeout(CONNECT_TIMEOUT_S)
        try:
            sock.connect(path)
        except OSError as exc:
            sock.close()
            if exc.errno == errno.ECONNREFUSED:  # its owner is gone: a stale socket file
                with contextlib.suppress(OSError):
                    os.unlink(path)
            return
        sock.setblocking(False)
        self._add(_Peer(sock))

    def _add(self, peer: _Peer) -> None:
        if peer.sock is not None:
            self._send_hello(peer)
        with self._lock:
            self._peers = [*self._peers, peer]

    def _drop(self, peer: _Peer) -> None:
        with self._lock:
            self._peers = [p for p in self._peers if p is not peer]
            if peer.sock in self._ready:
                self._ready.remove(peer.sock)
        if peer.sock is not None:
            peer.sock.close()

    def _accept(self) -> None:
        self._last_accept = time.monotonic()
        while True:
            try:
                sock, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return  # closed under us by shutdown
            sock.setblocking(False)
            self._add(_Peer(sock))

    def _send_hello(self, peer: _Peer) -> None:
        """Our filters, so that the peer sends us only what we take."""
        f = self._filters_wire
        body = struct.pack("<i", -1) if f is None else (
            struct.pack("<i", len(f)) + b"".join(FILTER.pack(i, m, e) for i, m, e in f))
        with contextlib.suppress(OSError):
            assert peer.sock is not None
            peer.sock.send(bytes([KIND_HELLO]) + body, socket.MSG_DONTWAIT)

    def _hello(self, peer: _Peer, body: bytes) -> None:
        (count,) = struct.unpack_from("<i", body, 0)
        peer.filters = None if count < 0 else _Filters(tuple(
            (i, m, bool(e)) for i, m, e in (FILTER.unpack_from(body, 4 + k * FILTER.size)
                                            for k in range(count))))

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        if not filters:
            self._filters_wire, self._accepted = None, None
        else:
            self._filters_wire = tuple(
                (f["can_id"], f["can_mask"], bool(f.get("extended", False))) for f in filters)
            self._accepted = _Filters(self._filters_wire)
        for peer in self._peers:
            if peer.sock is not None:
                self._send_hello(peer)

    @property
    def peers_handle_in_sender(self) -> bool:
        """Whether a peer in this process takes our frames in our thread: what it answers
        is then in our socket once `send` returns (the simulator in lockstep)."""
        return any(p.local is not None and p.local._handler is not None for p in self._peers)

    def handle_in_sender(self, handler: Callable[[can.Message], None] | None) -> None:
        """Frames from this process's other buses go to `handler` in the sending thread,
        before their `send` returns, instead of through this bus's socket (None: undo)."""
        self._handler = handler

    def _forget(self, gone: LocalBus) -> None:
        """A bus of this process shut down."""
        with self._lock:
            self._peers = [p for p in self._peers if p.local is not gone]

    # -- send ------------------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._closed:
            raise can.CanOperationError("rtctl_local: the bus is shut down")
        now = time.time()
        if time.monotonic() - self._last_accept > ACCEPT_EVERY_S:
            self._accept()
        can_id, ext = msg.arbitration_id, msg.is_extended_id
        packet = None
        frame = None
        handlers = []
        for peer in self._peers:
            local = peer.local
            f = peer.filters if local is None else local._accepted
            if f is not None and not f.accept(can_id, ext):
                continue
            if local is not None:  # in this process: no socket
                if frame is None:
                    frame = can.Message(timestamp=now, arbitration_id=can_id,
                                        is_extended_id=ext, is_remote_frame=msg.is_remote_frame,
                                        is_error_frame=msg.is_error_frame,
                                        data=bytes(msg.data), dlc=msg.dlc, is_fd=msg.is_fd,
                                        channel=self.channel, is_rx=True)
                if local._handler is not None:
                    handlers.append(local._handler)
                else:
                    local._post(frame)
                continue
            if packet is None:
                flags = ((EXTENDED if ext else 0) | (REMOTE if msg.is_remote_frame else 0)
                         | (ERROR if msg.is_error_frame else 0) | (FD if msg.is_fd else 0)
                         | (BRS if msg.bitrate_switch else 0)
                         | (ESI if msg.error_state_indicator else 0))
                packet = FRAME.pack(KIND_FRAME, now, can_id, flags) + bytes(msg.data)
            try:
                peer.sock.send(packet, socket.MSG_DONTWAIT)  # type: ignore[union-attr]
            except BlockingIOError:
                self.overruns += 1
            except OSError:
                self._drop(peer)  # gone
        # Handlers last: every peer has the frame before any answer to it, as on a bus.
        for handler in handlers:
            handler(frame)

    def _post(self, frame: can.Message) -> None:
        """A frame from this process: into the inbox, waking a reader blocked in select."""
        if len(self._inbox) >= INBOX_FRAMES:
            self.overruns += 1
            return
        self._inbox.append(frame)
        if self._waiting:  # set before its last look at the inbox: it cannot miss this
            with contextlib.suppress(OSError):
                os.write(self._wake_w, b"\0")

    # -- receive ---------------------------------------------------------------------------
    def recv(self, timeout: float | None = None) -> can.Message | None:
        """python-can's `recv`; a frame already in the inbox (filtered by its sender) is
        taken without its per-frame logging and filter pass: the loop's read, each cycle."""
        if self._inbox:
            return self._inbox.popleft()
        return super().recv(timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        inbox = self._inbox
        while not self._closed:
            if inbox:
                return inbox.popleft(), True  # its sender applied our filters
            while self._ready:
                sock = self._ready[0]
                if sock is self._listener:
                    self._ready.pop(0)
                    self._accept()
                    continue
                try:
                    packet = sock.recv(256, socket.MSG_DONTWAIT)
                except (BlockingIOError, InterruptedError):
                    self._ready.pop(0)
                    continue
                except OSError:
                    packet = b""
                if not packet:  # the peer is gone (or was dropped by a send meanwhile)
                    peer = next((p for p in self._peers if p.sock is sock), None)
                    if peer is not None:
                        self._drop(peer)
                    elif sock in self._ready:
                        self._ready.remove(sock)
                    continue
                if packet[0] == KIND_FRAME and len(packet) >= FRAME.size:
                    _, stamp, can_id, flags = FRAME.unpack_from(packet)
                    return can.Message(
                        timestamp=stamp, arbitration_id=can_id,
                        is_extended_id=bool(flags & EXTENDED),
                        is_remote_frame=bool(flags & REMOTE), is_error_frame=bool(flags & ERROR),
                        is_fd=bool(flags & FD), bitrate_switch=bool(flags & BRS),
                        error_state_indicator=bool(flags & ESI), data=packet[FRAME.size:],
                        channel=self.channel, is_rx=True), False
                if packet[0] == KIND_HELLO:
                    peer = next((p for p in self._peers if p.sock is sock), None)
                    if peer is not None:
                        with contextlib.suppress(struct.error):  # a malformed hello
                            self._hello(peer, packet[1:])
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left < 0:
                return None, False
            socks = [self._listener, self._wake_r,
                     *(p.sock for p in self._peers if p.sock is not None)]
            self._waiting = True
            try:
                if inbox:
                    continue
                ready, _, _ = select.select(socks, [], [], left)
            except (OSError, ValueError):  # a socket closed by another thread: look again
                if self._closed:
                    break
                continue
            finally:
                self._waiting = False
            self._last_accept = time.monotonic()  # select saw the listener too
            if self._wake_r in ready:
                ready.remove(self._wake_r)
                with contextlib.suppress(OSError):
                    os.read(self._wake_r, 4096)
            elif not ready and not inbox:
                return None, False
            self._ready = ready
        return None, False

    # -- lifetime --------------------------------------------------------------------------
    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        with _HERE_LOCK:
            _HERE.pop(self.path, None)
        for peer in self._peers:
            if peer.local is not None:
                peer.local._forget(self)
        with contextlib.suppress(OSError):
            os.unlink(self.path)
        with contextlib.suppress(OSError):
            os.rmdir(os.path.dirname(self.path))  # the channel's last bus: leave no directory
        self._listener.close()
        os.close(self._wake_r)
        os.close(self._wake_w)
        for peer in self._peers:
            if peer.sock is not None:
                peer.sock.close()
        self._peers = []
        super().shutdown()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        return []
