"""sd_notify's datagram, to a real AF_UNIX socket: by path and in the abstract namespace."""

from __future__ import annotations

import os
import socket

from rtctl.runtime.notify import Notifier


def test_ready_goes_to_the_socket_systemd_names(tmp_path):
    path = str(tmp_path / "notify")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as listener:
        listener.bind(path)
        assert Notifier(path).notify("READY=1\nSTATUS=configured")
        assert listener.recv(4096) == b"READY=1\nSTATUS=configured"


def test_an_abstract_address_starts_with_a_nul():
    name = f"rtctl-test-{os.getpid()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as listener:
        listener.bind("\0" + name)
        assert Notifier("@" + name).notify("WATCHDOG=1")
        assert listener.recv(4096) == b"WATCHDOG=1"


def test_without_systemd_or_with_its_socket_gone_nothing_is_sent(tmp_path, monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert Notifier().notify("READY=1") is False
    assert Notifier(str(tmp_path / "gone")).notify("READY=1") is False
