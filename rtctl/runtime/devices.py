"""The rig's two devices opened and configured by SDO, for the daemon and for `rtctl
commission` alike (DESIGN.md §4): two sockets on the bus, one for canopen's services (SDO
answers, heartbeats, EMCY) and one for the loop (kernel-filtered to the two TPDOs, and SYNC
with the broadcast manager), so that neither thread wakes for the other's frames.
"""

from __future__ import annotations

import dataclasses
import time

import can
import canopen

from rtctl.config import RigConfig
from rtctl.driver_setup import device_eds, drive_setup, driver_units, encoder_setup
from rtctl.errors import RtctlError
from rtctl.runtime.commissioning import DeviceId, SeenRig
from rtctl.sim.localbus import LocalBus, canopen_handler
from rtctl_drivers import cia402, cia406
from rtctl_drivers.bus import open_bus
from rtctl_drivers.canopen_ids import (
    NMT_ID,
    NMT_PRE_OPERATIONAL,
    NMT_START,
    SYNC_ID,
    emcy_id,
    heartbeat_id,
    nmt_command,
    sdo_tx_id,
    tpdo1_id,
)
from rtctl_drivers.cia402 import Cia402Drive
from rtctl_drivers.cia406 import Cia406Encoder
from rtctl_drivers.device import SDO_TIMEOUT_S
from rtctl_drivers.rig import CanRig, RigIds
from rtctl_drivers.units import Units


class Devices:
    """The drive and the encoder, configured (PRE-OPERATIONAL until `start`), and the
    loop's socket. `torque_limit_Nm` replaces [control]'s in 0x6072 (commissioning's)."""

    def __init__(self, cfg: RigConfig, torque_limit_Nm: float | None = None,
                 lockstep: bool = False) -> None:
        self.cfg = cfg
        b = cfg.bus
        self.loop_bus: can.BusABC | None = None
        nodes = (b.drive_node_id, b.encoder_node_id)
        self.network = canopen.Network(open_bus(b.interface, b.channel, [
            *map(sdo_tx_id, nodes), *map(heartbeat_id, nodes), *map(emcy_id, nodes)]))
        self.network.NOTIFIER_CYCLE = 0.1
        self.network.connect()
        if lockstep and isinstance(self.network.bus, LocalBus):
            # The simulator's heartbeats and EMCYs are taken in the cycle that sent them, in
            # the loop's thread: their age in plant time must not depend on when canopen's
            # notifier thread got the GIL (a busy host made it 300 plant ms late).
            self.network.bus.handle_in_sender(canopen_handler(self.network, "daemon"))
        try:
            # A slowed VM's simulated devices answer slowdown times later.
            sdo_s = SDO_TIMEOUT_S * cfg.loop.slowdown
            self.drive = Cia402Drive(self.network, b.drive_node_id, sdo_s,
                                     device_eds(cfg, cfg.drive, cia402.EDS))
            self.encoder = Cia406Encoder(self.network, b.encoder_node_id, sdo_s,
                                         device_eds(cfg, cfg.encoder, cia406.EDS))
            self.network.send_message(NMT_ID, nmt_command(NMT_PRE_OPERATIONAL))
            setup = drive_setup(cfg)
            if torque_limit_Nm is not None:
                setup = dataclasses.replace(setup, torque_limit_Nm=torque_limit_Nm)
            self.drive.configure(setup)
            self.encoder.configure(encoder_setup(cfg))
            self.seen = SeenRig(DeviceId(b.drive_node_id, tuple(self.drive.identity())),
                                DeviceId(b.encoder_node_id, tuple(self.encoder.identity())),
                                self.drive.scaling())
            tpdos = [tpdo1_id(b.drive_node_id), tpdo1_id(b.encoder_node_id)]
            if cfg.loop.sync_source == "bcm":
                if b.interface != "socketcan":
                    raise RtctlError("[loop] sync_source = 'bcm' needs the socketcan interface")
                tpdos.append(SYNC_ID)
            self.loop_bus = open_bus(b.interface, b.channel, tpdos)
        except BaseException:
            self.close()
            raise

    def rig(self, units: Units | None = None, max_lag: int | None = None) -> CanRig:
        """The loop's view of the two devices, on the loop's socket; `max_lag`: how many
        SYNCs back a reply may answer (default [supervisor] stale_cycles)."""
        assert self.loop_bus is not None
        b, slowdown = self.cfg.bus, self.cfg.loop.slowdown
        return CanRig(self.loop_bus, RigIds(b.drive_node_id, b.encoder_node_id, b.master_node_id),
                      units or driver_units(self.cfg.sensors, self.cfg.plant),
                      max_lag=max_lag or self.cfg.supervisor.stale_cycles,
                      plant_now=lambda: time.monotonic() / slowdown,
                      bcm=self.cfg.loop.sync_source == "bcm", pdos=self.drive.pdos)

    def start(self) -> None:
        """NMT start: both devices OPERATIONAL, their PDOs on."""
        self.network.send_message(NMT_ID, nmt_command(NMT_START))

    def close(self) -> None:
        self.network.disconnect()
        if self.loop_bus is not None:
            self.loop_bus.shutdown()
