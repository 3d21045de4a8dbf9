"""Reading a rig config: TOML into the schema's tables (unknown keys and wrong types refused,
naming the file, table and key), then the whole config's checks; and what a process says
of the defaults it took."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Collection
from pathlib import Path
from typing import Any, get_type_hints

from rtctl.config.checks import check_config, eds_problem, named_file_problems
from rtctl.config.rules import ConfigError, is_number, unit_of
from rtctl.config.schema import DEFAULT_CONFIG, MAX_CONFIG_BYTES, NOT_KEYS, RigConfig
from rtctl.files import read_bounded


def _default(f: dataclasses.Field) -> Any:
    return f.default_factory() if f.default is dataclasses.MISSING else f.default


def _with_unit(table: str, key: str, value: Any) -> str:
    unit = unit_of(key)
    shown = f"{value:g}" if isinstance(value, float) else repr(value)
    return f"[{table}] {key} = {shown}" + (f" {unit}" if unit else "")


# Keys an older config may still hold, and where they went.
MOVED = {("supervisor", "heartbeat_timeout_ms"):
         "[bus] heartbeat_timeout_ms: one timeout for heartbeats both ways"}


def _build(cls: type, table: dict[str, Any], where: str, defaulted: list[tuple[str, str]],
           name_of_table: str = "") -> Any:
    """Build dataclass `cls` from a TOML table, refusing unknown keys and wrong types;
    every key left out is added to `defaulted` as (table, key)."""
    hints = get_type_hints(cls)
    fields = [f for f in dataclasses.fields(cls) if f.name not in NOT_KEYS]
    known = {f.name for f in fields}
    unknown = sorted(set(table) - known)
    for key in unknown:
        if (name_of_table, key) in MOVED:
            raise ConfigError(f"{where}: {key} is now {MOVED[name_of_table, key]}")
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {sorted(known)}")
    for f in fields:
        if f.name in table:
            continue
        if dataclasses.is_dataclass(hints[f.name]):
            _build(hints[f.name], {}, f"{where} [{f.name}]", defaulted, f.name)
        else:
            defaulted.append((name_of_table, f.name))
    kwargs: dict[str, Any] = {}
    for name, value in table.items():
        expected = hints[name]
        if dataclasses.is_dataclass(expected):
            if not isinstance(value, dict):
                raise ConfigError(f"{where}: [{name}] must be a table")
            kwargs[name] = _build(expected, value, f"{where} [{name}]", defaulted, name)
        elif expected is float:
            if not is_number(value) or not math.isfinite(value):
                raise ConfigError(f"{where}: {name} must be a finite number, got {value!r}")
            kwargs[name] = float(value)
        elif expected is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"{where}: {name} must be an integer, got {value!r}")
            kwargs[name] = value
        elif expected == tuple[float, ...]:
            if not isinstance(value, list) or not all(
                    is_number(v) and math.isfinite(v) for v in value):
                raise ConfigError(f"{where}: {name} must be a list of finite numbers, got "
                                  f"{value!r}")
            kwargs[name] = tuple(float(v) for v in value)
        elif not isinstance(value, expected):
            raise ConfigError(
                f"{where}: {name} must be {expected.__name__}, got {type(value).__name__}"
            )
        else:
            kwargs[name] = value
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def load_config(path: str | Path | None = None) -> RigConfig:
    """Read a rig config; `None` reads the packaged `configs/rig.toml` (the paper's rig)."""
    path = Path(path) if path is not None else DEFAULT_CONFIG
    raw = read_bounded(path, MAX_CONFIG_BYTES, "a rig config",
                       lambda text: ConfigError(f"{path}: {text}"))
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte offset {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    defaulted: list[tuple[str, str]] = []
    cfg = _build(RigConfig, data, str(path), defaulted)
    problems = check_config(cfg)
    cfg = dataclasses.replace(cfg, source=str(path.resolve()))
    problems += [p for key in ("drive", "encoder", "sim") if (p := eds_problem(cfg, key))]
    problems += named_file_problems(cfg)
    if problems:
        raise ConfigError(f"{path}: " + "; ".join(problems))
    return dataclasses.replace(cfg, defaulted=tuple(defaulted))


def defaults_line(cfg: RigConfig, unused: Collection[str] = ()) -> str:
    """"config F: defaults used for [loop] spin_us = 200 us, ...": each key the file left
    out that still holds its default, so not one replaced since (--slowdown, --state-dir),
    nor any of the tables `unused` names (the [estimator] a gain file's own stands in for);
    "" when there is none. A process logs it once, at start-up."""
    shown = []
    for table, key in cfg.defaulted:
        params = getattr(cfg, table)
        default = _default(next(f for f in dataclasses.fields(params) if f.name == key))
        if table not in unused and getattr(params, key) == default:
            shown.append(_with_unit(table, key, default))
    return f"config {cfg.source}: defaults used for {', '.join(shown)}" if shown else ""


def set_in_file(cfg: RigConfig, table: str, key: str) -> bool:
    """Whether `[table] key` holds a value of its own: the file's, or one replaced since
    (--slowdown, a test's), not the default of a key the file left out."""
    params = getattr(cfg, table)
    default = _default(next(f for f in dataclasses.fields(params) if f.name == key))
    return (table, key) not in cfg.defaulted or getattr(params, key) != default


def with_slowdown(cfg: RigConfig, slowdown: float | None) -> RigConfig:
    """The config with `--slowdown` in place of [loop] slowdown, if one was given (checked
    like the config's own)."""
    if slowdown is None:
        return cfg
    return dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, slowdown=slowdown))
