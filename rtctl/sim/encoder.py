"""The simulated stick encoder: CiA 406 rotary encoder, position value 0x6004 at SYNC."""

from __future__ import annotations

from collections.abc import Callable

import canopen

from rtctl.sim.node import SimNode
from rtctl_drivers import objects


class SimEncoder(SimNode):
    def __init__(self, network: canopen.Network, node_id: int, master_id: int,
                 clock: Callable[[], float], position_counts: Callable[[int], int]) -> None:
        super().__init__(network, node_id, "cia406_encoder.eds", master_id, clock, "encoder")
        # Called with the device's own resolution 0x6001, so a master that changes it sees it.
        self.position_counts = position_counts

    def live_objects(self) -> dict[int, Callable[[int], int]]:
        return {objects.POSITION_VALUE: lambda _sub: self._position_value()}

    def _position_value(self) -> int:
        counts = self.position_counts(self.get(objects.MEASURING_UNITS_PER_REVOLUTION))
        return (counts + self.get(objects.PRESET_VALUE)) % (1 << 32)
