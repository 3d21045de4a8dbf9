"""What systemd would hear on NOTIFY_SOCKET: for the tests of READY, WATCHDOG and STOPPING."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path


class NotifySocket:
    """What systemd would hear: a datagram socket, as NOTIFY_SOCKET names it."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            self.messages.append((time.monotonic(), data.decode()))

    def with_(self, key: str) -> list[tuple[float, str]]:
        return [(t, m) for t, m in self.messages if any(line.startswith(key)
                                                        for line in m.splitlines())]

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close()

    def heard(self, key: str) -> bool:
        return bool(self.with_(key))
