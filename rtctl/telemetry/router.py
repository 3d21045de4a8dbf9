"""`rtctl router`: the Zenoh router rigs and watchers meet at, as a router-mode session of
the eclipse-zenoh Python package (zenohd is not on PyPI or in Debian). It routes, and
holds nothing: rigs publish through it, watchers subscribe and query through it."""

from __future__ import annotations

import signal
import sys
import threading
from pathlib import Path

from rtctl.errors import ExitStatus
from rtctl.telemetry import keyspace
from rtctl.telemetry.credentials import pem, read_users


def run_router(listen: list[str], credentials: Path | None = None,
               tls: tuple[Path, Path] | None = None) -> int:
    import zenoh

    users = None if credentials is None else read_users(credentials)
    pems = None if tls is None else (pem(tls[0], "--tls-certificate"), pem(tls[1], "--tls-key"))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        config = zenoh.Config.from_json5(keyspace.router_config(
            listen, None if credentials is None else str(credentials.resolve()), users, pems))
    except zenoh.ZError as exc:
        print(f"rtctl router: --listen {', '.join(listen)}: {keyspace.reason(exc)}",
              file=sys.stderr)
        return ExitStatus.BAD_INPUT
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        print(f"rtctl router: cannot listen on {', '.join(listen)}: {keyspace.reason(exc)}",
              file=sys.stderr)
        return ExitStatus.UNAVAILABLE
    print(f"rtctl router: Zenoh router {session.info.zid()} listening on {', '.join(listen)}"
          " (rigs connect with [telemetry] zenoh_config, watchers with rtctl watch "
          "--connect); SIGINT or SIGTERM stops it", flush=True)
    if users is not None:
        print(f"rtctl router: logins required ({credentials}); each user speaks only under "
              f"rtctl/<user>: {', '.join(users)}", flush=True)
    stop.wait()
    session.close()
    return ExitStatus.OK
