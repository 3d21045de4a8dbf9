"""`rtctl watch`: a live terminal view of a rig over Zenoh, from any machine that reaches it."""

from __future__ import annotations

import json
import sys
import threading
import time


def watch(rig: str, connect: str, seconds: float | None = None) -> int:
    import zenoh

    conf = {"mode": "client", "connect": {"endpoints": [connect]},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
    try:
        session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    except Exception as exc:  # zenoh raises its own ZError
        print(f"rtctl watch: cannot reach {connect}: {exc}", file=sys.stderr)
        return 2
    tty = sys.stdout.isatty()
    lock = threading.Lock()
    seen = {"status": 0}

    def on_status(sample) -> None:
        s = json.loads(sample.payload.to_bytes())
        seen["status"] += 1
        line = (f"{s['rig']} {s['mode']:8s}" + (f" {s['cause']}" if s["cause"] != "NONE" else "")
                + f"  x_c {s['x_c_m']:+.4f} m  theta {s['theta_rad']:+.4f} rad  tau "
                f"{s['torque_cmd_Nm']:+6.2f} N*m  x'Px {s['xPx']:6.3f}  wake p50/p99 "
                f"{s['wake_error_p50_us']:.0f}/{s['wake_error_p99_us']:.0f} us  cycles "
                f"{s['cycles']} dropped {s['dropped_records']}")
        with lock:
            print("\r" + line if tty else line, end="" if tty else "\n", flush=True)

    def on_event(sample) -> None:
        e = json.loads(sample.payload.to_bytes())
        with lock:
            print(("\n" if tty else "") + f"event t={e['t_s']:.3f} s {e['kind']}: {e['text']}",
                  flush=True)

    subs = [session.declare_subscriber(f"rtctl/{rig}/status", on_status),
            session.declare_subscriber(f"rtctl/{rig}/events", on_event)]
    print(f"watching rtctl/{rig}/* via {connect} (Ctrl-C to stop)", flush=True)
    try:
        end = None if seconds is None else time.monotonic() + seconds
        while end is None or time.monotonic() < end:
            time.sleep(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        for s in subs:
            s.undeclare()
        session.close()
    if seen["status"] == 0:
        print(f"\nrtctl watch: no status from rig '{rig}' at {connect}", file=sys.stderr)
        return 1
    print()
    return 0
