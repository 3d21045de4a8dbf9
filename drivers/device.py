"""What both device drivers share: SDO access with errors that name the node and object,
PDO map checks, and a watch on the device's heartbeat and EMCY.
"""

from __future__ import annotations

import configparser
import functools
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import canopen
from canopen.objectdictionary import ODArray, ODRecord, ODVariable
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from rtctl_drivers import objects
from rtctl_drivers.canopen_ids import PDO_INVALID
from rtctl_drivers.errors import DriverError

EDS_DIR = Path(__file__).resolve().parent / "eds"
# What canopen's import of an EDS/DCF raises for a file it cannot use.
EDS_ERRORS = (OSError, ValueError, KeyError, SyntaxError, configparser.Error,
              canopen.ObjectDictionaryError)
SDO_TIMEOUT_S = 0.5


class DeviceError(DriverError):
    """A device that is absent or answers wrongly; the message names node, object, value."""


@dataclass(frozen=True)
class Identity:
    """The identity object 0x1018 as the config expects it; `revision` None: any."""

    vendor_id: int
    product_code: int
    revision: int | None
    key: str  # the config keys it comes from: "[drive] vendor_id, product_code, revision"

    def values(self) -> list[int]:
        return [self.vendor_id, self.product_code,
                *([] if self.revision is None else [self.revision])]


IDENTITY_NAMES = ("vendor id", "product code", "revision")


def identity_text(values: list[int]) -> str:
    return ", ".join(f"{n} 0x{v:08X}" for n, v in zip(IDENTITY_NAMES, values, strict=False))


@dataclass(frozen=True)
class Setting:
    """One start-up SDO write that comes from the config: where it goes and which key it is.

    `value` is in the object's unit before rounding; `bits` narrows the field to the low
    bits of the object and `above` fills the rest (0x1016:01: node id << 16 | timeout ms).
    """

    index: int
    sub: int
    value: float
    key: str  # "[bus] rpdo_timeout_ms = 100000 ms": the config key and value it comes from
    bits: int | None = None
    above: int = 0

    @property
    def raw(self) -> int:
        return self.above | round(self.value)


@functools.cache
def _od(eds: str) -> canopen.ObjectDictionary:
    return canopen.import_od(str(EDS_DIR / eds))


def value_range(eds: str, index: int, sub: int = 0) -> tuple[str, int, int]:
    """The integer type of an object in `eds` and the range it holds: ("UNSIGNED16", 0, 65535).
    (Every object the config sets is an integer; struct's lower-case codes are signed.)"""
    obj = _od(eds)[index]
    var = obj if isinstance(obj, ODVariable) else obj[sub]
    st = ODVariable.STRUCT_TYPES[var.data_type]
    bits, signed = 8 * st.size, st.format[-1].islower()
    if signed:
        return f"INTEGER{bits}", -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    return f"UNSIGNED{bits}", 0, (1 << bits) - 1


def out_of_range(eds: str, label: str, settings: Iterable[Setting]) -> list[str]:
    """What of `settings` the device's objects cannot hold, one line each; [] if all fit."""
    problems = []
    for s in settings:
        kind, lo, hi = value_range(eds, s.index, s.sub)
        if s.bits is not None:
            kind, lo, hi = f"a {s.bits}-bit field of {kind}", 0, (1 << s.bits) - 1
        if not lo <= s.value <= hi:
            problems.append(f"{s.key} does not fit {label} 0x{s.index:04X}:{s.sub:02X} "
                            f"({kind}, {lo}..{hi}): it would be {s.value:.6g}")
    return problems


class DeviceWatch:
    """Heartbeat and EMCY of one device, written by canopen's thread, read by the loop.

    The loop only reads plain attributes (no locks on its path); `clock` is the loop's
    own clock (simulated time in lockstep), so heartbeat age means the same in both modes.
    """

    def __init__(self, node: canopen.RemoteNode, clock: Callable[[], float],
                 label: str = "") -> None:
        self.clock = clock
        self.label = label or f"node {node.id}"
        self.last_heartbeat: float | None = None  # s on `clock`
        self.emcy_count = 0  # written by canopen's thread alone
        self.last_emcy = ""  # the newest EMCY, as its code and error register
        node.nmt.add_heartbeat_callback(self._on_heartbeat)
        node.emcy.add_callback(self._on_emcy)

    def _on_heartbeat(self, state: int) -> None:
        self.last_heartbeat = self.clock()

    def _on_emcy(self, err: canopen.emcy.EmcyError) -> None:
        if err.code != 0:  # 0x0000 is "error reset", not an error
            self.last_emcy = (f"EMCY 0x{err.code:04X} (error register 0x{err.register:02X}) "
                              f"from the {self.label}")
            self.emcy_count += 1


class Device:
    """One remote CANopen device, configured by SDO; `label` names it in every error.
    `sdo_timeout_s`: how long an SDO answer may take (wall s; a slowed VM's devices are
    slower by its slowdown)."""

    def __init__(self, network: canopen.Network, node_id: int, eds: str, label: str,
                 sdo_timeout_s: float = SDO_TIMEOUT_S) -> None:
        self.label = label
        self.eds = eds
        self.id = node_id
        self.sdo_timeout_s = sdo_timeout_s
        try:
            self.node = canopen.RemoteNode(node_id, str(EDS_DIR / eds))
        except EDS_ERRORS as exc:
            raise DeviceError(f"{label} (node {node_id}): cannot use its EDS/DCF "
                              f"{EDS_DIR / eds}: {exc}") from None
        self.node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
        network.add_node(self.node)
        self.dcf: list[tuple[int, int, int]] = []  # what `apply_dcf` wrote

    def check(self, settings: list[Setting]) -> None:
        """Refuse the whole configuration before any SDO is written if one value cannot fit."""
        problems = out_of_range(self.eds, self.label, settings)
        if problems:
            raise DeviceError(f"{self.label} (node {self.id}): nothing written: "
                              + "; ".join(problems))

    def where(self, index: int, sub: int = 0) -> str:
        return f"{self.label} (node {self.id}) 0x{index:04X}:{sub:02X}"

    def _var(self, index: int, sub: int):
        obj = self.node.sdo[index]
        return obj[sub] if isinstance(obj, canopen.sdo.base.SdoRecord | canopen.sdo.base.SdoArray) \
            else obj

    def _missing(self, index: int, sub: int) -> DeviceError:
        return DeviceError(f"{self.where(index, sub)}: its EDS/DCF ({self.eds}) has no such "
                           "object, which rtctl needs: is it this device's file?")

    def read(self, index: int, sub: int = 0) -> int:
        try:
            return self._var(index, sub).raw
        except KeyError:
            raise self._missing(index, sub) from None
        except SdoCommunicationError:
            raise DeviceError(f"{self.where(index, sub)}: no SDO answer within "
                              f"{self.sdo_timeout_s:g} s: is the device powered and on the bus?"
                              ) from None
        except SdoAbortedError as exc:
            raise DeviceError(f"{self.where(index, sub)}: read refused: {exc}") from None

    def write(self, index: int, sub: int, value: int) -> None:
        try:
            self._var(index, sub).raw = value
        except KeyError:
            raise self._missing(index, sub) from None
        except SdoCommunicationError:
            raise DeviceError(f"{self.where(index, sub)}: no SDO answer to a write of {value} "
                              f"within {self.sdo_timeout_s:g} s") from None
        except SdoAbortedError as exc:
            raise DeviceError(f"{self.where(index, sub)}: write of {value} (0x{value:X}) "
                              f"refused: {exc}") from None

    def ensure(self, index: int, sub: int, value: int) -> None:
        """Write the value, then read it back: a device that does not keep it is an error."""
        self.write(index, sub, value)
        back = self.read(index, sub)
        if back != value:
            raise DeviceError(f"{self.where(index, sub)}: wrote {value} but reads back {back}")

    def identity(self) -> list[int]:
        """0x1018 as the device reports it: vendor id, product code, revision and, where its
        EDS has one, serial number."""
        subs = 4 if 4 in self.node.object_dictionary[objects.IDENTITY] else 3
        return [self.read(objects.IDENTITY, sub) for sub in range(1, subs + 1)]

    def check_identity(self, expected: Identity) -> None:
        """Refuse a device that is not the one the config (and its EDS) describe."""
        got = [self.read(objects.IDENTITY, sub) for sub in range(1, 1 + len(expected.values()))]
        if got != expected.values():
            raise DeviceError(f"{self.where(0x1018)} identity: the device says "
                              f"{identity_text(got)}; {expected.key} expect "
                              f"{identity_text(expected.values())}: is this the device the "
                              "config and its EDS describe?")

    def expect(self, index: int, sub: int, check: Callable[[int], bool], what: str) -> int:
        value = self.read(index, sub)
        if not check(value):
            raise DeviceError(f"{self.where(index, sub)} is 0x{value:08X}; expected {what}")
        return value

    def ensure_pdo(self, comm: int, mapping: int, cob_id: int, entries: list[int]) -> None:
        """Check a PDO's COB-ID, transmission type 1 (every SYNC) and map; write if they
        differ, by the CiA 301 procedure (invalidate, clear, map, count, validate)."""
        if (self.read(comm, 1) == cob_id and self.read(comm, 2) == 1
                and self.read(mapping, 0) == len(entries)
                and [self.read(mapping, i) for i in range(1, len(entries) + 1)] == entries):
            return
        self.write(comm, 1, cob_id | PDO_INVALID)
        self.write(mapping, 0, 0)
        for i, entry in enumerate(entries, start=1):
            self.write(mapping, i, entry)
        self.ensure(mapping, 0, len(entries))
        self.ensure(comm, 2, 1)
        self.ensure(comm, 1, cob_id)

    def apply(self, settings: list[Setting]) -> None:
        for s in settings:
            self.ensure(s.index, s.sub, s.raw)

    def dcf_values(self) -> list[tuple[int, int, int]]:
        """(index, sub, value) of each ParameterValue its DCF gives a writable object (an
        EDS gives none), PDO parameters aside: those are `ensure_pdo`'s or the drive's."""
        out = []
        for obj in self.node.object_dictionary.values():
            if obj.index in objects.PDO_PARAMETERS:
                continue
            subs = obj.values() if isinstance(obj, ODRecord | ODArray) else [obj]
            out += [(v.index, v.subindex, v.value) for v in subs
                    if isinstance(v, ODVariable) and v.writable and v.value is not None]
        return out

    def apply_dcf(self) -> list[tuple[int, int, int]]:
        """The DCF's ParameterValues written and read back, before rtctl's own settings
        (which follow, and win where both set an object); what was written."""
        values = self.dcf_values()
        for index, sub, value in values:
            self.ensure(index, sub, value)
        return values


@dataclass(frozen=True)
class Heartbeats:
    """The network's heartbeat contract, as `[bus]` gives it: every device sends one each
    `heartbeat_ms` ms; one watching the master's (node `master_node_id`) stops the torque
    after `heartbeat_timeout_ms` ms without it."""

    heartbeat_ms: int
    heartbeat_timeout_ms: int
    master_node_id: int


def heartbeat_settings(hb: Heartbeats, watches_master: bool) -> list[Setting]:
    """0x1017 (this device's heartbeat) and, if it watches the master's, 0x1016:01."""
    out = [Setting(objects.PRODUCER_HEARTBEAT, 0, hb.heartbeat_ms,
                   f"[bus] heartbeat_ms = {hb.heartbeat_ms} ms")]
    if watches_master:
        out.append(Setting(objects.CONSUMER_HEARTBEAT, 1, hb.heartbeat_timeout_ms,
                           f"[bus] heartbeat_timeout_ms = {hb.heartbeat_timeout_ms} ms",
                           bits=16, above=hb.master_node_id << 16))
    return out
