"""A separate process that watches a rig over Zenoh, as a remote user would, and then
tries to change it: `python zenoh_listener.py ENDPOINT RIG SECONDS OUT.json`. It listens
for SECONDS, or until a line (or end of file) on its stdin."""

import json
import select
import sys
import time

import zenoh


def main() -> None:
    endpoint, rig, seconds, out = sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4]
    conf = {"mode": "client", "connect": {"endpoints": [endpoint]},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
    session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    got = {"state": [], "status": [], "events": []}

    def keep(topic):
        return lambda s: got[topic].append(json.loads(s.payload.to_bytes()))

    subs = [session.declare_subscriber(f"rtctl/{rig}/{t}", keep(t)) for t in got]
    print("ready", flush=True)
    select.select([sys.stdin], [], [], seconds)
    replies = [r.ok.payload.to_bytes().decode() for r in session.get(f"rtctl/{rig}/gains")
               if r.ok is not None]
    for s in subs:
        s.undeclare()
    # Anything a remote peer sends must change nothing on the rig.
    for key in ("state", "status", "command", "gains", "arm", "stop"):
        session.put(f"rtctl/{rig}/{key}", b'{"cmd": "stop", "mode": "IDLE"}')
    time.sleep(0.5)
    session.close()
    states = [r for batch in got["state"] for r in batch["records"]]
    with open(out, "w") as f:
        json.dump({"seqs": [r["seq"] for r in states], "x_c_m": [r["x_c_m"] for r in states],
                   "mode": [r["mode"] for r in states],
                   "status": got["status"], "events": got["events"], "gains": replies}, f)


if __name__ == "__main__":
    main()
