"""Master side of the stick encoder: CiA 406 rotary encoder, position value 0x6004."""

from __future__ import annotations

import struct

import canopen

from drivers.device import Device

TPDO_MAP = [0x60040020]  # position value u32
TPDO = struct.Struct("<I")


class Cia406Encoder(Device):
    def __init__(self, network: canopen.Network, node_id: int) -> None:
        super().__init__(network, node_id, "cia406_encoder.eds", "stick encoder")

    def configure(self, *, master_id: int, heartbeat_ms: int, counts_per_rev: int) -> None:
        self.expect(0x1000, 0, lambda v: v & 0xFFFF == 406, "a CiA 406 encoder (low word 406)")
        self.ensure(0x6001, 0, counts_per_rev)
        self.ensure_pdo(0x1800, 0x1A00, 0x180 + self.id, TPDO_MAP)
        self.heartbeats(master_id, heartbeat_ms, None)
