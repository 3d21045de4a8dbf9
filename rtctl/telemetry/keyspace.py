"""rtctl's Zenoh key space, its encodings, and how a session reaches the router.

Every rig is a Zenoh client of a router (`rtctl router`, one per host or lab, on the one
well-known port 7447): rigs listen on no port of their own, so any number of them share a
host, and a watcher that reaches the router sees them all. Per rig `<rig>` ([rig] name):

- `rtctl/<rig>`: its liveliness token, there while its telemetry process runs;
- `rtctl/<rig>/state`, `…/command`, `…/timing`, `…/status`, `…/events`: publications,
  `application/json` with a schema suffix naming the message (`rtctl.Status`, `rtctl.Event`
  as in `rtctl.telemetry.schema`; `rtctl.StateBatch` is `{"records": [rtctl.State, …]}`,
  and the command and timing batches the same of theirs);
- `rtctl/<rig>/status`, `…/gains`, `…/config`: queryables, answered on those same keys
  (the newest status, the running K.json, the rig config's path and TOML).

Nothing here is subscribed to by a rig: what arrives over Zenoh changes nothing.

A router given credentials (`rtctl router --credentials`, Zenoh's user:password dictionary)
admits only sessions that log in with one, and its access control lets each user publish,
declare tokens and queryables, and reply only under `rtctl/<its user name>`: a rig's user
is its `[rig] name`, so nobody else can speak for it. Every user may subscribe and query.
"""

from __future__ import annotations

import json
from typing import Any

ROOT = "rtctl"
RIGS = f"{ROOT}/*"  # every rig's liveliness token
TOPICS = ("state", "command", "timing", "status", "events")
QUERYABLES = ("status", "gains", "config")
SCHEMA_OF = {"state": "rtctl.StateBatch", "command": "rtctl.CommandBatch",
             "timing": "rtctl.TimingBatch", "status": "rtctl.Status", "events": "rtctl.Event",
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


def client_config(connect: str, login: tuple[str, str] | None = None,
                  root_ca: str | None = None) -> str:
    """json5 of a client session of the router at `connect`, scouting off; `login` is a
    (user, password) for a router with credentials, `root_ca` the PEM that signed a `tls/`
    router's certificate."""
    config: dict[str, Any] = {"mode": "client", "connect": {"endpoints": [connect]},
                              "scouting": _NO_SCOUTING}
    transport: dict[str, Any] = {}
    if login is not None:
        transport["auth"] = {"usrpwd": {"user": login[0], "password": login[1]}}
    if root_ca is not None:
        transport["link"] = {"tls": {"root_ca_certificate": root_ca}}
    if transport:
        config["transport"] = transport
    return json.dumps(config)


def router_config(listen: list[str], credentials: str | None = None,
                  users: list[str] | None = None, tls: tuple[str, str] | None = None) -> str:
    """json5 of a router listening on `listen`, scouting off: it is found by its address.
    With a credentials file (and its `users`), a login is required and each user may speak
    only under its own `rtctl/<user>` (`access_control`); `tls` is the (certificate, key)
    PEM pair its `tls/` endpoints present."""
    config: dict[str, Any] = {"mode": "router", "listen": {"endpoints": listen},
                              "scouting": _NO_SCOUTING}
    transport: dict[str, Any] = {}
    if credentials is not None:
        transport["auth"] = {"usrpwd": {"dictionary_file": credentials}}
        config["access_control"] = access_control(users or [])
    if tls is not None:
        transport["link"] = {"tls": {"listen_certificate": tls[0],
                                     "listen_private_key": tls[1]}}
    if transport:
        config["transport"] = transport
    return json.dumps(config)


# What a rig sends of its own (publications, its token, its queryables and their replies),
# and what any watcher does (subscribe, query); the router delivers both to whoever asked.
OWN_MESSAGES = ["put", "delete", "liveliness_token", "declare_queryable", "reply"]
READ_MESSAGES = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query",
                 "query"]


def access_control(users: list[str]) -> dict[str, Any]:
    """Zenoh's access control for a router of rigs: everything denied but reading rtctl/**
    and, for each user, speaking under rtctl/<user>."""
    rules: list[dict[str, Any]] = [
        {"id": "read", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": READ_MESSAGES, "key_exprs": [f"{ROOT}/**"]},
        {"id": "deliver", "permission": "allow", "flows": ["egress"],
         "messages": OWN_MESSAGES, "key_exprs": [f"{ROOT}/**"]}]
    subjects: list[dict[str, Any]] = [{"id": "everyone"}]
    policies = [{"id": "everyone-reads", "rules": ["read", "deliver"], "subjects": ["everyone"]}]
    for user in users:
        rules.append({"id": f"own-{user}", "permission": "allow", "flows": ["ingress"],
                      "messages": OWN_MESSAGES,
                      "key_exprs": [rig_key(user), f"{rig_key(user)}/**"]})
        subjects.append({"id": f"user-{user}", "usernames": [user]})
        policies.append({"id": f"{user}-speaks", "rules": [f"own-{user}"],
                         "subjects": [f"user-{user}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def decode(sample: Any) -> Any:
    """A sample's JSON; ValueError if it is not UTF-8 JSON (anyone may put under rtctl/)."""
    return json.loads(sample.payload.to_bytes())


def reason(exc: Exception) -> str:
    """A Zenoh error's message without the Rust source location it ends with."""
    return str(exc).split(" at /")[0].strip()
