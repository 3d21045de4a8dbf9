"""A Zenoh peer of the tests' own: a free loopback port and the json5 config that listens
on it with scouting off (the tests never leave 127.0.0.1)."""

from __future__ import annotations

import json
import socket


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zenoh_json5(port: int) -> str:
    return json.dumps({"mode": "peer", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                       "scouting": {"multicast": {"enabled": False},
                                    "gossip": {"enabled": False}}})
