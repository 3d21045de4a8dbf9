"""Recordings that are not what rtctl wrote, given to `rtctl identify`, `rtctl plot` and
`rtctl record info`: one line naming the file, the message and the field, exit 3 (or 0
where the command does not need what is wrong), never a traceback (exit 70); and
hypothesis over well-formed MCAP files with any JSON on rtctl's topics."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from google.protobuf import descriptor_pb2
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.writer import Writer

from rtctl.apps.cli import main
from rtctl.errors import ExitStatus
from rtctl.telemetry.schema import SCHEMAS, TOPICS

from ..conftest import ROOT

CONFIG = str(ROOT / "configs" / "sim-identify.toml")
COMMANDS = ("identify", "plot", "info")
GOOD = {
    "/state": {"seq": 1, "t_s": 0.001, "x_c_m": 0.0, "xdot_c_mps": 0.0, "theta_rad": 0.0,
               "thetadot_radps": 0.0, "x_c_measured_m": 0.0, "theta_measured_rad": 0.0,
               "xPx": 0.5, "mode": "RUNNING", "cause": "NONE"},
    "/command": {"seq": 1, "t_s": 0.001, "u_Nm": 0.0, "excitation_Nm": 0.0,
                 "torque_cmd_Nm": 0.0, "torque_actual_Nm": 0.0, "controlword": 15,
                 "statusword": 0x237, "saturated": False},
    "/timing": {"seq": 1, "t_s": 0.001, "wake_error_us": 3.0, "sync_to_tpdo_us": 200.0,
                "compute_us": 40.0, "send_us": 10.0, "late": False,
                "drive_tpdo_missing": False, "encoder_tpdo_missing": False,
                "drive_reply_crossed": False, "encoder_reply_crossed": False,
                "reply_discarded": False},
    "/events": {"t_s": 0.001, "kind": "mode", "text": "RUNNING"},
}


def write_mcap(path: Path, messages: list[tuple[str, bytes]],
               protobuf_schema: bytes | None = None) -> Path:
    """An MCAP as the recorder writes one (rtctl's schemas, JSON channels), holding
    `messages` (topic, raw payload) in order; and a /scene channel of protobuf with
    `protobuf_schema` as its FileDescriptorSet, if given."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="rtctl", library="test")
        schemas = {name: w.register_schema(name, "jsonschema", json.dumps(s).encode())
                   for name, s in SCHEMAS.items()}
        channels = {topic: w.register_channel(topic, "json", schemas[name])
                    for topic, name in TOPICS.items()}
        for i, (topic, data) in enumerate(messages):
            w.add_message(channels[topic], log_time=i, publish_time=i, data=data)
        if protobuf_schema is not None:
            scene = w.register_schema("foxglove.SceneUpdate", "protobuf", protobuf_schema)
            channel = w.register_channel("/scene", "protobuf", scene)
            w.add_message(channel, log_time=len(messages), publish_time=0, data=b"")
        w.finish()
    return path


def argv(command: str, path: Path, work: Path) -> list[str]:
    return {"identify": ["identify", str(path), "--config", CONFIG, "--no-plot",
                         "--output", str(work / "identified.toml")],
            "plot": ["plot", str(path), "--config", CONFIG, "-o", str(work / "fig.png")],
            "info": ["record", "info", str(path)]}[command]


def run(command: str, path: Path, work: Path) -> tuple[int, str, str]:
    """The command in this process: its exit status, and what it printed (out, err)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        status = main(argv(command, path, work))
    return status, out.getvalue(), err.getvalue()


def with_field(topic: str, field: str, raw: str) -> tuple[str, bytes]:
    """A good message of `topic` with `field` set to the JSON text `raw` (NaN, 1e308...)."""
    text = json.dumps({**GOOD[topic], field: "@"})
    return topic, text.replace('"@"', raw).encode()


def without(topic: str, field: str) -> tuple[str, bytes]:
    return topic, json.dumps({k: v for k, v in GOOD[topic].items() if k != field}).encode()


def good(*topics: str) -> list[tuple[str, bytes]]:
    return [(t, json.dumps(GOOD[t]).encode()) for t in topics]


BASE = ("/state", "/command", "/timing", "/events")
# (case, the messages, what each command must say; None: that command exits 0)
CASES = [
    ("state-a-list", [("/state", b"[1, 2]"), *good("/command")],
     {c: "/state message 1: a JSON list, not an object" for c in COMMANDS}),
    ("state-without-seq", [without("/state", "seq"), *good("/command", "/events")],
     {"identify": "/state message 1: no field seq", "plot": None, "info": None}),
    ("seq-a-string", [with_field("/state", "seq", '"12"'), *good("/command")],
     {c: '/state message 1: field seq: "12" is not an integer of 64 bits' for c in COMMANDS}),
    ("x-NaN", [with_field("/state", "x_c_m", "NaN"), *good("/command")],
     {c: "/state message 1: not a JSON message ('json'): NaN is not a number a recording"
      for c in COMMANDS}),
    ("x-1e308", [with_field("/state", "x_c_measured_m", "1e308"), *good("/command")],
     {c: "/state message 1: field x_c_measured_m: 1e+308 is not a number within +/-1e+12"
      for c in COMMANDS}),
    ("x-1e999", [with_field("/state", "theta_rad", "1e999"), *good("/command")],
     {c: "/state message 1: field theta_rad: Infinity is not a number" for c in COMMANDS}),
    ("int-5000-digits", [with_field("/command", "seq", "9" * 5000), *good("/state")],
     {c: "/command message 1: not a JSON message ('json'): an integer of 5000 digits"
      for c in COMMANDS}),
    ("timing-a-list", [*good("/state", "/command"), ("/timing", b"[true]")],
     {c: "/timing message 1: a JSON list, not an object" for c in COMMANDS}),
    ("event-kind-a-number", [*good("/state", "/command"),
                             with_field("/events", "kind", "7")],
     {c: "/events message 1: field kind: 7 is not a string" for c in COMMANDS}),
    ("not-utf8", [*good("/state"), ("/command", b"\xff\xfe{}")],
     {c: "/command message 1: not a JSON message" for c in COMMANDS}),
]


@pytest.mark.parametrize("messages, says", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
@pytest.mark.parametrize("command", COMMANDS)
def test_bad_content_is_named_and_exits_3(tmp_path, command, messages, says):
    """Reproduces issue 27: each of these well-formed MCAP files made `identify`, `plot` or
    `record info` exit 70 with a traceback (KeyError, TypeError, ValueError from the fit
    or from matplotlib), or pass NaN and 1e308 on. Now: exit 3 naming file, message and
    field, or exit 0 where the command does not read what is wrong."""
    path = write_mcap(tmp_path / "run.mcap", [*messages, *good(*BASE)])
    status, _, err = run(command, path, tmp_path)
    assert "Traceback" not in err, err
    if says[command] is None:
        assert status == ExitStatus.OK, err
    else:
        assert status == ExitStatus.BAD_INPUT, err
        assert f"rtctl: {path}: {says[command]}" in err, err


def corrupt_descriptor_sets() -> list[bytes]:
    """Schemas a protobuf channel may carry that no decoder can be built from: bytes that
    are no FileDescriptorSet, one without the message named, and one with two fields of
    the same number (the pool refuses it with a TypeError)."""
    twice = descriptor_pb2.FileDescriptorSet()
    f = twice.file.add(name="foxglove/SceneUpdate.proto", package="foxglove")
    m = f.message_type.add(name="SceneUpdate")
    for name in ("a", "b"):
        m.field.add(name=name, number=1, type=5, label=1)
    return [b"\xff\xff not a descriptor set", b"", twice.SerializeToString()]


@pytest.mark.parametrize("schema", corrupt_descriptor_sets(), ids=["garbage", "empty", "twice"])
@pytest.mark.parametrize("command", COMMANDS)
def test_a_protobuf_channel_with_a_corrupt_schema_exits_3(tmp_path, command, schema):
    """Reproduces issue 27: a /scene channel whose protobuf schema cannot be read raised
    DecodeError or TypeError out of `read_recording`: exit 70."""
    path = write_mcap(tmp_path / "run.mcap", good(*BASE), protobuf_schema=schema)
    status, _, err = run(command, path, tmp_path)
    assert status == ExitStatus.BAD_INPUT, err
    assert (f"rtctl: {path}: /scene message 1: its protobuf schema 'foxglove.SceneUpdate' "
            "cannot be read") in err, err


def cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    """`rtctl ARGS` in a process of its own, bounded: a hang is a failure, not a stuck run."""
    return subprocess.run([sys.executable, "-m", "rtctl", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=60, stdin=subprocess.DEVNULL,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})


@pytest.mark.parametrize("what", ["missing", "garbage", "directory", "fifo", "/dev/zero"])
@pytest.mark.parametrize("command", COMMANDS)
def test_a_file_that_is_no_recording_is_named_for_what_it_is(tmp_path, command, what):
    """Reproduces issue 27: `record info` exited 0 on a garbage file and `plot`/`record info`
    70 on a missing one; `identify` called a directory, a FIFO or /dev/zero "no such file",
    and `plot`/`record info` blocked on a FIFO. Each now exits 3 saying what the path is,
    within the subprocess's timeout."""
    path, says = {
        "missing": (tmp_path / "none.mcap", "cannot read: No such file or directory"),
        "garbage": (tmp_path / "garbage.mcap",
                    "not an MCAP file (its first bytes are not MCAP's magic)"),
        "directory": (tmp_path, "not a regular file: a directory"),
        "fifo": (tmp_path / "run.mcap", "not a regular file: a FIFO"),
        "/dev/zero": (Path("/dev/zero"), "not a regular file: a character device"),
    }[what]
    if what == "garbage":
        path.write_bytes(bytes(range(256)) * 4)
    elif what == "fifo":
        os.mkfifo(path)
    r = cli(*argv(command, path, tmp_path), cwd=tmp_path)
    assert r.returncode == ExitStatus.BAD_INPUT, (r.returncode, r.stdout, r.stderr)
    assert f"rtctl: {path}: {says}" in r.stderr, r.stderr


# -- hypothesis: any JSON on rtctl's topics -------------------------------------------------
SCALARS = (st.none() | st.booleans() | st.integers(-(1 << 70), 1 << 70)
           | st.floats() | st.sampled_from(["RUNNING", "IDLE", "fault", "recording", ""])
           | st.text(max_size=8))
ANY_JSON = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=3)
                        | st.dictionaries(st.text(max_size=6), inner, max_size=3),
                        max_leaves=6)
TYPED = {"number": st.floats() | st.integers(-(1 << 64), 1 << 64),
         "integer": st.integers(-(1 << 64), 1 << 64) | st.integers(0, 5),
         "string": st.sampled_from(["RUNNING", "IDLE", "fault", "recording", "dropped"]),
         "boolean": st.booleans(), "array": st.lists(st.floats(), max_size=4)}


def message_of(topic: str) -> st.SearchStrategy:
    """Mostly objects with the topic's fields (each there or not, of its type or any
    JSON), sometimes any JSON at all."""
    props = SCHEMAS[TOPICS[topic]]["properties"]
    shaped = st.fixed_dictionaries({}, optional={
        name: TYPED[spec["type"]] | ANY_JSON for name, spec in props.items()})
    return shaped | ANY_JSON


MESSAGES = st.lists(st.sampled_from(sorted(TOPICS)).flatmap(
    lambda topic: st.tuples(st.just(topic), message_of(topic))), max_size=8)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(messages=MESSAGES)
def test_any_json_on_rtctls_topics_exits_0_or_3_without_a_traceback(messages):
    """Well-formed MCAP files, rtctl's topics and schemas, any JSON payloads (NaN and
    infinities as json.dumps writes them): `identify`, `plot` and `record info` end with 0
    or 3 and no traceback; `identify` may also say 1, with "nothing written", for
    recordings too short to identify from (what it says of any short run)."""
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        path = write_mcap(work / "fuzz.mcap",
                          [(topic, json.dumps(m).encode()) for topic, m in messages])
        for command in COMMANDS:
            status, out, err = run(command, path, work)
            assert "Traceback" not in err, (command, err)
            allowed = {ExitStatus.OK, ExitStatus.BAD_INPUT}
            if command == "identify" and "nothing written" in out:
                allowed.add(ExitStatus.FAILED)
            assert status in allowed, (command, status, out, err)
