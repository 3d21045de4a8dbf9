"""The commissioning record (`rtctl.commissioning/1`): what `rtctl commission` measured on
this rig, versioned in `<state dir>/commissioning/` like the gains (DESIGN.md §11).

It holds the devices it was measured on (node id and identity 0x1018, serial number
included) and the drive's position scaling, then the values: the cart's sign, centre and
travel, the metres per count of 0x6064, the stick's sign and upright zero, and the
breakaway torque both ways. The daemon takes its zeros, signs and scaling in place of
[sensors]' when its devices and scaling are the bus's, and refuses to arm a rig whose
config requires a record without one that is.
"""

from __future__ import annotations

import datetime
import hashlib
import json
from dataclasses import asdict, dataclass, replace
from fractions import Fraction
from pathlib import Path
from typing import Any, NamedTuple

from rtctl.config import RigConfig
from rtctl.driver_setup import driver_units
from rtctl.errors import RtctlError
from rtctl.files import read_bounded, write_atomically
from rtctl.runtime.store import VersionedStore
from rtctl_drivers.cia402 import Scaling
from rtctl_drivers.device import identity_text
from rtctl_drivers.units import Units

SCHEMA = "rtctl.commissioning/1"
MAX_RECORD_BYTES = 1 << 14  # a record is about 1 kB
PARTS = ("cart", "stick", "breakaway")
MAX_INTEGER_DIGITS = 20  # a record's integers are 32-bit: longer is damage, not a count
SCALE_TOLERANCE = 1e-6  # relative: the same pitch over the same feed gives the same float


class Bound(NamedTuple):
    """What a measured value may be; `least` excluded where the value divides."""

    least: float
    most: float
    unit: str = ""
    least_excluded: bool = False

    def holds(self, value: float) -> bool:
        # Written so that NaN fails both comparisons.
        return (self.least < value if self.least_excluded else self.least <= value) and (
            value <= self.most)

    def text(self) -> str:
        return (f"{'(' if self.least_excluded else '['}{self.least:g}, {self.most:g}]"
                + (f" {self.unit}" if self.unit else ""))


INT32 = Bound(-(1 << 31), (1 << 31) - 1, "counts")
# Each measured value's range, by its field: anything outside is a damaged record. The
# ends are generous (any rig this daemon can drive is well inside), not tuned.
BOUNDS: dict[str, Bound] = {
    "cart.zero_counts": INT32,  # 0x6064 is INTEGER32
    "cart.m_per_count": Bound(0.0, 0.1, "m", least_excluded=True),  # at most a pitch
    "cart.travel_m": Bound(0.0, 10.0, "m", least_excluded=True),
    "cart.end_stops_counts": INT32,
    "stick.zero_counts": Bound(-(1 << 31), (1 << 32) - 1, "counts"),  # signed or not
    "stick.counts_per_rev": Bound(1, (1 << 32) - 1, "counts"),  # 0x6001 UNSIGNED32
    "stick.noise_rms_counts": Bound(0.0, 1e6, "counts"),
    "stick.span_counts": Bound(0, (1 << 32) - 1, "counts"),
    "breakaway.positive_Nm": Bound(0.0, 100.0, "N*m"),
    "breakaway.negative_Nm": Bound(0.0, 100.0, "N*m"),
}


class RecordError(RtctlError, ValueError):
    """A commissioning record that cannot be used; the message names the file and field."""


@dataclass(frozen=True)
class DeviceId:
    node_id: int
    identity: tuple[int, ...]  # 0x1018: vendor id, product code, revision[, serial number]

    def describe(self) -> str:
        return f"node {self.node_id}, " + identity_text(list(self.identity)) + (
            f", serial number 0x{self.identity[3]:08X}" if len(self.identity) > 3 else "")


@dataclass(frozen=True)
class SeenRig:
    """The devices on the bus as start-up found them, and the drive's factor group."""

    drive: DeviceId
    encoder: DeviceId
    scaling: Scaling


def counts_per_rev(scaling: Scaling, cfg: RigConfig) -> tuple[float, str]:
    """0x6064's counts per turn of the ballscrew, and where that comes from: the drive's
    feed constant 0x6092, or [sensors] cart_counts_per_rev for a drive without one."""
    if scaling.feed is not None:
        return float(scaling.feed), f"the drive's feed constant 0x6092 ({scaling.feed} counts)"
    per_rev = cfg.sensors.cart_counts_per_rev
    return float(per_rev), f"[sensors] cart_counts_per_rev = {per_rev} (the drive has no 0x6092)"


def metres_per_count(scaling: Scaling, cfg: RigConfig) -> float:
    """0x6064's unit: [plant] ballscrew_pitch_m_per_rev over `counts_per_rev`."""
    return cfg.plant.ballscrew_pitch_m_per_rev / counts_per_rev(scaling, cfg)[0]


@dataclass(frozen=True)
class Cart:
    sign: int  # +1: 0x6064 counts up as positive torque moves the cart
    zero_counts: int  # 0x6064 at the centre between the end stops
    m_per_count: float  # of 0x6064: the ballscrew's pitch over the drive's feed constant
    travel_m: float  # between the end stops
    end_stops_counts: tuple[int, int]  # 0x6064 at the one and at the other


@dataclass(frozen=True)
class Stick:
    sign: int  # +1: 0x6004 counts up as the stick's top tilts toward +x
    zero_counts: int  # 0x6004 upright
    counts_per_rev: int  # 0x6001 when it was measured
    noise_rms_counts: float  # held still for [commissioning] stick_hold_s
    span_counts: int


@dataclass(frozen=True)
class Breakaway:
    positive_Nm: float  # the torque at which the cart began to move, each way
    negative_Nm: float

    @property
    def deadzone_Nm(self) -> float:
        """The paper's δ as this rig has it (its deadzone plus Coulomb friction): the
        larger of the two, for `[plant] deadzone_Nm`."""
        return max(self.positive_Nm, self.negative_Nm)


@dataclass(frozen=True)
class Record:
    date: str  # ISO 8601, UTC
    rig: str
    drive: DeviceId
    encoder: DeviceId
    scaling: Scaling
    cart: Cart | None = None
    stick: Stick | None = None
    breakaway: Breakaway | None = None

    @staticmethod
    def new(cfg: RigConfig, seen: SeenRig) -> Record:
        now = datetime.datetime.now(datetime.UTC).replace(microsecond=0).isoformat()
        return Record(now, cfg.rig.name, seen.drive, seen.encoder, seen.scaling)

    def missing(self) -> list[str]:
        return [p for p in PARTS if getattr(self, p) is None]

    def problems(self, seen: SeenRig, cfg: RigConfig) -> list[str]:
        """Why this record is not for the rig start-up found, or is incomplete; []: it is."""
        out = []
        for label, have, now in (("drive", self.drive, seen.drive),
                                 ("stick encoder", self.encoder, seen.encoder)):
            if have != now:
                out.append(f"it was measured on the {label} {have.describe()}; the bus has "
                           f"{now.describe()}")
        if self.scaling != seen.scaling:
            out.append(f"the drive's position scaling was {self.scaling.describe() or 'none'}"
                       f"; it is now {seen.scaling.describe() or 'none'}")
        out += self.config_problems(cfg)
        if missing := self.missing():
            out.append("it has no " + ", ".join(missing) + " step yet")
        return out

    def config_problems(self, cfg: RigConfig) -> list[str]:
        """Where this record contradicts the config (no bus needed: `commission show` says
        the same as start-up); []: it does not."""
        out = []
        if self.rig != cfg.rig.name:
            out.append(f"it was measured on the rig {self.rig!r}; [rig] name = {cfg.rig.name!r}")
        if (c := self.cart) is not None:
            expected = metres_per_count(self.scaling, cfg)
            if not abs(c.m_per_count - expected) <= SCALE_TOLERANCE * expected:
                out.append(f"its cart.m_per_count is {c.m_per_count:.6g} m, but [plant] "
                           f"ballscrew_pitch_m_per_rev = {cfg.plant.ballscrew_pitch_m_per_rev:g}"
                           f" m over {counts_per_rev(self.scaling, cfg)[1]} is "
                           f"{expected:.6g} m per count")
        if self.stick is not None and self.stick.counts_per_rev != cfg.sensors.stick_counts_per_rev:
            out.append(f"its stick zero is in counts of {self.stick.counts_per_rev} per "
                       f"revolution; [sensors] stick_counts_per_rev = "
                       f"{cfg.sensors.stick_counts_per_rev}")
        return out

    def units(self, cfg: RigConfig) -> Units:
        """Counts ↔ SI as measured: [sensors] for what commissioning does not measure."""
        assert self.cart is not None and self.stick is not None
        base = driver_units(cfg.sensors, cfg.plant)
        return replace(base, cart_m_per_count=self.cart.m_per_count, cart_sign=self.cart.sign,
                       cart_zero_counts=self.cart.zero_counts, stick_sign=self.stick.sign,
                       stick_zero_counts=self.stick.zero_counts)

    def summary(self) -> str:
        parts = [f"{self.date}, rig {self.rig!r}"]
        if c := self.cart:
            parts.append(f"cart sign {c.sign:+d}, centre {c.zero_counts} counts, travel "
                         f"{c.travel_m:.4f} m, {c.m_per_count * 1e6:.4g} um per count")
        if s := self.stick:
            parts.append(f"stick sign {s.sign:+d}, upright {s.zero_counts} counts (noise "
                         f"{s.noise_rms_counts:.2f} counts rms)")
        if b := self.breakaway:
            parts.append(f"breakaway +{b.positive_Nm:.4f} / -{b.negative_Nm:.4f} N*m")
        return "; ".join(parts)

    # -- the file --------------------------------------------------------------------------
    def to_document(self) -> dict[str, Any]:
        doc: dict[str, Any] = {"schema": SCHEMA, "date": self.date, "rig": self.rig,
                               "devices": {"drive": _device_doc(self.drive),
                                           "encoder": _device_doc(self.encoder)},
                               "drive_scaling": {
                                   k: None if v is None else [v.numerator, v.denominator]
                                   for k, v in asdict(self.scaling).items()}}
        for part in PARTS:
            value = getattr(self, part)
            doc[part] = None if value is None else asdict(value)
        return doc

    def dumps(self) -> str:
        doc = self.to_document()
        body = json.dumps(doc, sort_keys=True, separators=(",", ":"), allow_nan=False)
        doc["sha256"] = hashlib.sha256(body.encode()).hexdigest()
        return json.dumps(doc, indent=2, allow_nan=False) + "\n"


def _device_doc(d: DeviceId) -> dict[str, Any]:
    return {"node_id": d.node_id, "identity": list(d.identity)}


# -- reading a record, strictly ------------------------------------------------------------
def parse(text: str, source: str) -> Record:
    """A record from its text; a `RecordError` naming the field for anything else."""
    if len(text) > MAX_RECORD_BYTES:
        raise RecordError(f"{source}: over {MAX_RECORD_BYTES} bytes: not a commissioning record")
    try:
        doc = json.loads(text, parse_int=lambda digits: _integer(source, digits),
                         parse_constant=lambda c: _refuse(source, "json", f"{c} is not "
                                                          "a number a record holds"))
    except (json.JSONDecodeError, RecursionError) as exc:
        raise RecordError(f"{source}: not valid JSON: {exc}") from None
    r = _Reader(source)
    doc = r.table(doc, "document", {"schema", "date", "rig", "devices", "drive_scaling",
                                    *PARTS, "sha256"})
    if doc["schema"] != SCHEMA:
        raise RecordError(f"{source}: schema: {doc['schema']!r}, not {SCHEMA!r}")
    devices = r.table(doc["devices"], "devices", {"drive", "encoder"})
    scaling = r.table(doc["drive_scaling"], "drive_scaling",
                      {"encoder_resolution", "gear_ratio", "feed"})
    record = Record(
        date=r.text(doc["date"], "date"), rig=r.text(doc["rig"], "rig"),
        drive=r.device(devices["drive"], "devices.drive"),
        encoder=r.device(devices["encoder"], "devices.encoder"),
        scaling=Scaling(*(r.ratio(scaling[k], f"drive_scaling.{k}")
                          for k in ("encoder_resolution", "gear_ratio", "feed"))),
        cart=r.part(doc["cart"], "cart", Cart), stick=r.part(doc["stick"], "stick", Stick),
        breakaway=r.part(doc["breakaway"], "breakaway", Breakaway))
    if json.loads(record.dumps())["sha256"] != doc["sha256"]:
        raise RecordError(f"{source}: sha256: does not match the content (edited by hand?); "
                          "run `rtctl commission` again rather than edit a record")
    return record


def _refuse(source: str, where: str, text: str) -> Any:
    raise RecordError(f"{source}: {where}: {text}")


def _integer(source: str, digits: str) -> int:
    """A JSON integer, refused before int() when too long: Python will not even print one
    of 4300 digits."""
    if len(digits.lstrip("-")) > MAX_INTEGER_DIGITS:
        _refuse(source, "json", f"an integer of {len(digits.lstrip('-'))} digits is not a "
                "number a record holds")
    return int(digits)


class _Reader:
    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, where: str, text: str) -> RecordError:
        return RecordError(f"{self.source}: {where}: {text}")

    def table(self, value: Any, where: str, keys: set[str]) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise self.fail(where, "must be a JSON object")
        if set(value) != keys:
            raise self.fail(where, f"keys {sorted(value)}; a record has {sorted(keys)}")
        return value

    def text(self, value: Any, where: str) -> str:
        if not isinstance(value, str) or len(value) > 100:
            raise self.fail(where, "must be a string of at most 100 characters")
        return value

    def integer(self, value: Any, where: str, lo: int, hi: int) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            raise self.fail(where, f"must be an integer in {lo}..{hi}, not {value!r}")
        return value

    def counts(self, value: Any, where: str) -> int:
        bound = BOUNDS[where]
        return self.integer(value, where, int(bound.least), int(bound.most))

    def number(self, value: Any, where: str, bound: Bound) -> float:
        if (isinstance(value, bool) or not isinstance(value, int | float)
                or not bound.holds(value)):
            raise self.fail(where, f"must be a number in {bound.text()}, not {value!r}")
        return float(value)

    def device(self, value: Any, where: str) -> DeviceId:
        d = self.table(value, where, {"node_id", "identity"})
        ident = d["identity"]
        if not isinstance(ident, list) or len(ident) not in (3, 4):
            raise self.fail(f"{where}.identity", "must be 3 or 4 UNSIGNED32 (0x1018)")
        return DeviceId(self.integer(d["node_id"], f"{where}.node_id", 1, 127),
                        tuple(self.integer(v, f"{where}.identity", 0, 0xFFFFFFFF)
                              for v in ident))

    def ratio(self, value: Any, where: str) -> Fraction | None:
        if value is None:
            return None
        if not isinstance(value, list) or len(value) != 2:
            raise self.fail(where, "must be null or [numerator, denominator]")
        num, den = (self.integer(v, where, 1, 0xFFFFFFFF) for v in value)
        return Fraction(num, den)

    def part(self, value: Any, where: str, cls: type) -> Any:
        if value is None:
            return None
        fields = cls.__dataclass_fields__
        d = self.table(value, where, set(fields))
        out: dict[str, Any] = {}
        for name, f in fields.items():
            key = f"{where}.{name}"
            if name == "sign":
                if d[name] not in (-1, 1) or isinstance(d[name], bool):
                    raise self.fail(key, f"must be +1 or -1, not {d[name]!r}")
                out[name] = d[name]
            elif f.type == "int":
                out[name] = self.counts(d[name], key)
            elif f.type == "float":
                out[name] = self.number(d[name], key, BOUNDS[key])
            else:  # the end stops: two counts
                v = d[name]
                if not isinstance(v, list) or len(v) != 2:
                    raise self.fail(key, "must be [counts, counts]")
                out[name] = tuple(self.counts(c, key) for c in v)
        return cls(**out)


def load(path: Path) -> Record:
    data = read_bounded(path, MAX_RECORD_BYTES, "a commissioning record (about 1 kB)",
                        lambda text: RecordError(f"{path}: {text}"))
    try:
        return parse(data.decode("utf-8"), str(path))
    except UnicodeDecodeError as exc:
        raise RecordError(f"{path}: not UTF-8 text (byte offset {exc.start})") from None


def save(record: Record, path: Path) -> str:
    """Write atomically (temp file, fsync, rename); returns the content hash."""
    text = record.dumps()
    parse(text, str(path))  # a record that would not read back is refused, not stored
    write_atomically(path, text, lambda why: RecordError(f"{path}: {why}"))
    return json.loads(text)["sha256"]


class CommissioningStore(VersionedStore):
    """`<state dir>/commissioning/`: every record, the newest current."""

    kind = "commissioning store"

    def add(self, record: Record) -> int:
        """Store a record as the next version and make it current."""
        version = self.add_file(record.rig, lambda tmp: save(record, tmp))
        self.activate_version(version)
        return version

    def load(self, version: int) -> Record:
        return load(self.path_of(version))

    def current(self) -> tuple[int, Record] | None:
        version = self.current_version()
        return None if version is None else (version, self.load(version))
