"""Master side of the servo drive: CiA 402, cyclic synchronous torque (mode 10).

Start-up by SDO (DESIGN.md §4): mode 10, SYNC period, heartbeats both ways, what the
drive does when the master goes quiet (0x6007 = quick stop, 0x1400:05 RPDO deadline),
the torque limit, and the PDO maps: ours where the drive lets them be written, else the
drive's own as they are (`DrivePdos`), if they carry what the loop needs. The hot path is
two struct calls: the TPDO's `unpack_from` and the RPDO's `pack_into`, on buffers
allocated once. The power state machine is driven only by the
target the supervisor asks for, through `controlword_toward`.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import StrEnum
from fractions import Fraction

import canopen

from rtctl_drivers import objects
from rtctl_drivers.canopen_ids import rpdo1_id, tpdo1_id
from rtctl_drivers.device import (
    SDO_TIMEOUT_S,
    Device,
    DeviceError,
    Heartbeats,
    Identity,
    Setting,
    heartbeat_settings,
)

EDS = "cia402_drive.eds"

MODE_CST = 10
RPDO_MAP = [0x60400010, 0x60710010]  # controlword u16, target torque i16
TPDO_MAP = [0x60410010, 0x60640020, 0x60770010]  # statusword u16, position i32, torque i16
TPDO = struct.Struct("<Hih")
RPDO = struct.Struct("<Hh")
# What the loop reads from TPDO1 and writes in RPDO1: object → (name, struct code).
TPDO_NEEDS = {objects.STATUSWORD: ("statusword", "H"),
              objects.POSITION_ACTUAL: ("position actual value", "i"),
              objects.TORQUE_ACTUAL: ("torque actual value", "h")}
RPDO_NEEDS = {objects.CONTROLWORD: ("controlword", "H"),
              objects.TARGET_TORQUE: ("target torque", "h")}

CW_DISABLE_VOLTAGE, CW_QUICK_STOP, CW_SHUTDOWN = 0x0000, 0x0002, 0x0006
CW_SWITCH_ON, CW_ENABLE, CW_FAULT_RESET = 0x0007, 0x000F, 0x0080
SW_FAULT = 0x0008
SW_REMOTE, SW_INTERNAL_LIMIT, SW_TARGET_FOLLOWED = 0x0200, 0x0800, 0x1000  # bits 9, 11, 12

# Targets the supervisor can ask for. DISABLED is READY TO SWITCH ON: power stage off.
DISABLED, ENABLED, QUICK_STOP, DISABLE_NOW, FAULT_RESET = range(5)


class PowerState(StrEnum):
    """The CiA 402 power states, as the standard names them."""

    NOT_READY = "NOT READY TO SWITCH ON"
    SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
    READY = "READY TO SWITCH ON"
    SWITCHED_ON = "SWITCHED ON"
    ENABLED = "OPERATION ENABLED"
    QUICK_STOP = "QUICK STOP ACTIVE"
    FAULT_REACTION = "FAULT REACTION ACTIVE"
    FAULT = "FAULT"
    UNKNOWN = "UNKNOWN"  # a statusword of no state: the master's reading only


# The CiA 402 table, one for the master and the simulated drive: each state's statusword
# bits 0-6 (bit 4, voltage enabled, where the power stage is on). A drive sends these;
# `power_state` reads them back through the standard's masks (a unit test holds the two
# together).
STATUS_BITS = {
    PowerState.NOT_READY: 0x0000, PowerState.SWITCH_ON_DISABLED: 0x0040,
    PowerState.READY: 0x0031, PowerState.SWITCHED_ON: 0x0033, PowerState.ENABLED: 0x0037,
    PowerState.QUICK_STOP: 0x0017, PowerState.FAULT_REACTION: 0x001F, PowerState.FAULT: 0x0018,
}


def power_state(sw: int) -> PowerState:
    """The CiA 402 state a statusword reports (masks of the standard)."""
    if sw & 0x4F == 0x08:
        return PowerState.FAULT
    if sw & 0x4F == 0x0F:
        return PowerState.FAULT_REACTION
    if sw & 0x4F == 0x40:
        return PowerState.SWITCH_ON_DISABLED
    if sw & 0x4F == 0x00:
        return PowerState.NOT_READY
    return {0x21: PowerState.READY, 0x23: PowerState.SWITCHED_ON, 0x27: PowerState.ENABLED,
            0x07: PowerState.QUICK_STOP}.get(sw & 0x6F, PowerState.UNKNOWN)


def command_of(cw: int) -> str:
    """The device-control command a controlword carries (the drive's reading of it;
    `controlword_toward` is the master's side)."""
    if cw & CW_FAULT_RESET:
        return "fault reset"
    if cw & 0x0002 == 0:
        return "disable voltage"
    if cw & 0x0006 == 0x0002:
        return "quick stop"
    if cw & 0x000F == 0x0006:
        return "shutdown"
    if cw & 0x000F == 0x0007:
        return "switch on"  # also "disable operation" from OPERATION ENABLED
    if cw & 0x000F == 0x000F:
        return "enable operation"
    return "none"


def controlword_toward(sw: int, target: int) -> int:
    """The controlword that moves the drive one transition toward `target`."""
    if target == DISABLE_NOW:
        return CW_DISABLE_VOLTAGE
    if target == QUICK_STOP:
        return CW_QUICK_STOP
    state = power_state(sw)
    if target == FAULT_RESET:
        return CW_FAULT_RESET if state == PowerState.FAULT else CW_SHUTDOWN
    if target == DISABLED:
        return CW_SHUTDOWN
    # ENABLED: shutdown → switch on → enable operation (transitions 2, 3, 4).
    if state in (PowerState.SWITCH_ON_DISABLED, PowerState.NOT_READY, PowerState.FAULT,
                 PowerState.QUICK_STOP):
        return CW_SHUTDOWN
    if state == PowerState.READY:
        return CW_SWITCH_ON
    return CW_ENABLE


def _entry(e: int) -> tuple[int, int, int]:
    """A mapping entry (0xIIIISSLL) as (index, subindex, bits)."""
    return e >> 16, (e >> 8) & 0xFF, e & 0xFF


def _named(needs: dict[int, tuple[str, str]], indices) -> str:
    return ", ".join(f"0x{i:04X} {needs[i][0]}" for i in indices)


@dataclass(frozen=True)
class DrivePdos:
    """TPDO1 and RPDO1 as the loop unpacks and packs them: one struct each, in the order
    the drive maps the objects. `tpdo_fields`: where the statusword, the position and the
    torque actual are in the TPDO's unpacked tuple (objects the loop does not read are pad
    bytes); `rpdo_torque_first`: target torque before controlword in the RPDO."""

    tpdo: struct.Struct
    tpdo_fields: tuple[int, int, int]
    rpdo: struct.Struct
    rpdo_torque_first: bool
    tpdo_map: tuple[int, ...]
    rpdo_map: tuple[int, ...]

    @classmethod
    def of_maps(cls, tpdo_map: list[int], rpdo_map: list[int], where: str) -> DrivePdos:
        """The layout of a drive's maps (mapping entries 0xIIIISSLL); DeviceError naming
        what the loop needs and does not find, or what it could not fill."""
        codes, read = [], []
        for e in tpdo_map:
            index, sub, bits = _entry(e)
            if index in TPDO_NEEDS and sub == 0 and index not in read:
                code = TPDO_NEEDS[index][1]
                if bits != 8 * struct.calcsize(code):
                    raise DeviceError(f"{where}: TPDO1 maps 0x{index:04X} as {bits} bits, not "
                                      f"the {8 * struct.calcsize(code)} of its type")
                codes.append(code)
                read.append(index)
            elif bits % 8:
                raise DeviceError(f"{where}: TPDO1 maps 0x{index:04X}:{sub:02X} as {bits} bits: "
                                  "the loop reads whole bytes")
            else:
                codes.append(f"{bits // 8}x")  # mapped, not read: skipped over
        if missing := [i for i in TPDO_NEEDS if i not in read]:
            raise DeviceError(f"{where}: TPDO1 (0x1A00, fixed by the drive) lacks "
                              f"{_named(TPDO_NEEDS, missing)}: the loop reads "
                              f"{_named(TPDO_NEEDS, TPDO_NEEDS)} from it at every SYNC")
        rpdo = [_entry(e) for e in rpdo_map]
        wanted = [(objects.CONTROLWORD, 0), (objects.TARGET_TORQUE, 0)]
        if sorted((i, s) for i, s, _ in rpdo) != wanted or any(b != 16 for _, _, b in rpdo):
            shown = ", ".join(f"0x{i:04X}:{s:02X} ({b} bits)" for i, s, b in rpdo) or "nothing"
            raise DeviceError(f"{where}: RPDO1 (0x1600, fixed by the drive) maps {shown}; the "
                              f"loop writes exactly {_named(RPDO_NEEDS, RPDO_NEEDS)}, 16 bits "
                              "each, and can fill nothing else")
        torque_first = rpdo[0][0] == objects.TARGET_TORQUE
        return cls(struct.Struct("<" + "".join(codes)),
                   (read.index(objects.STATUSWORD), read.index(objects.POSITION_ACTUAL),
                    read.index(objects.TORQUE_ACTUAL)),
                   struct.Struct("<hH" if torque_first else "<Hh"), torque_first,
                   tuple(tpdo_map), tuple(rpdo_map))

    def describe(self) -> str:
        def shown(m: tuple[int, ...]) -> str:
            return " ".join(f"0x{i:04X}" + (f":{s:02X}" if s else "") for i, s, _ in
                            map(_entry, m))
        return f"TPDO1 [{shown(self.tpdo_map)}], RPDO1 [{shown(self.rpdo_map)}]"


PROJECT_PDOS = DrivePdos.of_maps(TPDO_MAP, RPDO_MAP, "the project's maps")


@dataclass(frozen=True)
class DriveSetup:
    """What the drive is configured with at start-up, in the units of the config keys
    named in each `Setting` (the caller builds it from its config)."""

    rate_hz: float  # SYNC rate, Hz
    rpdo_timeout_ms: int  # 0x1400:05
    torque_limit_Nm: float  # 0x6072, N*m
    rated_torque_mNm: int  # 0x6076 as expected, mN*m
    heartbeats: Heartbeats
    identity: Identity  # 0x1018 as expected


def settings(setup: DriveSetup) -> list[Setting]:
    """The drive's start-up SDO writes that come from the config, in the order written."""
    s, rated_mNm = setup, setup.rated_torque_mNm
    return [
        Setting(objects.SYNC_PERIOD, 0, 1e6 / s.rate_hz, f"[control] rate_hz = {s.rate_hz:g} Hz"),
        Setting(objects.RPDO1_COMMUNICATION, 5, s.rpdo_timeout_ms,
                f"[bus] rpdo_timeout_ms = {s.rpdo_timeout_ms} ms"),
        # 0x6072 is per mille of the rated torque 0x6076.
        Setting(objects.MAX_TORQUE, 0, s.torque_limit_Nm / rated_mNm * 1e6,
                f"[control] torque_limit_Nm = {s.torque_limit_Nm:g} N*m (per mille of "
                f"[sensors] rated_torque_mNm = {rated_mNm} mN*m)"),
        *heartbeat_settings(s.heartbeats, watches_master=True),
    ]


SCALING_OBJECTS = (
    (objects.POSITION_ENCODER_RESOLUTION, "position encoder resolution",
     "increments per motor revolution"),
    (objects.GEAR_RATIO, "gear ratio", "motor revolutions per shaft revolution"),
    (objects.FEED_CONSTANT, "feed constant", "position units per shaft revolution"))


@dataclass(frozen=True)
class Scaling:
    """The drive's factor group as ratios (numerator / denominator); None: not in its EDS.
    0x6064 counts position units, `feed` of them per turn of the ballscrew (the shaft)."""

    encoder_resolution: Fraction | None  # 0x608F
    gear_ratio: Fraction | None  # 0x6091
    feed: Fraction | None  # 0x6092

    def ratios(self) -> tuple[Fraction | None, ...]:
        return (self.encoder_resolution, self.gear_ratio, self.feed)

    def describe(self, where: Scaling | None = None) -> str:
        """"0x6092 feed constant 5000/1 position units per shaft revolution; ..." for the
        objects present (in `where`, if given)."""
        shown = where or self
        return "; ".join(
            f"0x{index:04X} {name} {value.numerator}/{value.denominator} {unit}"
            for (index, name, unit), value, present in zip(SCALING_OBJECTS, self.ratios(),
                                                            shown.ratios(), strict=True)
            if value is not None and present is not None)


class Cia402Drive(Device):
    def __init__(self, network: canopen.Network, node_id: int,
                 sdo_timeout_s: float = SDO_TIMEOUT_S, eds: str = EDS) -> None:
        """eds: the drive's EDS/DCF, a path or a name in EDS_DIR (the simulated drive's)."""
        super().__init__(network, node_id, eds, "drive", sdo_timeout_s)
        self.pdos = PROJECT_PDOS  # until `configure` has read the drive's

    def scaling(self) -> Scaling:
        """The drive's factor group, each object where its EDS has one."""
        od = self.node.object_dictionary
        return Scaling(*(Fraction(self.read(i, 1), self.read(i, 2) or 1) if i in od else None
                         for i, _, _ in SCALING_OBJECTS))

    def check_scaling(self, counts_per_rev: int) -> Scaling:
        """The loop reads 0x6064 as encoder increments, counts_per_rev of them per turn of
        the ballscrew ([sensors]); the drive's factor group, where its EDS has one, must say
        the same: 1 increment per position unit, 1:1 gear, feed counts_per_rev per turn."""
        held = self.scaling()
        wanted = Scaling(Fraction(counts_per_rev), Fraction(1), Fraction(counts_per_rev))
        if any(h is not None and h != w for h, w in zip(held.ratios(), wanted.ratios(),
                                                        strict=True)):
            raise DeviceError(
                f"{self.label} (node {self.id}) position scaling: the drive holds "
                + held.describe() + f". [sensors] cart_counts_per_rev = {counts_per_rev} "
                "means 0x6064 counts encoder increments: " + wanted.describe(held)
                + ". Set the drive's factor group so, the config to the drive, or run "
                "`rtctl commission`, which takes the drive's feed constant")
        return held

    def configure(self, setup: DriveSetup) -> None:
        """All start-up SDO configuration; raises DeviceError naming what is wrong. The
        position scaling is the caller's to check (`check_scaling`, or a commissioning
        record's)."""
        writes = settings(setup)
        self.check(writes)
        self.check_identity(setup.identity)
        self.expect(objects.DEVICE_TYPE, 0, lambda v: v & 0xFFFF == 402,
                    "a CiA 402 drive (low word 402)")
        self.expect(objects.SUPPORTED_DRIVE_MODES, 0, lambda v: bool(v & (1 << (MODE_CST - 1))),
                    "bit 9 set: cyclic synchronous torque supported")
        rated_torque_Nm = setup.rated_torque_mNm / 1000.0
        rated = self.read(objects.RATED_TORQUE) / 1000.0
        if abs(rated - rated_torque_Nm) > 1e-9:
            raise DeviceError(f"{self.where(0x6076)}: motor rated torque is {rated:g} N*m but "
                              f"[sensors] rated_torque_mNm says {rated_torque_Nm:g} N*m")
        self.dcf = self.apply_dcf()
        self.ensure(objects.MODES_OF_OPERATION, 0, MODE_CST)
        self.ensure(objects.ABORT_CONNECTION, 0, 3)  # abort connection: quick stop
        self.ensure(objects.QUICK_STOP_OPTION, 0, 2)  # quick stop, then SWITCH ON DISABLED
        self.apply(writes)
        self.pdos = self.use_pdos()

    def use_pdos(self) -> DrivePdos:
        """Ours (RPDO_MAP, TPDO_MAP) where the EDS lets the maps be written; else the
        drive's own, read with python-canopen's PDO API and used as they are. Either way
        both go out at every SYNC on their default COB-IDs."""
        od = self.node.object_dictionary
        rpdo, tpdo = ((objects.RPDO1_COMMUNICATION, objects.RPDO1_MAPPING, rpdo1_id(self.id)),
                      (objects.TPDO1_COMMUNICATION, objects.TPDO1_MAPPING, tpdo1_id(self.id)))
        if od[objects.RPDO1_MAPPING][1].writable and od[objects.TPDO1_MAPPING][1].writable:
            self.ensure_pdo(*rpdo, RPDO_MAP)
            self.ensure_pdo(*tpdo, TPDO_MAP)
            return PROJECT_PDOS
        maps = []
        for pdo in (self.node.tpdo[1], self.node.rpdo[1]):
            try:
                pdo.read()
            except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as exc:
                raise DeviceError(f"{self.label} (node {self.id}): reading its fixed PDO maps: "
                                  f"{exc}") from None
            maps.append([(v.index << 16) | (v.subindex << 8) | v.length for v in pdo.map])
        pdos = DrivePdos.of_maps(*maps, where=f"{self.label} (node {self.id})")
        for comm, _, cob_id in (rpdo, tpdo):
            self.ensure(comm, 2, 1)
            self.ensure(comm, 1, cob_id)
        return pdos
