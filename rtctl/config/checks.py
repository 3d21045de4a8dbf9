"""What a whole config must hold beyond each key's bounds: the keys that contradict each
other or the hardware (the track, the bus, the devices' object types), and the files it
names (EDS/DCF, Zenoh config, platform profile)."""

from __future__ import annotations

import io
import math
from pathlib import Path

import canopen

from rtctl.config.rules import ConfigError
from rtctl.config.schema import (
    MAX_EDS_BYTES,
    MAX_PLATFORM_PROFILE_BYTES,
    MAX_ZENOH_CONFIG_BYTES,
    RigConfig,
)
from rtctl.driver_setup import beside_config, drive_setup, encoder_setup
from rtctl.files import open_regular, read_bounded
from rtctl_drivers import cia402, cia406, objects
from rtctl_drivers.bus import bits_per_cycle
from rtctl_drivers.device import EDS_ERRORS, out_of_range, value_range


def check_config(cfg: RigConfig) -> list[str]:
    """What in `cfg` contradicts itself or the hardware (the track, the bus, the devices'
    object types), one line each naming the keys and units; [] if nothing does."""
    sup, plant, bus, c = cfg.supervisor, cfg.plant, cfg.bus, cfg.control
    problems = []
    if sup.hard_track_m > plant.track_half_length_m:
        problems.append(f"[supervisor] hard_track_m = {sup.hard_track_m:g} m is beyond the end "
                        f"of the track, [plant] track_half_length_m = "
                        f"{plant.track_half_length_m:g} m (soft < hard <= track half-length)")
    for name, (low, high) in cfg.plant_intervals.given().items():
        value = getattr(plant, name)
        if not low <= value <= high:
            problems.append(f"[plant] {name} = {value:g} lies outside [plant_intervals] {name} "
                            f"= [{low:g}, {high:g}]: the interval must hold the value designed "
                            "for")
    # Beyond horizontal the stick lies on the cart: the model and the limit mean nothing.
    if sup.stick_angle_rad >= math.pi / 2:
        problems.append(f"[supervisor] stick_angle_rad = {sup.stick_angle_rad:g} rad must be "
                        f"below pi/2 = {math.pi / 2:.4f} rad (the stick horizontal)")
    if bus.heartbeat_timeout_ms <= bus.heartbeat_ms:
        problems.append(f"[bus] heartbeat_timeout_ms = {bus.heartbeat_timeout_ms} ms must "
                        f"exceed [bus] heartbeat_ms = {bus.heartbeat_ms} ms, or every "
                        "heartbeat is late")
    bits = bits_per_cycle(c.rate_hz, bus.heartbeat_ms)
    if bits * c.rate_hz > bus.bitrate:
        problems.append(f"[control] rate_hz = {c.rate_hz:g} Hz needs {bits * c.rate_hz:.4g} "
                        f"bit/s ({bits:.0f} bits per cycle: SYNC, RPDO, 2 TPDOs, heartbeats; "
                        f"worst-case stuffing) but [bus] bitrate = {bus.bitrate} bit/s carries "
                        f"at most {bus.bitrate / bits:.0f} Hz")
    if bus.bitrate > 1_000_000:
        problems.append(f"[bus] bitrate = {bus.bitrate} bit/s: classical CAN runs at most "
                        "1000000 bit/s")
    # 0x6072 holds the limit, but torque is commanded through 0x6071: both must reach it.
    per_mille = c.torque_limit_Nm / cfg.sensors.rated_torque_mNm * 1e6
    kind, _, hi = value_range(cia402.EDS, objects.TARGET_TORQUE)
    if per_mille > hi:
        problems.append(f"[control] torque_limit_Nm = {c.torque_limit_Nm:g} N*m is "
                        f"{per_mille:.6g} per mille of [sensors] rated_torque_mNm = "
                        f"{cfg.sensors.rated_torque_mNm} mN*m: the drive's target torque "
                        f"0x6071 ({kind}) reaches {hi} per mille")
    problems += out_of_range(cia402.EDS, "the drive's", cia402.settings(drive_setup(cfg)))
    problems += out_of_range(cia406.EDS, "the encoder's", cia406.settings(encoder_setup(cfg)))
    return problems


def eds_problem(cfg: RigConfig, key: str) -> str:
    """Why `key`'s EDS/DCF ("drive", "encoder": [table] eds; "sim": [sim] drive_eds) cannot
    be read, or "" (the project's own needs no check)."""
    name = cfg.sim.drive_eds if key == "sim" else getattr(cfg, key).eds
    if not name:
        return ""
    path = beside_config(cfg, name)
    shown = f"[sim] drive_eds = {name!r}" if key == "sim" else f"[{key}] eds = {name!r}"
    try:
        data = read_bounded(path, MAX_EDS_BYTES, "an EDS/DCF", ConfigError)
    except ConfigError as exc:
        return f"{shown}: cannot use {path} as an EDS/DCF: {exc}"
    # Read from the bytes checked, not the path again; canopen takes the format from .name.
    # Only the ASCII structure is checked: a vendor's names in another encoding pass.
    text = io.StringIO(data.decode("utf-8", errors="replace"))
    text.name = path
    try:
        canopen.import_od(text)
    except EDS_ERRORS as exc:
        return f"{shown}: cannot use {path} as an EDS/DCF: {exc}"
    return ""


def named_file_problems(cfg: RigConfig) -> list[str]:
    """[telemetry] zenoh_config and [sim] platform_profile, where they name a file that is
    there: a regular file within its size (a missing one is its reader's to report)."""
    profile = cfg.sim.platform_profile
    named = [("[sim] platform_profile", profile, Path(profile), "a platform profile (CSV)",
              MAX_PLATFORM_PROFILE_BYTES)] if profile != "sinusoid" else []
    z = cfg.telemetry.zenoh_config
    if cfg.telemetry.enabled and z and not z.lstrip().startswith("{"):
        named.append(("[telemetry] zenoh_config", z, Path(beside_config(cfg, z)),
                      "a Zenoh config (JSON5)", MAX_ZENOH_CONFIG_BYTES))
    problems = []
    for key, value, path, what, limit in named:
        if not path.exists() and not path.is_symlink():
            continue
        try:
            with open_regular(path, limit, what, ConfigError):
                pass
        except ConfigError as exc:
            problems.append(f"{key} = {value!r}: cannot use {path} as {what}: {exc}")
    return problems
