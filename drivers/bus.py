"""Opening the CAN bus of `[bus]`, for the daemon and the simulator alike."""

from __future__ import annotations

import can

from rtctl.config import RigConfig
from rtctl.errors import RtctlError


class BusOpenError(RtctlError):
    """The CAN interface could not be opened; the message names it."""


def open_bus(cfg: RigConfig, filters: list[int] | None = None) -> can.BusABC:
    """A python-can bus from [bus], kernel-filtered to `filters` (COB-IDs) where given."""
    can_filters = None if filters is None else [
        {"can_id": cob, "can_mask": 0x7FF, "extended": False} for cob in filters]
    try:
        return can.Bus(interface=cfg.bus.interface, channel=cfg.bus.channel,
                       can_filters=can_filters)
    except (can.CanError, OSError, ValueError) as exc:
        raise BusOpenError(f"cannot open CAN {cfg.bus.interface} {cfg.bus.channel}: {exc}"
                           ) from None
