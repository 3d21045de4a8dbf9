"""The config turned into what the drivers are given: drivers/ knows nothing of rtctl, so
each device's setup, the heartbeats, the identity it must report and the counts <-> SI
units are their own small dataclasses, built here for the daemon, the simulator, the
design and the config's own range checks alike."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

from rtctl_drivers import cia402, cia406
from rtctl_drivers.device import Heartbeats, Identity
from rtctl_drivers.rig import CycleTiming
from rtctl_drivers.units import Units

if TYPE_CHECKING:  # config imports this module for its checks
    from rtctl.config import BusParams, DeviceParams, PlantParams, RigConfig, SensorParams


def heartbeats(bus: BusParams) -> Heartbeats:
    return Heartbeats(heartbeat_ms=bus.heartbeat_ms, heartbeat_timeout_ms=bus.heartbeat_timeout_ms,
                      master_node_id=bus.master_node_id)


def identity(dev: DeviceParams, table: str) -> Identity:
    return Identity(dev.vendor_id, dev.product_code, None if dev.revision < 0 else dev.revision,
                    f"[{table}] vendor_id, product_code"
                    + ("" if dev.revision < 0 else ", revision"))


def beside_config(cfg: RigConfig, name: str) -> str:
    """A file a config names, relative to the config's directory."""
    return str(Path(cfg.source).parent / name if cfg.source else Path(name))


def device_eds(cfg: RigConfig, dev: DeviceParams, default: str) -> str:
    """The EDS/DCF a device is read with: the project's, or [..] eds from the config's dir."""
    return beside_config(cfg, dev.eds) if dev.eds else default


def sim_drive_eds(cfg: RigConfig) -> str:
    """The EDS/DCF of the drive the simulator plays: [sim] drive_eds, else the project's."""
    return beside_config(cfg, cfg.sim.drive_eds) if cfg.sim.drive_eds else cia402.EDS


def drive_setup(cfg: RigConfig) -> cia402.DriveSetup:
    return cia402.DriveSetup(rate_hz=cfg.control.rate_hz, rpdo_timeout_ms=cfg.bus.rpdo_timeout_ms,
                             torque_limit_Nm=cfg.control.torque_limit_Nm,
                             rated_torque_mNm=cfg.sensors.rated_torque_mNm,
                             heartbeats=heartbeats(cfg.bus), identity=identity(cfg.drive, "drive"))


def encoder_setup(cfg: RigConfig) -> cia406.EncoderSetup:
    return cia406.EncoderSetup(stick_counts_per_rev=cfg.sensors.stick_counts_per_rev,
                               heartbeats=heartbeats(cfg.bus),
                               identity=identity(cfg.encoder, "encoder"))


def driver_units(sensors: SensorParams, plant: PlantParams) -> Units:
    """Counts ↔ SI constants of `[sensors]` and the ballscrew pitch of `[plant]`."""
    return Units(
        cart_m_per_count=plant.ballscrew_pitch_m_per_rev / sensors.cart_counts_per_rev,
        cart_sign=sensors.cart_sign,
        cart_zero_counts=sensors.cart_zero_counts,
        stick_rad_per_count=2 * math.pi / sensors.stick_counts_per_rev,
        stick_sign=sensors.stick_sign,
        stick_zero_counts=sensors.stick_zero_counts,
        rated_torque_Nm=sensors.rated_torque_mNm / 1000.0,
    )


def cycle_timing(cfg: RigConfig, lockstep: bool) -> CycleTiming:
    """The loop's and commissioning's cycle, from [control], [bus] and [loop]."""
    return CycleTiming(cfg.control.rate_hz, cfg.bus.heartbeat_ms, cfg.loop.read_budget_fraction,
                       cfg.loop.slowdown, lockstep)
