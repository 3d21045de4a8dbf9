"""Hostile commissioning records: each refused with a RecordError that names the file and
the field; hypothesis over mutations of a sealed record; and a daemon whose current record
is damaged starts, refuses to arm, and names the file."""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import os
from fractions import Fraction

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rtctl.runtime import commissioning
from rtctl.runtime.commissioning import (
    Breakaway,
    Cart,
    CommissioningStore,
    DeviceId,
    Record,
    RecordError,
    Stick,
)
from rtctl_drivers.cia402 import Scaling

RECORD = Record(
    date="2026-12-16T23:00:00+00:00", rig="sim",
    drive=DeviceId(1, (0, 0x402, 0x10000, 1)), encoder=DeviceId(2, (0, 0x406, 0x10000, 1)),
    scaling=Scaling(Fraction(10000), Fraction(1), Fraction(5000)),
    cart=Cart(1, -5000, 4e-6, 0.3, (-42500, 32500)),
    stick=Stick(-1, 1234, 10000, 0.0, 0), breakaway=Breakaway(0.0777, 0.0764))
DOC = json.loads(RECORD.dumps())


def sealed(doc: dict) -> str:
    """The document with its hash made right: what is refused is then the content."""
    doc = {k: v for k, v in doc.items() if k != "sha256"}
    body = json.dumps(doc, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return json.dumps({**doc, "sha256": hashlib.sha256(body.encode()).hexdigest()})


def refusal(text: str) -> str:
    with pytest.raises(RecordError) as err:
        commissioning.parse(text, "rec.json")
    assert str(err.value).startswith("rec.json: "), err.value
    return str(err.value)


def test_a_record_reads_back_as_written():
    assert commissioning.parse(RECORD.dumps(), "rec.json") == RECORD


@pytest.mark.parametrize("text, says", [
    ("", "not valid JSON"),
    ("[" * 10_000, "not valid JSON"),
    ('{"schema": NaN}', "NaN is not a number a record holds"),
    ("[]", "document: must be a JSON object"),
    (" " * (1 << 15), "over 16384 bytes"),
], ids=["empty", "deep", "nan", "array", "huge"])
def test_text_that_is_no_record_is_refused(text, says):
    assert says in refusal(text)


@pytest.mark.parametrize("path, value, says", [
    (("schema",), "rtctl.gains/1", "schema: 'rtctl.gains/1', not 'rtctl.commissioning/1'"),
    (("cart", "sign"), 0, "cart.sign: must be +1 or -1, not 0"),
    (("cart", "sign"), True, "cart.sign: must be +1 or -1, not True"),
    (("stick", "zero_counts"), 1.5, "stick.zero_counts: must be an integer"),
    (("cart", "m_per_count"), -1.0, "cart.m_per_count: must be a number in (0, 0.1] m"),
    (("cart", "end_stops_counts"), [1], "cart.end_stops_counts: must be [counts, counts]"),
    (("devices", "drive", "identity"), [1, 2], "devices.drive.identity: must be 3 or 4"),
    (("devices", "drive", "node_id"), 128, "devices.drive.node_id: must be an integer in 1..127"),
    (("drive_scaling", "feed"), [5000, 0], "drive_scaling.feed: must be an integer in 1.."),
    (("breakaway",), {"positive_Nm": 1.0}, "breakaway: keys ['positive_Nm']; a record has"),
    (("rig",), "x" * 101, "rig: must be a string of at most 100 characters"),
])
def test_a_bad_field_is_refused_by_name(path, value, says):
    doc = copy.deepcopy(DOC)
    node = doc
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    assert says in refusal(sealed(doc))


HUGE = "1" * 5000  # Python's int() would take it; printing it raises "Exceeds the limit"


@pytest.mark.parametrize("path, value, says", [
    (("cart", "m_per_count"), 0.0, "cart.m_per_count: must be a number in (0, 0.1] m, not 0.0"),
    (("cart", "m_per_count"), 0, "cart.m_per_count: must be a number in (0, 0.1] m, not 0"),
    (("cart", "m_per_count"), -0.0, "cart.m_per_count: must be a number in (0, 0.1] m"),
    (("cart", "m_per_count"), 1e308, "cart.m_per_count: must be a number in (0, 0.1] m"),
    (("cart", "m_per_count"), "NaN", "json: NaN is not a number a record holds"),
    (("cart", "m_per_count"), "-Infinity", "json: -Infinity is not a number a record holds"),
    (("cart", "m_per_count"), "1e999", "cart.m_per_count: must be a number in (0, 0.1] m, not inf"),
    (("cart", "m_per_count"), HUGE, "json: an integer of 5000 digits is not a number"),
    (("cart", "zero_counts"), "-" + HUGE, "json: an integer of 5000 digits is not a number"),
    (("cart", "travel_m"), 0.0, "cart.travel_m: must be a number in (0, 10] m, not 0.0"),
    (("cart", "travel_m"), 1e6, "cart.travel_m: must be a number in (0, 10] m"),
    (("cart", "zero_counts"), 1 << 31, "cart.zero_counts: must be an integer in"),
    (("stick", "counts_per_rev"), 0, "stick.counts_per_rev: must be an integer in 1..4294967295"),
    (("stick", "noise_rms_counts"), -1.0, "stick.noise_rms_counts: must be a number in [0, 1e+06]"),
    (("stick", "span_counts"), -1, "stick.span_counts: must be an integer in 0..4294967295"),
    (("breakaway", "positive_Nm"), 1e300, "breakaway.positive_Nm: must be a number in [0, 100]"),
    (("breakaway", "negative_Nm"), -0.1, "breakaway.negative_Nm: must be a number in [0, 100] N*m"),
], ids=lambda v: ".".join(v) if isinstance(v, tuple) else repr(v)[:12])
def test_a_measured_value_out_of_its_range_is_refused_by_name(path, value, says):
    """Reproduces issue 27: `cart.m_per_count` = 0 (sealed) was taken, so `arm` succeeded and
    the loop died dividing by it; 1e308, inf and integers of thousands of digits (a
    ValueError from int(), not a JSONDecodeError) crashed or passed. Each is one line
    naming the field. A string `value` stands for itself in the JSON text."""
    doc = copy.deepcopy(DOC)
    doc[path[0]][path[1]] = "@" if isinstance(value, str) else value
    text = sealed(doc)
    if isinstance(value, str):  # not JSON json.dumps writes: put in after the seal
        text = text.replace('"@"', value)
    assert says in refusal(text)


def test_a_record_edited_by_hand_is_refused_by_its_hash():
    doc = copy.deepcopy(DOC)
    doc["cart"]["zero_counts"] = 0
    assert "sha256: does not match the content (edited by hand?)" in refusal(json.dumps(doc))


def test_a_fifo_or_a_device_is_refused_without_hanging(tmp_path):
    fifo = tmp_path / "rec.json"
    os.mkfifo(fifo)
    with pytest.raises(RecordError, match="not a regular file: a FIFO"):
        commissioning.load(fifo)
    with pytest.raises(RecordError, match="not a regular file: a character device"):
        commissioning.load("/dev/zero")


def leaves(doc, path=()):
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from leaves(v, (*path, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from leaves(v, (*path, i))
    else:
        yield path


LEAVES = [p for p in leaves(DOC) if p != ("sha256",)]
JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-(1 << 70), 1 << 70)
    | st.floats(allow_nan=False) | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner,
                                                                  max_size=3),
    max_leaves=5)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(LEAVES), JSON_VALUES), min_size=1, max_size=3))
def test_a_mutated_record_reads_as_a_record_or_is_refused_by_field(mutations):
    doc = copy.deepcopy(DOC)
    for path, value in mutations:
        node = doc
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
    try:
        text = sealed(doc)
    except (ValueError, OverflowError):  # inf: not JSON the record can hold
        return
    try:
        record = commissioning.parse(text, "rec.json")
    except RecordError as exc:
        assert str(exc).startswith("rec.json: ")
        return
    assert isinstance(record, Record)
    assert record.cart is None or record.cart.sign in (-1, 1)


def stored_with(state_dir, path, value):
    """A store whose current record has `value` at `path`, its hash made right."""
    store = CommissioningStore(state_dir / "commissioning")
    file = store.path_of(store.add(RECORD))
    doc = copy.deepcopy(DOC)
    doc[path[0]][path[1]] = value
    file.write_text(sealed(doc))
    return file


def test_commission_show_names_a_value_out_of_range_and_exits_3(tmp_path, capsys):
    """Reproduces issue 27: `rtctl commission show` on a record with cart.m_per_count = 0
    exited 70 (ZeroDivisionError in its advice). Now: exit 3, the file and field named."""
    from rtctl.apps.cli import main
    from rtctl.errors import ExitStatus

    from ..conftest import ROOT

    file = stored_with(tmp_path / "state", ("cart", "m_per_count"), 0.0)
    status = main(["commission", "show", "--config", str(ROOT / "configs" / "sim.toml"),
                   "--state-dir", str(tmp_path / "state")])
    err = capsys.readouterr().err
    assert status == ExitStatus.BAD_INPUT, err
    assert f"{file}: cart.m_per_count: must be a number in (0, 0.1] m, not 0.0" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_a_current_record_out_of_range_is_a_reason_not_a_crash(rig_factory, tmp_path):
    """Reproduces issue 27: with cart.m_per_count = 0 in a sealed record, `arm` was accepted
    and the loop died with ZeroDivisionError. Now the daemon starts, refuses to arm, and
    names the file and the field."""
    file = stored_with(tmp_path / "state", ("cart", "m_per_count"), 0.0)
    rig = rig_factory(commissioning={"required": True})
    reply = rig.request("arm")
    assert not reply["ok"]
    assert f"{file}: cart.m_per_count: must be a number in (0, 0.1] m" in reply["error"]
    assert rig.loop.sup.mode.name != "FAULT"


def test_a_damaged_current_record_leaves_the_daemon_up_and_arm_refused(rig_factory, tmp_path):
    store = CommissioningStore(tmp_path / "state" / "commissioning")
    version = store.add(RECORD)
    path = store.path_of(version)
    path.write_text(path.read_text().replace('"zero_counts": -5000', '"zero_counts": 0'))
    rig = rig_factory(commissioning={"required": True})
    reply = rig.request("arm")
    assert not reply["ok"]
    assert f"{path}: sha256: does not match the content" in reply["error"]
    assert "run `rtctl commission" in reply["error"]
    assert path.read_text().count('"zero_counts": 0') == 1  # the store is as it was


def sim_cfg(**plant):
    from rtctl.config import load_config

    from ..conftest import ROOT

    cfg = load_config(ROOT / "configs" / "sim.toml")
    return dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, **plant))


def test_a_record_whose_scale_disagrees_with_pitch_over_feed_is_refused_naming_both():
    """Reproduces issue 27: a record made at pitch 0.02 m (4 um per count over the feed
    constant 5000) was used silently with ballscrew_pitch_m_per_rev = 0.04 (8 um)."""
    assert RECORD.config_problems(sim_cfg()) == []
    problems = RECORD.config_problems(sim_cfg(ballscrew_pitch_m_per_rev=0.04))
    assert problems == ["its cart.m_per_count is 4e-06 m, but [plant] ballscrew_pitch_m_per_rev"
                        " = 0.04 m over the drive's feed constant 0x6092 (5000 counts) is "
                        "8e-06 m per count"]
    # Within the tolerance: the same float, give or take its last bits.
    assert RECORD.config_problems(sim_cfg(ballscrew_pitch_m_per_rev=0.02 * (1 + 1e-9))) == []


def test_a_record_of_another_rig_name_is_refused():
    """Reproduces issue 27: a record's `rig` was never compared with the config's [rig]."""
    cfg = sim_cfg()
    other = dataclasses.replace(cfg, rig=dataclasses.replace(cfg.rig, name="bench-2"))
    assert RECORD.config_problems(other) == ["it was measured on the rig 'sim'; [rig] name = "
                                             "'bench-2'"]


def test_commission_show_says_the_record_disagrees_with_the_pitch(tmp_path, capsys):
    """Reproduces issue 27: `rtctl commission show` printed a record made at another pitch
    as good (exit 0). It now prints the start-up check and exits 1."""
    from rtctl.apps.cli import main

    store = CommissioningStore(tmp_path / "state" / "commissioning")
    store.add(RECORD)
    config = tmp_path / "rig.toml"
    config.write_text('[rig]\nname = "sim"\n[plant]\nballscrew_pitch_m_per_rev = 0.04\n')
    status = main(["commission", "show", "--config", str(config),
                   "--state-dir", str(tmp_path / "state")])
    out = capsys.readouterr().out
    assert status == 1, out
    assert ("not for this config, the daemon will not use it: its cart.m_per_count is 4e-06 m,"
            " but [plant] ballscrew_pitch_m_per_rev = 0.04 m over the drive's feed constant "
            "0x6092 (5000 counts) is 8e-06 m per count") in out


def test_the_daemon_refuses_a_record_made_at_another_pitch(rig_factory, tmp_path):
    """Reproduces issue 27: a record of these very devices, made at pitch 0.02 m, was used
    (and arm allowed) under ballscrew_pitch_m_per_rev = 0.04. Now arm is refused naming
    both values; at 0.02 m the same record is used."""
    first = rig_factory(commissioning={"required": True})
    seen = first.daemon.devices.seen
    first.close()
    scale = 0.02 / float(seen.scaling.feed or 10000)  # configs/sim.toml's pitch and feed
    record = dataclasses.replace(RECORD, drive=seen.drive, encoder=seen.encoder,
                                 scaling=seen.scaling,
                                 cart=dataclasses.replace(RECORD.cart, m_per_count=scale),
                                 stick=dataclasses.replace(RECORD.stick, counts_per_rev=10000))
    CommissioningStore(tmp_path / "state" / "commissioning").add(record)
    rig = rig_factory(commissioning={"required": True}, plant={"ballscrew_pitch_m_per_rev": 0.04})
    reply = rig.request("arm")
    assert not reply["ok"]
    assert (f"its cart.m_per_count is {scale:.6g} m, but [plant] ballscrew_pitch_m_per_rev = "
            "0.04 m over") in reply["error"], reply["error"]
    rig.close()
    good = rig_factory(commissioning={"required": True})
    assert good.daemon.commissioning_status.startswith("version 1: "), \
        good.daemon.commissioning_status
