"""A demo recording, read with the official MCAP readers: Foxglove's own schemas for the
scene, its frames and the log, the platform moving as the rig's profile says, every message
decoding, metadata, sequences, and the layout's topics."""

from __future__ import annotations

import datetime
import json
import math
import re
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from rtctl import __version__
from rtctl.apps.demo import DEMO_GAINS, PAPER_GAINS, balance
from rtctl.design import gains
from rtctl.telemetry.report import info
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


def test_scene_tf_and_log_are_foxglove_schemas_and_every_message_decodes(demo_recording):
    header, _, decoded = messages(demo_recording)
    schemas = {c.topic: (s.name, s.encoding, c.message_encoding) for s, c, _, _ in decoded}
    assert schemas["/scene"] == (SceneUpdate.DESCRIPTOR.full_name, "protobuf", "protobuf")
    assert schemas["/tf"] == ("foxglove.FrameTransforms", "protobuf", "protobuf")
    assert schemas["/log"] == (Log.DESCRIPTOR.full_name, "protobuf", "protobuf")
    assert SceneUpdate.DESCRIPTOR.full_name == "foxglove.SceneUpdate"
    assert set(schemas) == set(TOPICS) | {"/scene", "/tf", "/log"}
    scenes = {m.log_time: o for _, c, m, o in decoded if c.topic == "/scene"}
    tfs = {m.log_time: o for _, c, m, o in decoded if c.topic == "/tf"}
    state_at = {m.log_time: o for _, c, m, o in decoded if c.topic == "/state"}
    assert len(scenes) == pytest.approx(len(state_at) / 20, abs=2)  # 50 Hz of 1 kHz
    assert set(tfs) == set(scenes)
    for t_ns, scene in scenes.items():
        entities = {e.id: e for e in scene.entities}
        assert {e: entities[e].frame_id for e in entities} == {
            "platform": "world", "track": "track", "cart": "cart", "stick": "stick"}
        assert all(e.frame_locked for e in scene.entities)
        frames = {(f.parent_frame_id, f.child_frame_id): f for f in tfs[t_ns].transforms}
        assert list(frames) == [("world", "platform"), ("platform", "track"), ("track", "cart"),
                                ("cart", "stick")]
        # The cart is drawn where that cycle's estimate puts it, the stick at its angle.
        st = state_at[t_ns]
        assert frames["track", "cart"].translation.x == pytest.approx(st["x_c_m"], abs=1e-12)
        q = frames["cart", "stick"].rotation
        assert 2 * math.atan2(q.y, q.w) == pytest.approx(st["theta_rad"], abs=1e-12)
        assert (q.x, q.z) == (0, 0)
    logs = [o for _, c, _, o in decoded if c.topic == "/log"]
    assert any(lg.message.startswith("mode IDLE -> ARMED") and lg.level == Log.Level.INFO
               for lg in logs), [lg.message for lg in logs]
    assert header.profile == "rtctl" and header.library.startswith(f"rtctl {__version__}")


def platform_config(tmp_path, seed: int) -> tuple[Path, Callable[[float], tuple[float, float]]]:
    """A config whose platform runs a drawn motion (a [platform] sinusoid, or a CSV profile
    of another shape), and that motion's pose at plant time t, written out here again."""
    rng = np.random.default_rng(seed)
    text = (ROOT / "configs/sim.toml").read_text().replace(
        'zenoh_config = "zenoh-loopback.json5"',
        f'zenoh_config = "{ROOT / "configs/zenoh-loopback.json5"}"')
    if seed % 2 == 0:  # within the shipped gains' certified accelerations
        a_x, a_z = rng.uniform(0.01, 0.1, 2)
        T_x, T_z = rng.uniform(10.0, 20.0, 2)
        z0 = rng.uniform(0.3, 1.2)
        text += (f"\n[platform]\nx_amplitude_m = {a_x}\nx_period_s = {T_x}\n"
                 f"z_offset_m = {z0}\nz_amplitude_m = {a_z}\nz_period_s = {T_z}\n")

        def pose(t: float) -> tuple[float, float]:
            return (a_x * math.sin(2 * math.pi * t / T_x),
                    z0 + a_z * math.sin(2 * math.pi * t / T_z))
    else:  # a slow ramp: x and z move apart, at a drawn rate (m/s)
        v_x, v_z = rng.uniform(-0.05, 0.05, 2)
        csv = tmp_path / "platform.csv"
        t = np.arange(0.0, 30.0, 0.01)
        np.savetxt(csv, np.c_[t, v_x * t, 0.5 + v_z * t], delimiter=",",
                   header="t_s,x_p_m,z_p_m", comments="")
        text = text.replace('platform_profile = "sinusoid"', f'platform_profile = "{csv}"')

        def pose(t: float) -> tuple[float, float]:
            return v_x * t, 0.5 + v_z * t
    path = tmp_path / "platform.toml"
    path.write_text(text)
    return path, pose


@pytest.mark.parametrize("seed", range(4))
def test_the_platform_in_scene_and_tf_moves_as_the_rig_s_profile(tmp_path, monkeypatch, seed):
    config, pose = platform_config(tmp_path, seed)
    _, _, decoded = messages(record(tmp_path, monkeypatch, 2.0, DEMO_GAINS, config=config))
    seq_at = {m.log_time: o["seq"] for _, c, m, o in decoded if c.topic == "/state"}
    scenes = {m.log_time: o for _, c, m, o in decoded if c.topic == "/scene"}
    tfs = [(m.log_time, o) for _, c, m, o in decoded if c.topic == "/tf"]
    assert len(tfs) > 50
    poses = []
    for t_ns, tf in tfs:
        x_p, z_p = pose(seq_at[t_ns] / 1000.0)  # the loop's cycle count is its plant time
        world = tf.transforms[0]
        assert (world.parent_frame_id, world.child_frame_id) == ("world", "platform")
        assert (world.translation.x, world.translation.z) == pytest.approx((x_p, z_p), abs=1e-9)
        cube = next(e for e in scenes[t_ns].entities if e.id == "platform").cubes[0]
        assert cube.pose.position.x == pytest.approx(x_p, abs=1e-9)
        assert cube.pose.position.z == pytest.approx(z_p - cube.size.z / 2, abs=1e-9)
        poses.append((x_p, z_p))
    moved = np.ptp(np.array(poses), axis=0)
    assert np.max(moved) > 1e-3, f"the platform hardly moved in this draw: {moved} m"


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
    # `rtctl record info` dates the fault in UTC; every message carries the same date.
    stamp = re.search(r"^  at (\S+)Z \(t=[\d.]+ s\) fault: .*SOFT_TRACK", info(path), re.M)
    assert stamp, info(path)
    fault = next(o for _, c, _, o in decoded if c.topic == "/events" and o["kind"] == "fault")
    assert datetime.datetime.fromisoformat(stamp[1] + "+00:00").timestamp() == pytest.approx(
        fault["utc_s"], abs=1e-3)
    assert abs(fault["utc_s"] - time.time()) < 600  # today's date, not seconds since boot
    for _, c, m, o in decoded:
        if isinstance(o, dict):
            assert o["utc_s"] * 1e9 == pytest.approx(m.log_time, abs=1e3), c.topic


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
    assert by_type["ThreeDee"]["config"]["fixedFrame"] == "world"
    assert by_type["Log"]["config"]["topicToRender"] == "/log"
    topics = {c.topic for _, c, _, _ in decoded}
    assert {"/scene", "/log"} <= topics
