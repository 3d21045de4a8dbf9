"""Hostile configs: each is refused by `load_config` with a ConfigError that names the file,
the table, the key and the unit, or loads; never a traceback, and the drive is never written
a value its object cannot hold (checked again before the first SDO write)."""

from __future__ import annotations

import dataclasses
import tempfile
import tomllib
from pathlib import Path

import can
import canopen
import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rtctl.config import ConfigError, RigConfig, defaults_line, load_config, with_slowdown
from rtctl.driver_setup import drive_setup
from rtctl.sim.service import SIM_CONFIG
from rtctl.sim.simulator import Simulator
from rtctl_drivers.cia402 import Cia402Drive
from rtctl_drivers.device import DeviceError

BASE = tomllib.loads(SIM_CONFIG.read_text())


def write(tmp: Path, **tables: dict) -> Path:
    """configs/sim.toml with these keys set (None: key removed), as a file in `tmp`."""
    doc = {t: dict(v) for t, v in BASE.items()}
    for table, keys in tables.items():
        doc.setdefault(table, {})
        for key, value in keys.items():
            if value is None:
                doc[table].pop(key, None)
            else:
                doc[table][key] = value
    path = tmp / "hostile.toml"
    path.write_text(tomli_w.dumps(doc))
    return path


def refused(path: Path) -> str:
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    text = str(exc.value)
    assert str(path) in text, text
    return text


def test_the_shipped_configs_load():
    for name in ("rig.toml", "sim.toml"):
        assert isinstance(load_config(SIM_CONFIG.parent / name), RigConfig)


def test_track_limits_of_10_m_and_20_m_on_a_015_m_track_are_refused(tmp_path):
    text = refused(write(tmp_path, supervisor={"soft_track_m": 10.0, "hard_track_m": 20.0}))
    assert "[supervisor] hard_track_m = 20 m" in text
    assert "[plant] track_half_length_m = 0.15 m" in text


def test_hard_track_limit_past_a_shorter_configured_track_is_refused(tmp_path):
    text = refused(write(tmp_path, plant={"track_half_length_m": 0.1}))
    assert "hard_track_m = 0.145 m" in text and "track_half_length_m = 0.1 m" in text


def test_stick_angle_limit_of_100_rad_is_refused(tmp_path):
    text = refused(write(tmp_path, supervisor={"stick_angle_rad": 100.0}))
    assert "[supervisor] stick_angle_rad = 100 rad" in text and "pi/2" in text


def test_loop_rate_of_1e6_hz_is_refused_for_the_bus_bitrate(tmp_path):
    text = refused(write(tmp_path, control={"rate_hz": 1e6}))
    assert "[control] rate_hz = 1e+06 Hz" in text and "[bus] bitrate = 1000000 bit/s" in text
    assert "at most 2632 Hz" in text  # 380 bits per cycle + heartbeats at 1 Mbit/s


def test_loop_rate_the_bus_carries_loads(tmp_path):
    assert load_config(write(tmp_path, control={"rate_hz": 2500.0})).control.rate_hz == 2500


def test_torque_limit_beyond_what_0x6072_holds_is_refused(tmp_path):
    text = refused(write(tmp_path, control={"torque_limit_Nm": 1000.0}))
    assert "[control] torque_limit_Nm = 1000 N*m" in text
    assert "0x6072:00 (UNSIGNED16, 0..65535)" in text
    assert "0x6071 (INTEGER16)" in text  # nor could the drive be commanded that much


def test_rpdo_timeout_of_100000_ms_is_refused_naming_the_key(tmp_path):
    text = refused(write(tmp_path, bus={"rpdo_timeout_ms": 100000}))
    assert "[bus] rpdo_timeout_ms = 100000 ms" in text and "0x1400:05 (UNSIGNED16" in text


def test_heartbeat_timeout_above_65535_ms_is_refused_not_spilled_into_the_node_id(tmp_path):
    text = refused(write(tmp_path, bus={"heartbeat_timeout_ms": 65536}))
    assert "[bus] heartbeat_timeout_ms = 65536 ms" in text
    assert "0x1016:01 (a 16-bit field of UNSIGNED32, 0..65535)" in text


def test_heartbeat_timeout_not_above_the_heartbeat_period_is_refused(tmp_path):
    text = refused(write(tmp_path, bus={"heartbeat_ms": 300}))
    assert "[bus] heartbeat_timeout_ms = 300 ms must exceed [bus] heartbeat_ms = 300 ms" in text


def test_an_older_config_s_supervisor_heartbeat_timeout_is_refused_saying_where_it_went(
        tmp_path):
    text = refused(write(tmp_path, supervisor={"heartbeat_timeout_ms": 300}))
    assert "heartbeat_timeout_ms is now [bus] heartbeat_timeout_ms" in text


def test_nan_and_inf_are_refused_naming_the_key(tmp_path):
    for value in (float("nan"), float("inf")):
        assert "rate_hz must be a finite number" in refused(
            write(tmp_path, control={"rate_hz": value}))
        assert "slowdown must be a finite number" in refused(
            write(tmp_path, loop={"slowdown": value}))


def test_missing_keys_are_listed_in_one_line_with_their_units(tmp_path):
    path = write(tmp_path, loop={"read_budget_fraction": None})
    cfg = load_config(path)
    line = defaults_line(cfg)
    assert line.startswith(f"config {path.resolve()}: defaults used for ")
    for item in ("[loop] spin_us = 200 us", "[loop] read_budget_fraction = 0.6",
                 "[plant] track_half_length_m = 0.15 m", "[control] rate_hz = 1000 Hz"):
        assert item in line
    assert "[sim] seed" not in line  # given in the file
    assert ("loop", "read_budget_fraction") in cfg.defaulted


def test_the_defaults_line_leaves_out_what_was_replaced_since_and_unused_tables(tmp_path):
    cfg = load_config(write(tmp_path, loop={"slowdown": None}))
    assert "[loop] slowdown = 1" in defaults_line(cfg)
    line = defaults_line(with_slowdown(cfg, 40.0), unused=("estimator",))
    assert "[loop] slowdown" not in line and "[estimator]" not in line
    assert "[loop] spin_us = 200 us" in line


def test_the_drive_refuses_an_unfit_config_before_writing_any_sdo():
    """A config built in code, past load_config: the drive's own check stops it, and the
    simulated drive's objects are as they were (nothing half-configured)."""
    cfg = load_config(SIM_CONFIG)
    channel = f"rtctl-hostile-cfg-{id(cfg)}"
    cfg = dataclasses.replace(cfg, bus=dataclasses.replace(
        cfg.bus, interface="rtctl_local", channel=channel, rpdo_timeout_ms=100000))
    sim = Simulator(cfg, can.Bus(interface="rtctl_local", channel=channel), lockstep=True).start()
    net = canopen.Network(can.Bus(interface="rtctl_local", channel=channel))
    net.connect()
    try:
        before = {(i, s): sim.drive.get(i, s)
                  for i, s in ((0x6060, 0), (0x1006, 0), (0x1400, 5), (0x6072, 0))}
        with pytest.raises(DeviceError) as exc:
            Cia402Drive(net, cfg.bus.drive_node_id).configure(drive_setup(cfg))
        assert "nothing written" in str(exc.value)
        assert "[bus] rpdo_timeout_ms = 100000 ms" in str(exc.value)
        assert {k: sim.drive.get(*k) for k in before} == before
    finally:
        net.disconnect()
        sim.stop()


# -- hypothesis: mutated configs/sim.toml ---------------------------------------------------
FULL = {t: v for t, v in dataclasses.asdict(load_config(SIM_CONFIG)).items()
        if isinstance(v, dict)}
FULL["sim"]["x0"] = list(FULL["sim"]["x0"])
KEYS = [(t, k) for t, keys in FULL.items() for k in keys]

hostile_values = st.one_of(
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.sampled_from([0, -1, 65535, 65536, 2**32, 2**63 - 1]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-300, 1e300, float("nan"), float("inf"), -1.0]),
    st.booleans(), st.text(max_size=20),
    st.lists(st.floats(allow_nan=True), max_size=6),
    st.dictionaries(st.text(min_size=1, max_size=5), st.integers(), max_size=2),
)
mutation = st.one_of(
    st.tuples(st.just("set"), st.sampled_from(KEYS), hostile_values),
    st.tuples(st.just("scale"), st.sampled_from(KEYS),
              st.sampled_from([-1.0, 0.0, 1e-6, 0.5, 2.0, 10.0, 1e6])),
    st.tuples(st.just("drop key"), st.sampled_from(KEYS), st.none()),
    st.tuples(st.just("drop table"), st.sampled_from(KEYS), st.none()),
)


def mutate(doc: dict, op: str, table: str, key: str, value: object) -> None:
    if op == "drop table":
        doc.pop(table, None)
    elif op == "drop key":
        doc.get(table, {}).pop(key, None)
    elif op == "scale":
        old = doc.get(table, {}).get(key)
        if isinstance(old, int | float) and not isinstance(old, bool):
            doc[table][key] = type(old)(old * value)
    else:
        doc.setdefault(table, {})[key] = value


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(mutation, min_size=1, max_size=4))
def test_load_config_of_mutated_sim_toml_returns_a_config_or_names_the_key(mutations):
    doc = {t: dict(v) for t, v in FULL.items()}
    touched = set()
    for op, (table, key), value in mutations:
        mutate(doc, op, table, key, value)
        touched |= {table} if op == "drop table" else {key}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "mutated.toml"
        path.write_text(tomli_w.dumps(doc))
        try:
            cfg = load_config(path)
        except ConfigError as exc:
            text = str(exc)
            assert text.startswith(str(path)), text
            # Cross checks may name a key that was not touched, but always one that was too.
            assert any(name in text for name in touched), (touched, text)
        else:
            assert isinstance(cfg, RigConfig)


@pytest.mark.parametrize(("keys", "words"), [
    ({"kind": "observer"}, "an observer comes in its gain file"),
    ({"kind": "kalman"}, "[estimator] kind must be one of 'finite_difference', 'filtered', "
                         "got 'kalman'"),
    ({"extra_sensor_noise_counts": -1.0}, "[estimator] extra_sensor_noise_counts must be in"),
    ({"process_noise_scale": 0.0},
     "[estimator] process_noise_scale must be in [1e-06, 1e+06], got 0"),
    ({"cutoff_hz": -50.0}, "[estimator] cutoff_hz must be > 0"),
], ids=["observer", "unknown kind", "negative noise", "zero scale", "negative cutoff"])
def test_bad_estimator_tables_are_refused_naming_the_key(tmp_path, keys, words):
    assert words in refused(write(tmp_path, estimator=keys))


@pytest.mark.parametrize("name", ["a/b", "*", "rig 1", "", "x" * 65, "$(rm -rf)"])
def test_a_rig_name_that_is_not_one_zenoh_key_chunk_is_refused(tmp_path, name):
    text = refused(write(tmp_path, rig={"name": name}))
    assert "[rig] name must be 1 to 64 letters, digits, '-' or '_'" in text and repr(name) in text


@pytest.mark.parametrize(("table", "key"), [("drive", "eds"), ("sim", "drive_eds")])
def test_an_eds_that_is_missing_or_not_an_eds_is_refused_when_the_config_loads(tmp_path, table,
                                                                               key):
    (tmp_path / "notes.eds").write_text("this is not an EDS\n")
    for eds, words in (("none.eds", "No such file"), ("notes.eds", "notes.eds as an EDS/DCF")):
        text = refused(write(tmp_path, **{table: {key: eds}}))
        assert f"[{table}] {key} = {eds!r}: cannot use {tmp_path}/{eds} as an EDS/DCF" in text
        assert words in text, text


@pytest.mark.parametrize(("intervals", "words"), [
    ({"cart_mass_kg": [6.0, 5.0]}, "[plant_intervals] cart_mass_kg must be [low, high] with low"),
    ({"cart_mass_kg": [5.0, 6.0, 7.0]}, "cart_mass_kg must be [low, high]"),
    ({"stick_mass_kg": [0.0, 0.5]}, "stick_mass_kg = [0.0, 0.5]: must be above 0"),
    ({"coulomb_friction_N": [-1.0, 1.0]}, "(or 0, for a friction)"),
    ({"ballscrew_efficiency": [0.8, 1.2]}, "ballscrew_efficiency must lie in (0, 1]"),
    ({"cart_mass_kg": [6.0, 7.0]}, "[plant] cart_mass_kg = 5.73 lies outside [plant_intervals]"),
    ({"gravity_mps2": [9.7, 9.9]}, "unknown key(s) ['gravity_mps2']"),
    ({"cart_mass_kg": "5..6"}, "cart_mass_kg must be a list of finite numbers"),
], ids=["reversed", "three", "zero mass", "negative friction", "efficiency over 1",
        "value outside", "not an interval key", "a string"])
def test_bad_plant_intervals_are_refused_naming_the_key(tmp_path, intervals, words):
    assert words in refused(write(tmp_path, plant_intervals=intervals))


def test_negative_friction_in_plant_is_refused(tmp_path):
    text = refused(write(tmp_path, plant={"viscous_friction_N_per_mps": -2.0}))
    assert "[plant] viscous_friction_N_per_mps must be >= 0 N/(m/s), got " in text
