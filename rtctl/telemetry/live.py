"""`rtctl foxglove`: one rig live in Foxglove, from any machine that reaches its router.

A Foxglove WebSocket server (`foxglove-sdk`) fed from the rig's Zenoh topics. It carries
the recording's channels with the recording's schemas (`schema.SCHEMAS` as `jsonschema`,
Foxglove's protobuf messages by their file descriptors), so the layout that opens a
recording opens the live rig too. `/state`, `/command` and `/timing` come from the rig's
batches, a message per cycle; `/tf` and `/scene` are drawn here from `/state` at the
recording's rate, with the sizes and the platform profile of the config given
(`RigView`); `/events` and `/log` from its events, `/status` from its status, `/gains`
from its `gains` queryable whenever the status names a new version. Log times are the
messages' `utc_s`.

Anyone who reaches the router may publish under rtctl/ (without --credentials), so what
arrives is checked against its schema first; what is not rtctl's is dropped and said once
per topic. Nothing goes back to the rig: the server offers no client publishing, no
services, no parameters.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import foxglove as sdk
from mcap_protobuf.schema import build_file_descriptor_set

from rtctl.errors import ExitStatus
from rtctl.telemetry import foxglove, keyspace, schema
from rtctl.telemetry.recorder import RecordingError, check_message

MAX_PAYLOAD_BYTES = 1 << 20  # a batch of 20 records is ~5 KiB; a gain file ~60 KiB
MAX_BATCH = 1000
BATCHES = {"state": "/state", "command": "/command", "timing": "/timing"}
GAINS_QUERY_S = 2.0
MAX_UTC_S = 1e10  # year 2286: a log time (ns) then still fits Foxglove's 64 bits


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a number rtctl sends")


class Live:
    """A rig's messages (from Zenoh's threads) onto the server's channels."""

    def __init__(self, view: foxglove.RigView, context: sdk.Context,
                 say: Callable[[str], None]) -> None:
        self.view = view
        self.say = say
        self.channels: dict[str, sdk.Channel] = {}
        for topic, name in schema.TOPICS.items():
            self.channels[topic] = sdk.Channel(
                topic, message_encoding="json", context=context,
                schema=sdk.Schema(name=name, encoding="jsonschema",
                                  data=json.dumps(schema.SCHEMAS[name]).encode()))
        for topic, cls in foxglove.MESSAGES.items():
            self.channels[topic] = sdk.Channel(
                topic, message_encoding="protobuf", context=context,
                schema=sdk.Schema(name=cls.DESCRIPTOR.full_name, encoding="protobuf",
                                  data=build_file_descriptor_set(cls).SerializeToString()))
        self.counts = dict.fromkeys(self.channels, 0)
        self.ignored = 0
        self._refused: set[str] = set()
        self._lock = threading.Lock()
        self.gains_version = -1  # the version /gains last carried
        self.gains_wanted: tuple[int, float, float] | None = None  # version, t_s, utc_s

    # -- from Zenoh --------------------------------------------------------------------------
    def batch(self, topic: str, payload: bytes) -> None:
        doc = self._parsed(topic, payload)
        records = doc.get("records") if doc is not None else None
        if not isinstance(records, list) or len(records) > MAX_BATCH:
            if doc is not None:
                self._refuse(topic, f"not a batch {{\"records\": [...]}} of at most {MAX_BATCH}")
            return
        name = schema.TOPICS[BATCHES[topic]]
        for rec in records:
            if not self._valid(topic, rec, name):
                return
        for rec in records:
            t_ns = self._log(BATCHES[topic], rec)
            if topic == "state" and rec["seq"] % foxglove.SCENE_EVERY == 0:
                tf, scene = self.view.at(t_ns, rec["seq"], rec["x_c_m"], rec["theta_rad"])
                self._log_proto("/tf", tf, t_ns)
                self._log_proto("/scene", scene, t_ns)

    def event(self, payload: bytes) -> None:
        msg = self._parsed("events", payload)
        if msg is None or not self._valid("events", msg, "rtctl.Event"):
            return
        t_ns = self._log("/events", msg)
        self._log_proto("/log", foxglove.log(t_ns, msg["kind"], msg["text"]), t_ns)

    def status(self, payload: bytes) -> None:
        msg = self._parsed("status", payload)
        if msg is None or not self._valid("status", msg, "rtctl.Status"):
            return
        self._log("/status", msg)
        with self._lock:
            if msg["gains_version"] != self.gains_version:
                self.gains_wanted = (msg["gains_version"], msg["t_s"], msg["utc_s"])

    def gains(self, version: int, t_s: float, utc_s: float, payload: bytes) -> None:
        """The rig's running K.json (its `gains` queryable's reply) as /gains."""
        try:
            msg = schema.gains(t_s, utc_s, version, payload.decode())
        except (ValueError, RecursionError) as exc:  # UnicodeDecodeError is a ValueError
            self._refuse("gains", f"not a gain file ({exc})")
            return
        if self._valid("gains", msg, "rtctl.Gains"):
            self._log("/gains", msg)
            with self._lock:
                self.gains_version = version

    def take_gains_wanted(self) -> tuple[int, float, float] | None:
        """The gain version a status named that /gains has not carried yet, once."""
        with self._lock:
            wanted, self.gains_wanted = self.gains_wanted, None
        return wanted

    # -- checks ------------------------------------------------------------------------------
    def _parsed(self, topic: str, payload: bytes) -> dict[str, Any] | None:
        if len(payload) > MAX_PAYLOAD_BYTES:
            self._refuse(topic, f"a message over {MAX_PAYLOAD_BYTES} bytes")
            return None
        try:
            doc = json.loads(payload, parse_constant=_refuse_constant)
        except (ValueError, RecursionError) as exc:
            self._refuse(topic, f"not JSON ({type(exc).__name__})")
            return None
        if not isinstance(doc, dict):
            self._refuse(topic, f"a JSON {type(doc).__name__}, not an object")
            return None
        return doc

    def _valid(self, topic: str, msg: Any, name: str) -> bool:
        spec = schema.SCHEMAS[name]
        missing = [k for k in spec["required"] if not isinstance(msg, dict) or k not in msg]
        if missing:
            self._refuse(topic, f"not an {name}: {', '.join(missing[:5])} missing")
            return False
        try:
            check_message(msg, spec, f"{name} message")
        except RecordingError as exc:
            self._refuse(topic, str(exc))
            return False
        if not 0 <= msg["utc_s"] <= MAX_UTC_S:
            self._refuse(topic, f"utc_s {msg['utc_s']:g} is no date within 0..{MAX_UTC_S:g} s")
            return False
        return True

    def _refuse(self, topic: str, why: str) -> None:
        with self._lock:
            self.ignored += 1
            if topic in self._refused:
                return
            self._refused.add(topic)
        self.say(f"ignoring {topic} messages that are not rtctl's (said once): {why}")

    # -- out ---------------------------------------------------------------------------------
    def _log(self, topic: str, msg: dict[str, Any]) -> int:
        t_ns = int(msg["utc_s"] * 1e9)
        self.channels[topic].log(schema.encode(msg), log_time=t_ns)
        self.counts[topic] += 1
        return t_ns

    def _log_proto(self, topic: str, msg: Any, t_ns: int) -> None:
        self.channels[topic].log(msg.SerializeToString(), log_time=t_ns)
        self.counts[topic] += 1


def serve(rig: str, connect: str, host: str, port: int, view: foxglove.RigView,
          login: tuple[str, str] | None = None, root_ca: str | None = None,
          seconds: float | None = None) -> int:
    """Serve `rig` until Ctrl-C (or `seconds`); 0 if anything of the rig was served."""
    import zenoh

    client = keyspace.client_config(connect, login, root_ca)
    try:
        zenoh.Config.from_json5(client)
    except zenoh.ZError as exc:
        print(f"rtctl foxglove: --connect {connect!r}: {keyspace.reason(exc)}", file=sys.stderr)
        return ExitStatus.BAD_INPUT

    said = threading.Lock()

    def say(line: str) -> None:  # from Zenoh's threads too: a line is written whole
        with said:
            sys.stdout.write(line + "\n")
            sys.stdout.flush()

    context = sdk.Context()
    live = Live(view, context, say)
    try:
        server = sdk.start_server(name=f"rtctl {rig}", host=host, port=port, context=context)
    except RuntimeError as exc:  # FoxgloveError: the port taken, the host unknown
        print(f"rtctl foxglove: cannot serve on {host}:{port}: {exc}", file=sys.stderr)
        return ExitStatus.UNAVAILABLE
    base = keyspace.rig_key(rig)
    say(f"serving rig {rig} to Foxglove at ws://{host}:{server.port} (Foxglove: Open "
        f"connection, Foxglove WebSocket); channels {', '.join(sorted(live.channels))}")
    end = None if seconds is None else time.monotonic() + seconds
    session, declared, waiting_said = None, [], False
    try:
        while end is None or time.monotonic() < end:
            if session is None:
                try:
                    session = zenoh.open(zenoh.Config.from_json5(client))
                except zenoh.ZError as exc:
                    if not waiting_said:
                        say(f"waiting for the Zenoh router at {connect}: "
                            f"{keyspace.reason(exc)}")
                        waiting_said = True
                    time.sleep(keyspace.RETRY_S)
                    continue
                declared = [session.declare_subscriber(
                    f"{base}/{topic}", lambda s, t=topic: live.batch(t, s.payload.to_bytes()))
                    for topic in BATCHES]
                declared += [
                    session.declare_subscriber(f"{base}/events",
                                               lambda s: live.event(s.payload.to_bytes())),
                    session.declare_subscriber(f"{base}/status",
                                               lambda s: live.status(s.payload.to_bytes()))]
                say(f"following {base} via {connect} (Ctrl-C to stop)")
            if (wanted := live.take_gains_wanted()) is not None:
                for reply in session.get(f"{base}/gains", timeout=GAINS_QUERY_S):
                    if reply.ok is not None:
                        live.gains(*wanted, reply.ok.payload.to_bytes())
            time.sleep(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        for d in declared:
            d.undeclare()
        if session is not None:
            session.close()
        server.stop()
    served = {t: n for t, n in sorted(live.counts.items()) if n}
    by_topic = ", ".join(f"{t} {n}" for t, n in served.items()) or "none"
    say(f"served {sum(served.values())} messages ({by_topic}); ignored {live.ignored}")
    return ExitStatus.OK if served else ExitStatus.FAILED
