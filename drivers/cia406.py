"""Master side of the stick encoder: CiA 406 rotary encoder, position value 0x6004."""

from __future__ import annotations

import struct
from dataclasses import dataclass

import canopen

from rtctl_drivers import objects
from rtctl_drivers.canopen_ids import tpdo1_id
from rtctl_drivers.device import (
    SDO_TIMEOUT_S,
    Device,
    Heartbeats,
    Identity,
    Setting,
    heartbeat_settings,
)

EDS = "cia406_encoder.eds"

TPDO_MAP = [0x60040020]  # position value u32
TPDO = struct.Struct("<I")


@dataclass(frozen=True)
class EncoderSetup:
    """What the encoder is configured with at start-up (the caller builds it from its
    config)."""

    stick_counts_per_rev: int  # 0x6001
    heartbeats: Heartbeats
    identity: Identity  # 0x1018 as expected


def settings(setup: EncoderSetup) -> list[Setting]:
    """The encoder's start-up SDO writes that come from the config, in the order written."""
    cpr = setup.stick_counts_per_rev
    return [Setting(objects.MEASURING_UNITS_PER_REVOLUTION, 0, cpr,
                    f"[sensors] stick_counts_per_rev = {cpr} counts/rev"),
            *heartbeat_settings(setup.heartbeats, watches_master=False)]


class Cia406Encoder(Device):
    def __init__(self, network: canopen.Network, node_id: int,
                 sdo_timeout_s: float = SDO_TIMEOUT_S, eds: str = EDS) -> None:
        """eds: the encoder's EDS/DCF, a path or a name in EDS_DIR (the simulated one's)."""
        super().__init__(network, node_id, eds, "stick encoder", sdo_timeout_s)

    def configure(self, setup: EncoderSetup) -> None:
        writes = settings(setup)
        self.check(writes)
        self.check_identity(setup.identity)
        self.expect(objects.DEVICE_TYPE, 0, lambda v: v & 0xFFFF == 406,
                    "a CiA 406 encoder (low word 406)")
        self.dcf = self.apply_dcf()
        self.apply(writes)
        self.ensure_pdo(objects.TPDO1_COMMUNICATION, objects.TPDO1_MAPPING, tpdo1_id(self.id),
                        TPDO_MAP)
