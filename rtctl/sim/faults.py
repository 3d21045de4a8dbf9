"""Fault injection: timed steps from a scenario file (TOML) or the command line.

A scenario is a list of `[[step]]` tables, each with `at_s` (simulated seconds from start),
`fault` (one of FAULTS) and that fault's parameters:

    [[step]]
    at_s = 2.0
    fault = "drop"        # the encoder's TPDOs
    node = "encoder"
    count = 3             # 1: a single frame, n: a burst, -1: forever

On the command line the same step is `drop@2.0:node=encoder,count=3`; typed into a
running `rtctl sim --faults-from-stdin`, `drop:node=encoder,count=3` (no `@`) is now.
`catch` is the lab's hand: the stick is put back at x0 (or at `theta_rad`) and held until
the drive is next enabled, so one run can trip one interlock after another.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

from rtctl.config import MAX_CONFIG_BYTES, ConfigError
from rtctl.files import read_bounded

NODES = ("encoder", "drive")
PARAMETERS = ("cart_mass_kg", "stick_mass_kg", "stick_half_length_m", "deadzone_Nm",
              "encoder_noise_counts")

class Fault(StrEnum):
    """The faults a step can inject (each one's parameters in FAULTS)."""

    DROP = "drop"
    FREEZE = "freeze"
    JUMP = "jump"
    DELAY = "delay"
    DRIVE_FAULT = "drive_fault"
    DRIVE_SILENT = "drive_silent"
    EMCY = "emcy"
    BUS_SILENCE = "bus_silence"
    PLATFORM_SCALE = "platform_scale"
    PARAMETER = "parameter"
    CATCH = "catch"
    DERATE = "derate"


# fault → {parameter: (type, default)}; a default of None means required.
FAULTS: dict[Fault, dict[str, tuple[type, Any]]] = {
    Fault.DROP: {"node": (str, "encoder"), "count": (int, 1)},
    Fault.FREEZE: {"node": (str, "encoder"), "duration_s": (float, -1.0)},
    Fault.JUMP: {"node": (str, "encoder"), "counts": (int, None), "over_s": (float, 0.0)},
    Fault.DELAY: {"node": (str, "encoder"), "delay_ms": (float, None), "duration_s": (float, -1.0)},
    Fault.DRIVE_FAULT: {"code": (int, 0x2310), "duration_s": (float, 0.0)},
    Fault.DRIVE_SILENT: {"duration_s": (float, -1.0), "frames": (str, "all")},
    Fault.EMCY: {"code": (int, 0x4210), "register": (int, 0x08)},
    Fault.BUS_SILENCE: {"duration_s": (float, -1.0)},
    Fault.PLATFORM_SCALE: {"scale": (float, None)},
    Fault.PARAMETER: {"name": (str, None), "value": (float, None)},
    Fault.CATCH: {"theta_rad": (float, math.nan)},  # NaN: x0's angle
    # The drive's own torque limit falls to torque_Nm (its I²t protection on a hot motor):
    # it applies, and reports in 0x6077, no more than that, whatever 0x6072 says.
    Fault.DERATE: {"torque_Nm": (float, None), "duration_s": (float, -1.0)},
}


@dataclass(frozen=True)
class Step:
    at_s: float
    fault: str
    params: dict[str, Any] = field(default_factory=dict)

    def describe(self) -> str:
        args = ", ".join(f"{k}={v}" for k, v in self.params.items())
        return f"{self.fault}({args})"


def make_step(at_s: Any, fault: Any, params: dict[str, Any], where: str) -> Step:
    if fault not in FAULTS:
        raise ConfigError(f"{where}: unknown fault {fault!r}; known: "
                          + ", ".join(sorted(FAULTS)))
    if isinstance(at_s, bool) or not isinstance(at_s, int | float) or at_s < 0:
        raise ConfigError(f"{where}: at_s must be a time >= 0 s, got {at_s!r}")
    spec = FAULTS[fault]
    unknown = sorted(set(params) - set(spec))
    if unknown:
        raise ConfigError(f"{where}: {fault} takes {sorted(spec)}, not {unknown}")
    out: dict[str, Any] = {}
    for name, (kind, default) in spec.items():
        value = params.get(name, default)
        if value is None:
            raise ConfigError(f"{where}: {fault} needs {name}")
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kind) or isinstance(value, bool):
            raise ConfigError(f"{where}: {fault}.{name} must be {kind.__name__}, got {value!r}")
        out[name] = value
    if "node" in out and out["node"] not in NODES:
        raise ConfigError(f"{where}: node must be one of {NODES}, got {out['node']!r}")
    if fault == Fault.DRIVE_SILENT and out["frames"] not in ("all", "heartbeat"):
        raise ConfigError(f"{where}: drive_silent frames must be 'all' or 'heartbeat'")
    if fault == Fault.DERATE and not (math.isfinite(out["torque_Nm"]) and out["torque_Nm"] >= 0):
        raise ConfigError(f"{where}: derate torque_Nm must be a torque >= 0 N*m")
    if fault == Fault.PARAMETER and out["name"] not in PARAMETERS:
        raise ConfigError(f"{where}: parameter name must be one of {PARAMETERS}")
    return Step(float(at_s), fault, out)


def load_scenario(path: str | Path) -> list[Step]:
    raw = read_bounded(path, MAX_CONFIG_BYTES, "a scenario",
                       lambda why: ConfigError(f"{path}: scenario: {why}"))
    try:
        data = tomllib.loads(raw.decode())
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: a scenario is UTF-8 TOML text") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    unknown = sorted(set(data) - {"step"})
    if unknown:
        raise ConfigError(f"{path}: a scenario holds only [[step]] tables, not {unknown}")
    steps = []
    for i, table in enumerate(data.get("step", [])):
        table = dict(table)
        where = f"{path} step {i + 1}"
        steps.append(make_step(table.pop("at_s", None), table.pop("fault", None), table, where))
    return sorted(steps, key=lambda s: s.at_s)


def parse_step(text: str, where: str | None = None, now: bool = False) -> Step:
    """`FAULT@AT_S[:name=value,...]`, e.g. `drive_fault@1.5:code=0x2310`; with `now`,
    `FAULT[:name=value,...]` too: a step due at once."""
    where = where or f"--fault {text!r}"
    head, _, args = text.partition(":")
    fault, sep, at = head.partition("@")
    if not sep and not now:
        raise ConfigError(f"{where}: expected FAULT@AT_S[:name=value,...]")
    at = at if sep else "0"
    params: dict[str, Any] = {}
    for item in filter(None, args.split(",")):
        name, eq, value = item.partition("=")
        if not eq:
            raise ConfigError(f"{where}: {item!r} is not name=value")
        params[name.strip()] = _value(value.strip())
    return make_step(_value(at), fault.strip(), params, where)


def _value(text: str) -> Any:
    for convert in (lambda s: int(s, 0), float):
        try:
            return convert(text)
        except ValueError:
            continue
    return text
