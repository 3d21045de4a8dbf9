"""systemd's notification protocol (sd_notify(3)): one datagram to $NOTIFY_SOCKET.

A few lines over the socket, not a package: sdnotify's last release was in 2017, and
systemd-python needs libsystemd's headers to build. Not under systemd (no NOTIFY_SOCKET),
every notification is a no-op; one that cannot be sent is dropped, as sd_notify drops it:
systemd's own watchdog then says what was missed.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    def __init__(self, address: str | None = None) -> None:
        addr = os.environ.get("NOTIFY_SOCKET", "") if address is None else address
        # "@name" is Linux's abstract namespace: a leading NUL byte.
        self.address = "\0" + addr[1:] if addr.startswith("@") else addr
        self._sock = (socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                      if self.address else None)

    def notify(self, state: str) -> bool:
        """Send "KEY=value" lines (READY=1, WATCHDOG=1, STATUS=..., STOPPING=1); whether
        the datagram went out."""
        if self._sock is None:
            return False
        try:
            self._sock.sendto(state.encode(), self.address)
        except OSError:
            return False
        return True
