"""`rtctl foxglove`: a lockstep rig served live over Foxglove's WebSocket protocol, read by
a client of the tests' own (`websockets`, subprotocol `foxglove.sdk.v1`): every channel of
a recording advertised with the recording's schema, subscribed, and its messages decoded
with the official decoders (json; mcap-protobuf-support for Foxglove's protobuf schemas)."""

from __future__ import annotations

import base64
import json
import math
import signal
import struct
import subprocess
import time

import pytest
import zenoh
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory
from websockets.sync.client import connect

from rtctl.design import gains
from rtctl.telemetry import keyspace
from rtctl.telemetry.recorder import check_message
from rtctl.telemetry.schema import SCHEMAS, TOPICS

from ..conftest import PAPER_GAINS
from ..zenoh_peer import free_port
from .fleet import START_S, Lines, cli, start_rig, start_router

pytestmark = pytest.mark.slow
PROTOBUF = {"/scene": "foxglove.SceneUpdate", "/tf": "foxglove.FrameTransforms",
            "/log": "foxglove.Log"}
MESSAGE_DATA = 0x01  # the protocol's binary opcode: subscription id u32, log time u64, data


class Client:
    """A Foxglove WebSocket client: the server's advertised channels, all subscribed."""

    def __init__(self, ws) -> None:
        self.ws = ws
        self.channels: dict[int, dict] = {}
        while not self.channels:
            op = json.loads(ws.recv(timeout=30))
            if op["op"] == "advertise":
                self.channels = {c["id"]: c for c in op["channels"]}
        self.topic = {c["id"]: c["topic"] for c in self.channels.values()}
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": cid, "channelId": cid} for cid in self.channels]}))
        self.decoders = {}
        for c in self.channels.values():
            if c["encoding"] == "protobuf":
                schema = Schema(id=c["id"], name=c["schemaName"], encoding="protobuf",
                                data=base64.b64decode(c["schema"]))
                self.decoders[c["topic"]] = DecoderFactory().decoder_for("protobuf", schema)

    def messages(self, until, timeout_s: float):
        """(topic, log time ns, decoded message) until `until(seen)` or the timeout."""
        seen: dict[str, list] = {t: [] for t in self.topic.values()}
        end = time.monotonic() + timeout_s
        while not until(seen):
            left = end - time.monotonic()
            assert left > 0, f"in {timeout_s:g} s: " + ", ".join(
                f"{t} {len(m)}" for t, m in sorted(seen.items()))
            frame = self.ws.recv(timeout=left)
            if isinstance(frame, str):
                continue  # a status or a new advertisement: JSON
            assert frame[0] == MESSAGE_DATA, frame[:1]
            sub, t_ns = struct.unpack_from("<IQ", frame, 1)
            topic, data = self.topic[sub], frame[13:]
            if topic in self.decoders:
                seen[topic].append((t_ns, self.decoders[topic](data)))
            else:
                seen[topic].append((t_ns, json.loads(data)))
        return seen


def start_bridge(procs, router: str, rig: str) -> tuple[int, Lines]:
    port = free_port()
    procs.append(p := subprocess.Popen(
        cli("foxglove", "--connect", router, "--rig", rig, "--port", str(port),
            "--seconds", "600"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    lines = Lines(p, "rtctl foxglove")
    lines.wait_for(rf"serving rig {rig} to Foxglove at ws://127\.0\.0\.1:{port}", 60)
    return port, lines


def test_a_foxglove_client_decodes_every_channel_of_a_live_rig(tmp_path, procs):
    router = start_router(procs)
    port, bridge = start_bridge(procs, router, "rig-a")
    with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                 open_timeout=30) as ws:
        client = Client(ws)
        by_topic = {c["topic"]: c for c in client.channels.values()}
        assert set(by_topic) == set(TOPICS) | set(PROTOBUF)
        for topic, name in TOPICS.items():  # the recording's JSON Schemas, as they are
            c = by_topic[topic]
            assert (c["encoding"], c["schemaName"], c["schemaEncoding"]) == (
                "json", name, "jsonschema")
            assert json.loads(c["schema"]) == SCHEMAS[name]
        for topic, name in PROTOBUF.items():
            c = by_topic[topic]
            assert (c["encoding"], c["schemaName"], c["schemaEncoding"]) == (
                "protobuf", name, "protobuf")
        procs.append(start_rig(tmp_path, "rig-a", router))
        seen = client.messages(lambda s: all(s.values()) and any(
            e["text"] == "mode ARMED -> RUNNING" for _, e in s["/events"]), START_S)
    for topic, name in TOPICS.items():
        for t_ns, msg in seen[topic]:
            check_message(msg, SCHEMAS[name], topic)
            assert set(SCHEMAS[name]["required"]) <= set(msg), topic
            assert t_ns == int(msg["utc_s"] * 1e9)  # log times are the messages' UTC
            assert abs(msg["utc_s"] - time.time()) < 600
    seqs = [m["seq"] for _, m in seen["/state"]]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    # The 3D picture drawn from /state: the cart where that cycle's estimate is.
    x_c_at = {t: m["x_c_m"] for t, m in seen["/state"]}
    drawn = [(t, {(f.parent_frame_id, f.child_frame_id): f for f in tf.transforms})
             for t, tf in seen["/tf"]]
    matched = [(f["track", "cart"].translation.x, x_c_at[t]) for t, f in drawn if t in x_c_at]
    assert matched and all(math.isclose(a, b, abs_tol=1e-12) for a, b in matched)
    assert {e.id for _, s in seen["/scene"] for e in s.entities} == {
        "platform", "track", "cart", "stick"}
    (_, g), *_ = seen["/gains"]
    assert g["K"] == gains.load(PAPER_GAINS).K.tolist()
    assert any(lg.message == "mode ARMED -> RUNNING" for _, lg in seen["/log"])
    assert {m["rig"] for _, m in seen["/status"]} == {"rig-a"}
    bridge.proc.send_signal(signal.SIGINT)
    assert bridge.proc.wait(timeout=30) == 0
    bridge.wait_for(r"^served \d+ messages \(.*/state \d+.*\); ignored 0$", 10)


def hostile_payloads() -> list[tuple[str, bytes]]:
    """(topic, payload) that are not rtctl's: none may reach a Foxglove client."""
    state = {"seq": 20, "t_s": 1.0, "utc_s": time.time(), "x_c_m": 0.0, "xdot_c_mps": 0.0,
             "theta_rad": 0.0, "thetadot_radps": 0.0, "x_c_measured_m": 0.0,
             "theta_measured_rad": 0.0, "xPx": 0.1, "mode": "RUNNING", "cause": "NONE"}
    out = [("state", b"\xff\xfe not json"), ("state", b"[1, 2]"), ("state", b"{}"),
           ("state", b'{"records": {"seq": 1}}'), ("state", b"[" * 100_000),
           ("state", json.dumps({"records": [state] * 1001}).encode()),
           ("state", b'{"records": [' + b"0" * (2 << 20) + b"]}"),
           ("events", b'{"t_s": NaN, "utc_s": 1, "kind": "mode", "text": "x"}'),
           ("events", json.dumps({"t_s": 1, "kind": "mode", "text": "x"}).encode()),
           ("status", json.dumps({"t_s": 1, "utc_s": 1}).encode())]
    for field, value in [("x_c_m", "0"), ("seq", 1.5), ("utc_s", 1e12), ("utc_s", -1.0),
                         ("mode", 3), ("xPx", True), ("t_s", 1e300)]:
        out.append(("state", json.dumps({"records": [{**state, field: value}]}).encode()))
    return out


def test_what_is_not_rtctl_s_never_reaches_a_foxglove_client(procs):
    router = start_router(procs)
    port, bridge = start_bridge(procs, router, "forged")
    good = {"seq": 40, "t_s": 2.0, "utc_s": time.time(), "x_c_m": 0.01, "xdot_c_mps": 0.0,
            "theta_rad": 0.02, "thetadot_radps": 0.0, "x_c_measured_m": 0.01,
            "theta_measured_rad": 0.02, "xPx": 0.1, "mode": "RUNNING", "cause": "NONE"}
    with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                 open_timeout=30) as ws, zenoh.open(zenoh.Config.from_json5(
                     keyspace.client_config(router))) as session:
        client = Client(ws)
        bridge.wait_for(r"following rtctl/forged", 30)
        # Blocking, not dropped under congestion (a put's default): each one arrives, in order.
        block = zenoh.CongestionControl.BLOCK
        for topic, payload in hostile_payloads():
            session.put(f"rtctl/forged/{topic}", payload, congestion_control=block)
        session.put("rtctl/forged/state", json.dumps({"records": [good]}).encode(),
                    congestion_control=block)
        seen = client.messages(lambda s: s["/state"] and s["/tf"] and s["/scene"], 60)
    assert [m for _, m in seen["/state"]] == [good]
    assert len(seen["/tf"]) == len(seen["/scene"]) == 1  # seq 40: a picture
    assert not seen["/events"] and not seen["/status"]
    bridge.proc.send_signal(signal.SIGINT)
    assert bridge.proc.wait(timeout=30) == 0
    # Its last line read first: every line before it has been read too.
    assert bridge.wait_for(r"; ignored (\d+)$", 10).endswith(
        f"ignored {len(hostile_payloads())}")
    said = [ln for ln in bridge.lines if ln.startswith("ignoring ")]
    assert {ln.split()[1] for ln in said} == {"state", "events", "status"}, said
