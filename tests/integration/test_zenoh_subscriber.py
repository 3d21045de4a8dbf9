"""A subscriber written from the README and the shipped schemas alone: plain zenoh, json
and jsonschema, none of rtctl's code. It follows a lockstep rig through its router and
validates every message against the schema its encoding names."""

from __future__ import annotations

import json
import time
from pathlib import Path

import jsonschema
import pytest
import zenoh

from ..conftest import ROOT
from .fleet import START_S, start_rig, start_router

pytestmark = pytest.mark.slow
SCHEMAS = ROOT / "rtctl" / "configs" / "schemas"  # the files a pip install ships
TOPICS = ("state", "command", "timing", "status", "events")


def validator(name: str) -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator(json.loads((SCHEMAS / f"{name}.json").read_text()))


def test_a_plain_zenoh_subscriber_validates_every_topic_against_the_shipped_schemas(
        tmp_path: Path, procs):
    router = start_router(procs)
    got: dict[str, list[tuple[str, dict]]] = {t: [] for t in TOPICS}

    def heard(sample) -> None:
        topic = str(sample.key_expr).split("/")[2]
        # application/json;<schema name>: the encoding names the message's schema file
        encoding = str(sample.encoding)
        got[topic].append((encoding, json.loads(sample.payload.to_bytes())))

    config = {"mode": "client", "connect": {"endpoints": [router]},
              "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
    with zenoh.open(zenoh.Config.from_json5(json.dumps(config))) as session:
        subs = [session.declare_subscriber(f"rtctl/rig-s/{t}", heard) for t in TOPICS]
        procs.append(start_rig(tmp_path, "rig-s", router))
        end = time.monotonic() + START_S
        while not (all(got.values()) and any("RUNNING" in e["text"] for _, e in got["events"])):
            assert time.monotonic() < end, {t: len(m) for t, m in got.items()}
            time.sleep(0.1)
        for s in subs:
            s.undeclare()
    for messages in got.values():
        for encoding, msg in messages[:200]:
            kind, _, name = encoding.partition(";")
            assert kind == "application/json", encoding
            validator(name).validate(msg)
    state = got["state"][0][1]["records"][0]
    assert -0.15 <= state["x_c_m"] <= 0.15 and abs(state["utc_s"] - time.time()) < 600
