"""rtctl's Zenoh key space, its encodings, and how a session reaches the router.

Every rig is a Zenoh client of a router (`rtctl router`, one per host or lab, on the one
well-known port 7447): rigs listen on no port of their own, so any number of them share a
host, and a watcher that reaches the router sees them all. Per rig `<rig>` ([rig] name):

- `rtctl/<rig>`: its liveliness token, there while its telemetry process runs;
- `rtctl/<rig>/state`, `…/status`, `…/events`: publications, `application/json` with a
  schema suffix naming the message (`rtctl.Status`, `rtctl.Event` as in
  `rtctl.telemetry.schema`; `rtctl.StateBatch` is `{"records": [rtctl.State, …]}`);
- `rtctl/<rig>/status`, `…/gains`, `…/config`: queryables, answered on those same keys
  (the newest status, the running K.json, the rig config's path and TOML).

Nothing here is subscribed to by a rig: what arrives over Zenoh changes nothing.
"""

from __future__ import annotations

import json
from typing import Any

ROOT = "rtctl"
RIGS = f"{ROOT}/*"  # every rig's liveliness token
TOPICS = ("state", "status", "events")
QUERYABLES = ("status", "gains", "config")
SCHEMA_OF = {"state": "rtctl.StateBatch", "status": "rtctl.Status", "events": "rtctl.Event",
             "gains": "rtctl.GainFile", "config": "rtctl.Config"}
ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
# How often a session that could not reach its router tries again, s (a client's open
# fails at once, in about a millisecond, while the router is down).
RETRY_S = 1.0
_NO_SCOUTING = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


def rig_key(rig: str) -> str:
    return f"{ROOT}/{rig}"


def rig_of(key: str) -> str:
    """`rtctl/<rig>` or `rtctl/<rig>/<topic>` → `<rig>`."""
    return str(key).split("/")[1]


def encoding(topic: str) -> Any:
    import zenoh

    return zenoh.Encoding.APPLICATION_JSON.with_schema(SCHEMA_OF[topic])


def client_config(connect: str) -> str:
    """json5 of a client session of the router at `connect`, scouting off."""
    return json.dumps({"mode": "client", "connect": {"endpoints": [connect]},
                       "scouting": _NO_SCOUTING})


def router_config(listen: list[str]) -> str:
    """json5 of a router listening on `listen`, scouting off: it is found by its address."""
    return json.dumps({"mode": "router", "listen": {"endpoints": listen},
                       "scouting": _NO_SCOUTING})


def decode(sample: Any) -> Any:
    """A sample's JSON; ValueError if it is not UTF-8 JSON (anyone may put under rtctl/)."""
    return json.loads(sample.payload.to_bytes())


def reason(exc: Exception) -> str:
    """A Zenoh error's message without the Rust source location it ends with."""
    return str(exc).split(" at /")[0].strip()
