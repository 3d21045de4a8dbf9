"""How a config table declares what its keys may hold (`Allowed`, `allowed`, `Table`), and
the refusal worded from that declaration: the file's table, the key, its unit and bound."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

from rtctl.errors import RtctlError


class ConfigError(RtctlError, ValueError):
    """A configuration file or value that cannot be used; the message names where."""


# Units of the key suffixes, longest first: messages and the defaults line show them.
_UNITS = sorted({"_m": "m", "_s": "s", "_ms": "ms", "_us": "us", "_hz": "Hz", "_Nm": "N*m",
                 "_mNm": "mN*m", "_kg": "kg", "_mps2": "m/s^2", "_mps": "m/s", "_rad": "rad",
                 "_radps": "rad/s", "_mb": "MiB", "_kb": "KiB", "_m_per_rev": "m/rev",
                 "_counts": "counts", "_counts_per_rev": "counts/rev",
                 "_Nm_per_radps": "N*m/(rad/s)",
                 "_Nm_per_s": "N*m/s", "_N": "N", "_N_per_mps": "N/(m/s)"}.items(),
               key=lambda kv: -len(kv[0]))


def unit_of(key: str) -> str:
    return next((u for suffix, u in _UNITS if key.endswith(suffix)), "")


@dataclass(frozen=True)
class Allowed:
    """What a key may hold, declared on its field (`allowed`) or for a whole table
    (`Table.NUMBERS`); `Table` checks it and words the refusal from it."""

    above: float | None = None  # strictly
    least: float | None = None
    most: float | None = None
    below: float | None = None  # strictly
    one_of: tuple[Any, ...] = ()
    why: str = ""  # said after the refusal: what the bound protects

    def holds(self, value: Any) -> bool:
        if self.one_of:
            return value in self.one_of
        if not is_number(value):
            return True  # _build refuses a wrong type, naming the type
        return (math.isfinite(value)
                and (self.above is None or value > self.above)
                and (self.least is None or value >= self.least)
                and (self.most is None or value <= self.most)
                and (self.below is None or value < self.below))

    def text(self) -> str:
        """"> 0", "in (0, 1]", "one of 'loop', 'bcm'"."""
        if self.one_of:
            return "one of " + ", ".join(repr(getattr(v, "value", v)) for v in self.one_of)
        low = ("(", self.above) if self.above is not None else ("[", self.least)
        high = (")", self.below) if self.below is not None else ("]", self.most)
        if low[1] is not None and high[1] is not None:
            return f"in {low[0]}{_shown(low[1])}, {_shown(high[1])}{high[0]}"
        if low[1] is not None:
            return f"{'>' if low[0] == '(' else '>='} {_shown(low[1])}"
        return f"{'<' if high[0] == ')' else '<='} {_shown(high[1])}"

    def refusal(self, table: str, key: str, value: Any) -> str:
        unit = "" if self.one_of else unit_of(key)
        return (f"[{table}] {key} must be {self.text()}{' ' + unit if unit else ''}, got "
                f"{_shown(value)}" + (f" ({self.why})" if self.why else ""))


def allowed(default: Any, **bounds: Any) -> Any:
    """A field whose values are bounded: `x: float = allowed(1.0, above=0, why="...")`."""
    return field(default=default, metadata={"allowed": Allowed(**bounds)})


def _shown(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    return str(value) if isinstance(value, int) else repr(value)


def is_number(value: Any) -> bool:
    """A TOML number: int or float, not a bool (which Python counts as an int)."""
    return isinstance(value, int | float) and not isinstance(value, bool)


POSITIVE = Allowed(above=0)
NOT_NEGATIVE = {"least": 0}
NODE_ID = {"least": 1, "most": 127, "why": "a CANopen node id"}
UNSIGNED32 = {"least": 0, "most": 0xFFFFFFFF, "why": "an UNSIGNED32 of 0x1018"}
REVISION = {"least": -1, "most": 0xFFFFFFFF, "why": "-1 for any, else 0x1018:03's UNSIGNED32"}
SCALE = {"least": 0.1, "most": 10}


class Table:
    """A config table: each number key is checked once built, against its field's declared
    `Allowed`, else the table's `NUMBERS` (None: unchecked). Cross-key rules follow in a
    subclass's `__post_init__`, after this one's."""

    NAME: ClassVar[str]
    NUMBERS: ClassVar[Allowed | None] = None

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            rule, value = f.metadata.get("allowed", self.NUMBERS), getattr(self, f.name)
            if rule is not None and not isinstance(value, bool) and not rule.holds(value):
                raise ConfigError(rule.refusal(self.NAME, f.name, value))
