"""A demo recording, read with the official MCAP readers: Foxglove's own schemas for the
scene and the log, every message decoding, metadata, sequences, and the layout's topics."""

from __future__ import annotations

import json

import pytest
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from rtctl import __version__
from rtctl.apps.demo import DEMO_GAINS, PAPER_GAINS, balance
from rtctl.design import gains
from rtctl.telemetry.schema import TOPICS

from ..conftest import ROOT

LAYOUT = ROOT / "configs" / "foxglove" / "rtctl-layout.json"


def record(tmp_path, monkeypatch, *args, **kwargs):
    """One quiet demo run recorded into tmp_path/recordings; the file's path."""
    monkeypatch.chdir(tmp_path)
    balance(*args, record=True, silent=True, **kwargs)
    files = list((tmp_path / "recordings").glob("*.mcap"))
    assert len(files) == 1, files
    return files[0]


@pytest.fixture(scope="module")
def demo_recording(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    try:
        return record(tmp_path_factory.mktemp("fox"), mp, 3.0, DEMO_GAINS)
    finally:
        mp.undo()


def messages(path):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    decoded = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.message_encoding == "json":
                assert schema.encoding == "jsonschema"
                obj = json.loads(message.data)
            else:
                decode = DecoderFactory().decoder_for(channel.message_encoding, schema)
                assert decode is not None, (channel.topic, channel.message_encoding)
                obj = decode(message.data)
            decoded.append((schema, channel, message, obj))
    return header, metadata, decoded


def test_scene_and_log_are_foxglove_schemas_and_every_message_decodes(demo_recording):
    header, _, decoded = messages(demo_recording)
    schemas = {c.topic: (s.name, s.encoding, c.message_encoding) for s, c, _, _ in decoded}
    assert schemas["/scene"] == (SceneUpdate.DESCRIPTOR.full_name, "protobuf", "protobuf")
    assert schemas["/log"] == (Log.DESCRIPTOR.full_name, "protobuf", "protobuf")
    assert SceneUpdate.DESCRIPTOR.full_name == "foxglove.SceneUpdate"
    assert set(schemas) == set(TOPICS) | {"/scene", "/log"}
    scenes = [(m.log_time, o) for _, c, m, o in decoded if c.topic == "/scene"]
    x_c_at = {m.log_time: o["x_c_m"] for _, c, m, o in decoded if c.topic == "/state"}
    assert len(scenes) == pytest.approx(len(x_c_at) / 20, abs=2)  # 50 Hz of 1 kHz
    for t_ns, scene in scenes:
        entity = scene.entities[0]
        assert entity.frame_id == "rig" and len(entity.cubes) == 3 and len(entity.lines) == 4
        # The cart is drawn where that cycle's estimate puts it.
        assert entity.cubes[2].pose.position.x == pytest.approx(x_c_at[t_ns], abs=1e-12)
    logs = [o for _, c, _, o in decoded if c.topic == "/log"]
    assert any(lg.message.startswith("mode IDLE -> ARMED") and lg.level == Log.Level.INFO
               for lg in logs), [lg.message for lg in logs]
    assert header.profile == "rtctl" and header.library.startswith(f"rtctl {__version__}")


def test_sequences_count_per_channel_from_1(demo_recording):
    _, _, decoded = messages(demo_recording)
    by_channel: dict[str, list[int]] = {}
    for _, c, m, _ in decoded:
        by_channel.setdefault(c.topic, []).append(m.sequence)
    for topic, seqs in by_channel.items():
        assert seqs == list(range(1, len(seqs) + 1)), topic


def test_metadata_names_the_version_the_config_and_the_gains(demo_recording):
    _, metadata, _ = messages(demo_recording)
    assert metadata["rtctl"] == {"version": __version__, "rig": "sim"}
    assert metadata["rtctl.config"]["path"].endswith("configs/sim.toml")
    assert "[sim]" in metadata["rtctl.config"]["toml"]
    gain = gains.load(DEMO_GAINS)
    assert metadata["rtctl.gains"]["id"] == f"{gain.name}@{gain.sha256[:12]}"
    assert gains.parse(metadata["rtctl.gains"]["file"]).sha256 == gain.sha256


def test_a_fault_is_an_error_in_the_log(tmp_path, monkeypatch):
    # The paper's finite differences under 2 counts of noise trip SOFT_TRACK at once.
    path = record(tmp_path, monkeypatch, 2.0, PAPER_GAINS, encoder_noise_counts=2.0)
    _, _, decoded = messages(path)
    logs = [o for _, c, _, o in decoded if c.topic == "/log"]
    errors = [lg.message for lg in logs if lg.level == Log.Level.ERROR]
    assert any("FAULT" in e and "SOFT_TRACK" in e for e in errors), [lg.message for lg in logs]
    assert all(lg.level != Log.Level.ERROR for lg in logs if "FAULT" not in lg.message)


def test_the_layout_plots_only_what_a_recording_holds(demo_recording):
    _, _, decoded = messages(demo_recording)
    fields = {c.topic: set(o) for _, c, _, o in decoded if isinstance(o, dict)}
    doc = json.loads(LAYOUT.read_text())
    panels, stack = [], [doc["content"]]
    while stack:
        node = stack.pop()
        if node["type"] == "panel":
            panels.append(node)
        else:
            stack.extend(item["content"] for item in node["items"])
    by_type = {p["panelType"]: p for p in panels}
    assert set(by_type) == {"Plot", "ThreeDee", "Log"}  # the SDK's name of the 3D panel
    for p in panels:
        for series in p["config"].get("paths", []):
            topic, field = series["value"].split(".", 1)
            assert field in fields[topic], series["value"]
    assert set(by_type["ThreeDee"]["config"]["topics"]) == {"/scene"}
    assert by_type["ThreeDee"]["config"]["fixedFrame"] == "rig"
    assert by_type["Log"]["config"]["topicToRender"] == "/log"
    topics = {c.topic for _, c, _, _ in decoded}
    assert {"/scene", "/log"} <= topics
