"""Opening the CAN bus, for the daemon and the simulator alike, and what one control
cycle costs on it."""

from __future__ import annotations

import can

from rtctl_drivers import cia402, cia406
from rtctl_drivers.canopen_ids import COB_ID_MASK
from rtctl_drivers.errors import DriverError

# Data bytes of the frames of one cycle: SYNC, the drive's RPDO, the two TPDOs.
CYCLE_FRAMES = {"SYNC": 0, "RPDO1 drive": cia402.RPDO.size, "TPDO1 drive": cia402.TPDO.size,
                "TPDO1 encoder": cia406.TPDO.size}
HEARTBEAT_FRAMES = 3  # the master's and the two devices', 1 byte each, every heartbeat_ms


class BusOpenError(DriverError):
    """The CAN interface could not be opened; the message names it."""


def frame_bits(data_bytes: int) -> int:
    """Bits of a standard (11-bit id) CAN frame on the wire with worst-case bit stuffing
    (DESIGN.md §4): 47 fixed + 8 per data byte + at most (34 + 8n - 1) // 4 stuff bits over
    the 34 + 8n stuffable ones. The bound, not the nominal count: a rate that fits it fits."""
    return 47 + 8 * data_bytes + (33 + 8 * data_bytes) // 4


def bits_per_cycle(rate_hz: float, heartbeat_ms: float) -> float:
    """Worst-case bus bits of one control cycle; heartbeats amortised over the cycles
    between them (heartbeat_ms = 0: the cycle's own frames only)."""
    cycle = sum(frame_bits(n) for n in CYCLE_FRAMES.values())
    if heartbeat_ms <= 0:
        return float(cycle)
    cycles_per_heartbeat = heartbeat_ms / 1000.0 * rate_hz
    return cycle + HEARTBEAT_FRAMES * frame_bits(1) / max(cycles_per_heartbeat, 1.0)


def open_bus(interface: str, channel: str, filters: list[int] | None = None) -> can.BusABC:
    """A python-can bus (`[bus] interface`, `channel`), kernel-filtered to `filters`
    (COB-IDs) where given."""
    can_filters = None if filters is None else [
        {"can_id": cob, "can_mask": COB_ID_MASK, "extended": False} for cob in filters]
    try:
        return can.Bus(interface=interface, channel=channel, can_filters=can_filters)
    except (can.CanError, OSError, ValueError) as exc:
        raise BusOpenError(f"cannot open CAN {interface} {channel}: {exc}") from None
