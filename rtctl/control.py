"""The local control socket: the daemon's only command path (DESIGN.md §8).

A Unix stream socket (0660), one JSON object per line each way: `{"cmd": "status"}` →
`{"ok": true, ...}`. The server thread sleeps in accept() unless spoken to; what it is
asked is handed to a handler (the daemon), which takes loop commands at a cycle boundary.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rtctl.errors import RtctlError

MAX_REQUEST_BYTES = 1 << 20  # a K.json is a few kB
COMMANDS = ("status", "arm", "stop", "reset", "gains_install", "gains_list", "gains_rollback")


class ControlError(RtctlError):
    """The daemon could not be reached or did not answer properly."""


Handler = Callable[[dict[str, Any]], dict[str, Any]]


class ControlServer:
    def __init__(self, path: str | Path, handler: Handler) -> None:
        self.path = Path(path)
        self.handler = handler
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._closing = False

    def start(self) -> ControlServer:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ControlError(f"control socket {self.path}: cannot create its directory: "
                               f"{exc.strerror}") from None
        if self.path.exists() or self.path.is_symlink():
            self._refuse_if_in_use()
            self.path.unlink()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.bind(str(self.path))
        os.chmod(self.path, 0o660)
        sock.listen(4)
        self._sock = sock
        self._thread = threading.Thread(target=self._serve, name="rtctl-control", daemon=True)
        self._thread.start()
        return self

    def _refuse_if_in_use(self) -> None:
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.connect(str(self.path))
        except OSError:
            return  # a stale socket from a daemon that died
        finally:
            probe.close()
        raise ControlError(f"control socket {self.path} is in use: is another rtctl running?")

    def stop(self) -> None:
        self._closing = True
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.shutdown(socket.SHUT_RDWR)
            self._sock.close()
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    def _serve(self) -> None:
        assert self._sock is not None
        while not self._closing:
            try:
                conn, _ = self._sock.accept()
            except OSError:
                return
            with conn:
                conn.settimeout(10.0)
                try:
                    reply = self._answer(self._read_request(conn))
                except ControlError as exc:
                    reply = {"ok": False, "error": str(exc)}
                with contextlib.suppress(OSError):
                    conn.sendall((json.dumps(reply) + "\n").encode())

    def _read_request(self, conn: socket.socket) -> dict[str, Any]:
        data = b""
        while not data.endswith(b"\n"):
            try:
                chunk = conn.recv(65536)
            except TimeoutError:
                raise ControlError("request incomplete after 10 s") from None
            if not chunk:
                break
            data += chunk
            if len(data) > MAX_REQUEST_BYTES:
                raise ControlError(f"request larger than {MAX_REQUEST_BYTES} bytes")
        try:
            request = json.loads(data)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ControlError(f"request is not one JSON object per line: {exc}") from None
        if not isinstance(request, dict) or request.get("cmd") not in COMMANDS:
            raise ControlError(f"request needs \"cmd\" in {list(COMMANDS)}")
        return request

    def _answer(self, request: dict[str, Any]) -> dict[str, Any]:
        try:
            return self.handler(request)
        except RtctlError as exc:
            return {"ok": False, "error": str(exc)}
        except Exception as exc:  # the daemon keeps running; the caller hears what broke
            return {"ok": False, "error": f"internal error: {type(exc).__name__}: {exc}"}


def call(path: str | Path, request: dict[str, Any], timeout: float = 30.0) -> dict[str, Any]:
    """The CLI's side: one request, one answer."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout)
    try:
        sock.connect(str(path))
    except FileNotFoundError:
        raise ControlError(f"no rtctl daemon at {path} (no such socket): is `rtctl run` "
                           "running, and is --socket / [paths] control_socket right?") from None
    except PermissionError:
        raise ControlError(f"{path}: permission denied: be in the rtctl group") from None
    except OSError as exc:
        raise ControlError(f"cannot connect to {path}: {exc.strerror}") from None
    with sock:
        sock.sendall((json.dumps(request) + "\n").encode())
        data = b""
        try:
            while not data.endswith(b"\n"):
                chunk = sock.recv(65536)
                if not chunk:
                    break
                data += chunk
        except TimeoutError:
            raise ControlError(f"the daemon did not answer within {timeout:g} s") from None
    try:
        return json.loads(data)
    except json.JSONDecodeError:
        raise ControlError(f"the daemon's answer is not JSON: {data[:200]!r}") from None
