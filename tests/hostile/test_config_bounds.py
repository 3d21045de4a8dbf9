"""Every bound a config table declares (rtctl/config/schema.py), tried from a file: a value
just past it is refused naming the file, the table, the key, its unit and the bound; the
value at a closed bound is taken. Generated from the declarations, so a key added with a
bound is tried too."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import pytest

from rtctl.config import ConfigError, RigConfig, load_config
from rtctl.config.rules import Allowed, Table, unit_of

from ..conftest import ROOT

BASE = tomllib.loads((ROOT / "configs/sim.toml").read_text())


def declared() -> list[tuple[str, str, type, Allowed]]:
    """(table, key, type, rule) of every number or choice key with a rule."""
    out = []
    for top in dataclasses.fields(RigConfig):
        cls = top.type if isinstance(top.type, type) else None
        cls = cls or type(getattr(RigConfig(), top.name))
        if not issubclass(cls, Table):
            continue
        for f in dataclasses.fields(cls):
            rule = f.metadata.get("allowed", cls.NUMBERS)
            default = getattr(cls(), f.name)
            if rule is None or isinstance(default, bool):
                continue
            if rule.one_of or isinstance(default, int | float):
                out.append((top.name, f.name, type(default), rule))
    return out


def past(kind: type, rule: Allowed) -> list:
    """Values just outside the rule, of the key's own type."""
    if rule.one_of:
        return ["not-one-of-them" if kind is str else 12345]
    step = (lambda v: 1) if kind is int else (lambda v: max(abs(v) * 1e-3, 1e-9))
    out = []
    if rule.above is not None:
        out.append(kind(rule.above))
    if rule.least is not None:
        out.append(rule.least - step(rule.least))
    if rule.most is not None:
        out.append(rule.most + step(rule.most))
    if rule.below is not None:
        out.append(kind(rule.below))
    return out


CASES = [(t, k, v, r) for t, k, kind, r in declared() for v in past(kind, r)]


def write(tmp: Path, table: str, key: str, value) -> Path:
    doc = {t: dict(v) for t, v in BASE.items() if isinstance(v, dict)}
    doc.setdefault(table, {})[key] = value
    lines = []
    for t, keys in doc.items():
        lines.append(f"[{t}]")
        for k, v in keys.items():
            lines.append(f"{k} = {_toml(v)}")
    path = tmp / "bounds.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return repr(v).replace("'", '"')
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return repr(v)


def test_every_table_declares_its_bounds_and_the_cases_cover_them():
    tables = {t for t, *_ in CASES}
    assert {"plant", "control", "bus", "sensors", "commissioning", "supervisor", "loop",
            "estimator", "telemetry", "sim", "drive", "encoder", "platform"} <= tables
    assert len(CASES) > 60


@pytest.mark.parametrize(("table", "key", "value", "rule"), CASES,
                         ids=[f"{t}.{k}={v!r}" for t, k, v, _ in CASES])
def test_a_value_past_a_declared_bound_is_refused_naming_key_unit_and_bound(
        tmp_path, table, key, value, rule):
    path = write(tmp_path, table, key, value)
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    text = str(exc.value)
    unit = "" if rule.one_of else unit_of(key)
    assert str(path) in text and f"[{table}] {key} must be {rule.text()}" in text, text
    assert (f" {unit}, got" in text) if unit else ", got" in text


EDGES = [(t, k, kind(e), r) for t, k, kind, r in declared() if not r.one_of
         for e in (r.least, r.most) if e is not None]


@pytest.mark.parametrize(("table", "key", "value", "rule"), EDGES,
                         ids=[f"{t}.{k}={v!r}" for t, k, v, _ in EDGES])
def test_a_closed_bound_itself_is_taken(tmp_path, table, key, value, rule):
    """From a file: the edge loads, or is refused by another rule (node ids that must
    differ), never by its own bound."""
    try:
        cfg = load_config(write(tmp_path, table, key, value))
    except ConfigError as exc:
        assert f"[{table}] {key} must be {rule.text()}" not in str(exc), str(exc)
    else:
        assert getattr(getattr(cfg, table), key) == value
