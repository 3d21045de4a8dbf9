# Over 450 lines: the one module of the format; bounds on the fields would shrink it (issue 29).
"""TOML configuration → frozen dataclasses.

This is the one module that knows the config file format. Every key carries its unit in
its name; unknown keys, wrong types and out-of-range values are refused with the file,
the table and the key named, so a typo never silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import io
import math
import re
import tomllib
from collections.abc import Collection
from dataclasses import dataclass, field
from enum import StrEnum
from importlib import resources
from pathlib import Path
from typing import Any, get_type_hints

import canopen

from rtctl.errors import RtctlError
from rtctl.files import open_regular, read_bounded
from rtctl_drivers import cia402, cia406, objects
from rtctl_drivers.bus import bits_per_cycle
from rtctl_drivers.device import EDS_ERRORS, Heartbeats, Identity, out_of_range, value_range
from rtctl_drivers.units import Units


def configs_dir() -> Path:
    """The configs shipped as rtctl's package data (a checkout's configs/ links to them)."""
    # A directory, not a Traversable: a config names files beside it (zenoh_config), and
    # pip installs a wheel unpacked, so the package's data is always one.
    return Path(str(resources.files("rtctl") / "configs"))


DEFAULT_CONFIG = configs_dir() / "rig.toml"


class ConfigError(RtctlError, ValueError):
    """A configuration file or value that cannot be used; the message names where."""


# What each file a config names may weigh: far above any real one, far below harm.
MAX_CONFIG_BYTES = 1 << 20
MAX_EDS_BYTES = 4 << 20  # a vendor's EDS/DCF with every object: a few hundred kB
MAX_ZENOH_CONFIG_BYTES = 1 << 20
MAX_PLATFORM_PROFILE_BYTES = 64 << 20  # rows of t_s,x_p_m,z_p_m: hours of motion at 1 kHz


RIG_NAME = r"[A-Za-z0-9_-]{1,64}"  # [rig] name: one Zenoh key chunk, no wildcard


@dataclass(frozen=True)
class RigInfo:
    # One chunk of a Zenoh key (rtctl/<name>/status): letters, digits, "-" and "_".
    name: str = "pendulum"

    def __post_init__(self) -> None:
        if not re.fullmatch(RIG_NAME, self.name):
            raise ConfigError(f"[rig] name must be 1 to 64 letters, digits, '-' or '_' (it "
                              f"names the rig's Zenoh keys rtctl/<name>/...), got {self.name!r}")


@dataclass(frozen=True)
class PlantParams:
    """Physical parameters of the rig (paper Table 1)."""

    stick_half_length_m: float = 0.16
    stick_mass_kg: float = 0.48
    cart_mass_kg: float = 5.73
    ballscrew_pitch_m_per_rev: float = 0.02
    ballscrew_efficiency: float = 0.9
    gravity_mps2: float = 9.8
    track_half_length_m: float = 0.15
    deadzone_Nm: float = 0.0228
    # Friction at the cart, beyond the paper: `rtctl identify` measures both. Coulomb
    # friction widens the actuator band (as torque, with the deadzone); viscous damps A.
    coulomb_friction_N: float = 0.0
    viscous_friction_N_per_mps: float = 0.0

    def __post_init__(self) -> None:
        _require_positive(self, "plant", may_be_zero=FRICTIONS)
        if not self.ballscrew_efficiency <= 1.0:
            raise ConfigError("[plant] ballscrew_efficiency must be in (0, 1]")


FRICTIONS = ("coulomb_friction_N", "viscous_friction_N_per_mps")
# The [plant] keys whose uncertainty a design can take over, as [low, high] intervals: all
# that shape A, B_u or the actuator band (pitch, gravity and track are known exactly).
INTERVAL_KEYS = ("cart_mass_kg", "stick_mass_kg", "stick_half_length_m",
                 "ballscrew_efficiency", "deadzone_Nm", *FRICTIONS)


@dataclass(frozen=True)
class PlantIntervals:
    """[plant_intervals]: what the rig's parameters may be, [low, high] in the units of the
    [plant] key of the same name (`rtctl identify` writes its 95 % intervals here). The
    design's polytope takes every corner; a key left out is known exactly."""

    cart_mass_kg: tuple[float, ...] = ()
    stick_mass_kg: tuple[float, ...] = ()
    stick_half_length_m: tuple[float, ...] = ()
    ballscrew_efficiency: tuple[float, ...] = ()
    deadzone_Nm: tuple[float, ...] = ()
    coulomb_friction_N: tuple[float, ...] = ()
    viscous_friction_N_per_mps: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        for name in INTERVAL_KEYS:
            iv = getattr(self, name)
            if iv and not (len(iv) == 2 and iv[0] <= iv[1]):
                raise ConfigError(f"[plant_intervals] {name} must be [low, high] with low <= "
                                  f"high, got {list(iv)}")
            if iv and (iv[0] < 0 or (iv[0] == 0 and name not in FRICTIONS)):
                raise ConfigError(f"[plant_intervals] {name} = {list(iv)}: must be above 0"
                                  + (" (or 0, for a friction)" if name in FRICTIONS else ""))
        if self.ballscrew_efficiency and self.ballscrew_efficiency[1] > 1.0:
            raise ConfigError("[plant_intervals] ballscrew_efficiency must lie in (0, 1]")

    def given(self) -> dict[str, tuple[float, float]]:
        """The intervals the file gives, by [plant] key."""
        return {n: (iv[0], iv[1]) for n in INTERVAL_KEYS if (iv := getattr(self, n))}


@dataclass(frozen=True)
class PlatformMotion:
    """Translational platform motion: x_p = a sin(2πt/T), z_p = z0 + a sin(2πt/T)."""

    x_amplitude_m: float = 0.1
    x_period_s: float = 10.0
    z_offset_m: float = 0.8
    z_amplitude_m: float = 0.1
    z_period_s: float = 10.0

    def __post_init__(self) -> None:
        for name in ("x_period_s", "z_period_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"[platform] {name} must be > 0, got {getattr(self, name)}")
        for name in ("x_amplitude_m", "z_amplitude_m"):
            if getattr(self, name) < 0:
                raise ConfigError(f"[platform] {name} must be >= 0, got {getattr(self, name)}")

    @property
    def x_accel_bound_mps2(self) -> float:
        return self.x_amplitude_m * (2 * math.pi / self.x_period_s) ** 2

    @property
    def z_accel_bound_mps2(self) -> float:
        return self.z_amplitude_m * (2 * math.pi / self.z_period_s) ** 2


@dataclass(frozen=True)
class ControlParams:
    rate_hz: float = 1000.0
    torque_limit_Nm: float = 8.0

    def __post_init__(self) -> None:
        _require_positive(self, "control")


@dataclass(frozen=True)
class DesignParams:
    """Inputs of the offline gain design (problem (33) and its variants)."""

    gamma0: float = 20.0
    weight_tau_inv: float = 50.0
    weight_Y: float = 1.0
    lmi_margin: float = 1e-6

    def __post_init__(self) -> None:
        _require_positive(self, "design")

    @property
    def check_tol(self) -> float:
        """The tolerance of every judgement (synth, verify, install, the daemon): a strict
        LMI passes as v <= -check_tol. A tenth of the margin synthesis imposes, so that a
        certificate still passes once its numbers are rounded into the gain file."""
        return self.lmi_margin / 10


@dataclass(frozen=True)
class BusParams:
    """The CAN bus and the CANopen network on it (DESIGN.md §4)."""

    interface: str = "virtual"
    channel: str = "rtctl"
    bitrate: int = 1_000_000
    master_node_id: int = 127
    drive_node_id: int = 1
    encoder_node_id: int = 2
    heartbeat_ms: int = 100
    # A device that misses the master's heartbeat this long stops the torque (0x1016).
    heartbeat_timeout_ms: int = 300
    # The drive stops the torque when no RPDO/SYNC arrives this long (0x1400:05).
    rpdo_timeout_ms: int = 20

    def __post_init__(self) -> None:
        for name in ("master_node_id", "drive_node_id", "encoder_node_id"):
            if not 1 <= getattr(self, name) <= 127:
                raise ConfigError(f"[bus] {name} must be a CANopen node id 1..127")
        ids = {self.master_node_id, self.drive_node_id, self.encoder_node_id}
        if len(ids) != 3:
            raise ConfigError("[bus] master_node_id, drive_node_id and encoder_node_id must "
                              "differ")
        _require_positive(self, "bus")


@dataclass(frozen=True)
class DeviceParams:
    """One CANopen device as the rig has it: its EDS/DCF and the identity (0x1018) it must
    report at start-up, or the daemon refuses it. The defaults are the simulated devices'
    (the project's EDS files); a real rig gives its vendor's file and values."""

    # "": the project's EDS (what the simulator serves); else a path, relative to this file.
    eds: str = ""
    vendor_id: int = 0
    product_code: int = 0
    revision: int = -1  # -1: any revision

    def __post_init__(self) -> None:
        for name in ("vendor_id", "product_code"):
            if not 0 <= getattr(self, name) <= 0xFFFFFFFF:
                raise ConfigError(f"{name} must be an UNSIGNED32 0..0xFFFFFFFF (0x1018), got "
                                  f"{getattr(self, name)}")
        if not -1 <= self.revision <= 0xFFFFFFFF:
            raise ConfigError(f"revision must be -1 (any) or an UNSIGNED32 0..0xFFFFFFFF "
                              f"(0x1018:03), got {self.revision}")


@dataclass(frozen=True)
class DriveParams(DeviceParams):
    """[drive]: the servo drive (CiA 402)."""

    product_code: int = 0x402
    revision: int = 0x00010000


@dataclass(frozen=True)
class EncoderParams(DeviceParams):
    """[encoder]: the stick's encoder (CiA 406)."""

    product_code: int = 0x406
    revision: int = 0x00010000


@dataclass(frozen=True)
class SensorParams:
    """Counts ↔ SI units of the two encoders and the drive's torque unit."""

    cart_counts_per_rev: int = 10000
    stick_counts_per_rev: int = 10000
    cart_sign: int = 1
    stick_sign: int = 1
    cart_zero_counts: int = 0
    stick_zero_counts: int = 0
    # 0x6076: 0x6071/0x6077 are in per mille of this.
    rated_torque_mNm: int = 2000

    def __post_init__(self) -> None:
        for name in ("cart_sign", "stick_sign"):
            if getattr(self, name) not in (-1, 1):
                raise ConfigError(f"[sensors] {name} must be +1 or -1")
        for name in ("cart_counts_per_rev", "stick_counts_per_rev", "rated_torque_mNm"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"[sensors] {name} must be > 0")


@dataclass(frozen=True)
class CommissioningParams:
    """`rtctl commission` (DESIGN.md §11): how it moves the rig, and whether the daemon needs
    its record to arm."""

    # A real rig's daemon arms only with a commissioning record of the devices on its bus;
    # the simulator's config waives it ([sensors] are then taken as they are).
    required: bool = True
    # The drive's torque limit 0x6072 during commissioning: what a stalled cart pushes the
    # end stop with, and all the torque a crashed `rtctl commission` can leave on.
    torque_limit_Nm: float = 0.3
    homing_speed_mps: float = 0.03
    breakaway_ramp_Nm_per_s: float = 0.05
    # The cart has broken away once it moved this far from where the ramp began.
    breakaway_move_m: float = 0.0002
    # The stick held upright: read this long; steady if it spans at most this many counts.
    stick_hold_s: float = 2.0
    stick_steady_counts: int = 10
    # The tilt that shows the stick's sign: at least this far from the zero.
    stick_tilt_rad: float = 0.05

    def __post_init__(self) -> None:
        _require_positive(self, "commissioning")
        if self.torque_limit_Nm > 1.0:
            raise ConfigError(f"[commissioning] torque_limit_Nm = {self.torque_limit_Nm:g} N*m: "
                              "homing pushes an end stop with it; at most 1 N*m")
        if self.homing_speed_mps > 0.1:
            raise ConfigError(f"[commissioning] homing_speed_mps = {self.homing_speed_mps:g} "
                              "m/s: the cart meets the end stops at it; at most 0.1 m/s")


@dataclass(frozen=True)
class SupervisorParams:
    """Thresholds of the interlocks of DESIGN.md §5."""

    soft_track_m: float = 0.13
    hard_track_m: float = 0.145
    # The soft limit also trips when the cart, braking at this deceleration from its
    # current speed, would stop past it: x_c + xdot_c |xdot_c| / (2 a).
    soft_track_decel_mps2: float = 5.0
    stick_angle_rad: float = 0.35
    # Leaving the certified set x'Px <= 1: an event beyond 1 + margin, a fault after streak.
    certified_set_margin: float = 0.5
    certified_set_streak: int = 200
    stale_cycles: int = 3
    # A jump no physical motion makes in one period: these speeds are impossible on the rig.
    max_cart_speed_mps: float = 3.0
    max_stick_rate_radps: float = 30.0
    overrun_streak: int = 5
    heartbeat_timeout_ms: int = 300
    # Model mismatch: the observer's innovations (reading − prediction), averaged over about
    # this many cycles (an exponential mean), beyond these. The paper's rig over the
    # simulated family (DESIGN.md §5) stays under a third of them with 4 counts of noise.
    mismatch_window_cycles: int = 10
    mismatch_cart_m: float = 3e-5
    mismatch_stick_rad: float = 5e-3
    # ... for this many cycles in a row: one step the observer recovers from (a reply
    # late past its SYNC, a simulator's stall) is not a model that is wrong.
    mismatch_streak_cycles: int = 20
    # The drive's own view: its torque actual 0x6077 off the torque it was sent by more
    # than this, this many cycles in a row (it limits, derates, or does not apply it).
    torque_tracking_Nm: float = 0.05
    torque_tracking_cycles: int = 20
    # stale_cycles and overrun_streak looser than the gains' timing certificate allows run
    # only with this set (uncertified, warned at start-up); left out, both follow it.
    waive_timing_certificate: bool = False

    def __post_init__(self) -> None:
        _require_positive(self, "supervisor")
        if not self.soft_track_m < self.hard_track_m:
            raise ConfigError("[supervisor] soft_track_m must be below hard_track_m")


@dataclass(frozen=True)
class LoopParams:
    """How the cycle keeps time (DESIGN.md §3)."""

    # "loop": the loop sends SYNC; "bcm": the kernel's broadcast manager (SocketCAN only).
    sync_source: str = "loop"
    # Wait for the TPDOs this fraction of the period after SYNC; then count them missing.
    read_budget_fraction: float = 0.6
    # Sleep to this long before the deadline, then spin: steadier wake-ups, ~20 % of a core.
    spin_us: float = 200.0
    realtime_priority: int = 80
    # CPU to pin the loop to; -1 leaves it to the scheduler.
    cpu: int = -1
    # Wall seconds per plant second: 1 on a rig. A slow VM (the HIL suite under TCG) runs
    # the loop and `rtctl sim --slowdown` at the same factor; the plant sees the rate.
    slowdown: float = 1.0

    def __post_init__(self) -> None:
        if self.sync_source not in ("loop", "bcm"):
            raise ConfigError("[loop] sync_source must be 'loop' or 'bcm'")
        if not 0.05 <= self.read_budget_fraction <= 0.95:
            raise ConfigError("[loop] read_budget_fraction must be in [0.05, 0.95]")
        if not (math.isfinite(self.slowdown) and self.slowdown >= 1):
            raise ConfigError(f"[loop] slowdown must be >= 1 (wall s per plant s), not "
                              f"{self.slowdown:g}")
        if self.spin_us < 0 or not 1 <= self.realtime_priority <= 99:
            raise ConfigError("[loop] spin_us must be >= 0 and realtime_priority in 1..99")
        if self.cpu < -1:
            raise ConfigError(f"[loop] cpu must be a CPU number or -1 (any), not {self.cpu}")


class EstimatorKind(StrEnum):
    FINITE_DIFFERENCE = "finite_difference"  # the paper's backward difference
    FILTERED = "filtered"  # a first-order filtered derivative
    OBSERVER = "observer"  # a steady-state Kalman filter, stored in its gain file


# What the config may name for gain files that carry no estimator of their own.
CONFIG_ESTIMATORS = (EstimatorKind.FINITE_DIFFERENCE, EstimatorKind.FILTERED)


@dataclass(frozen=True)
class EstimatorParams:
    """The estimator for gain files that name none, and the observer design's noise."""

    kind: str = EstimatorKind.FINITE_DIFFERENCE.value
    cutoff_hz: float = 50.0  # the filtered derivative's, Hz
    # `rtctl gains synth`'s observer: sensor noise beyond the encoders' quantization
    # (1 sigma, counts), and the disturbance bounds' variance as process noise, times this.
    # 1000: the paper's bounds alone make an observer too slow to follow x0's release (max
    # |x_c| 0.1190 m vs 0.1185 m with finite differences, in lockstep); at 1000 it follows
    # it (0.11852 m) with 0.05 N*m of torque chatter, and holds 4 counts of noise.
    extra_sensor_noise_counts: float = 0.0
    process_noise_scale: float = 1000.0

    def __post_init__(self) -> None:
        if self.kind not in CONFIG_ESTIMATORS:
            raise ConfigError("[estimator] kind must be "
                              + " or ".join(repr(k.value) for k in CONFIG_ESTIMATORS)
                              + f", not {self.kind!r} (an observer comes in its gain file: "
                              "`rtctl gains synth` designs one)")
        if not (math.isfinite(self.extra_sensor_noise_counts)
                and 0 <= self.extra_sensor_noise_counts <= 1000):
            raise ConfigError("[estimator] extra_sensor_noise_counts must be in 0..1000, not "
                              f"{self.extra_sensor_noise_counts:g}")
        if not (math.isfinite(self.process_noise_scale)
                and 1e-6 <= self.process_noise_scale <= 1e6):
            raise ConfigError("[estimator] process_noise_scale must be in 1e-6..1e6, not "
                              f"{self.process_noise_scale:g}")
        if not (math.isfinite(self.cutoff_hz) and self.cutoff_hz > 0):
            raise ConfigError(f"[estimator] cutoff_hz must be > 0, not {self.cutoff_hz:g}")


@dataclass(frozen=True)
class PathParams:
    state_dir: str = "/var/lib/rtctl"
    control_socket: str = "/run/rtctl/control.sock"


@dataclass(frozen=True)
class TelemetryParams:
    """The telemetry process: Zenoh out, MCAP on disk (DESIGN.md §7)."""

    enabled: bool = True
    # json5 Zenoh config; relative paths are from the config file's directory.
    zenoh_config: str = "zenoh.json5"
    record: bool = True
    # Default: <state_dir>/recordings.
    record_dir: str = ""
    rotate_mb: float = 256.0
    chunk_kb: float = 256.0
    # State records per Zenoh message (1 kHz / 20 = 50 messages/s).
    state_batch: int = 20
    status_hz: float = 10.0

    def __post_init__(self) -> None:
        if self.state_batch < 1 or not self.status_hz > 0 or not self.rotate_mb > 0:
            raise ConfigError("[telemetry] state_batch >= 1, status_hz and rotate_mb > 0")


ACTUATOR_BANDS = ("deadzone", "hysteresis", "backlash", "quantization", "none")


@dataclass(frozen=True)
class SimParams:
    """The simulated rig: integration, initial state, actuator band, sensor noise."""

    rk4_substeps: int = 10
    x0: tuple[float, ...] = (-0.117, 0.0, -0.014, 0.128)
    # Figure 1's band of width ±deadzone_Nm: which nonlinearity fills it.
    actuator_band: str = "deadzone"
    # "sinusoid" (the paper's motion, [platform]) or a CSV file of t_s, x_p_m, z_p_m.
    platform_profile: str = "sinusoid"
    platform_scale: float = 1.0
    encoder_noise_counts: float = 0.0
    seed: int = 0
    # The stick is held at x0 (a hand on the rig) until the drive is first enabled.
    hold_until_enabled: bool = True
    # A disabled servo drive shorts its motor (dynamic brake): -b * motor speed, N*m/(rad/s).
    dynamic_brake_Nm_per_radps: float = 0.002
    # A rig other than [sensors] says, for `rtctl commission` to find out: the stick encoder
    # counting the other way, both zeros elsewhere, Coulomb friction at the motor, and a
    # drive whose 0x6064 counts position units of its feed constant 0x6092 (0: encoder
    # increments, [sensors] cart_counts_per_rev per turn).
    stick_sign_flipped: bool = False
    stick_zero_offset_counts: int = 0
    cart_zero_offset_m: float = 0.0
    coulomb_friction_Nm: float = 0.0
    feed_constant_counts_per_rev: int = 0
    # The drive the simulator plays, as its EDS/DCF (relative to this file): another make,
    # its PDO maps fixed, say. "": the project's (drivers/eds/cia402_drive.eds).
    drive_eds: str = ""
    # A plant other than [plant] says, for `rtctl identify` to find out: its masses, the
    # stick's half-length and the deadzone times these, and viscous friction at the cart.
    cart_mass_scale: float = 1.0
    stick_mass_scale: float = 1.0
    stick_half_length_scale: float = 1.0
    deadzone_scale: float = 1.0
    viscous_friction_N_per_mps: float = 0.0

    def __post_init__(self) -> None:
        for name in ("cart_mass_scale", "stick_mass_scale", "stick_half_length_scale",
                     "deadzone_scale"):
            if not 0.1 <= getattr(self, name) <= 10:
                raise ConfigError(f"[sim] {name} must be in 0.1..10, got {getattr(self, name)}")
        if not 0 <= self.viscous_friction_N_per_mps <= 1000:
            raise ConfigError("[sim] viscous_friction_N_per_mps must be in 0..1000 N/(m/s), got "
                              f"{self.viscous_friction_N_per_mps:g}")
        if self.rk4_substeps < 1:
            raise ConfigError("[sim] rk4_substeps must be >= 1")
        if len(self.x0) != 4:
            raise ConfigError("[sim] x0 must have 4 entries: x_c m, xdot_c m/s, theta rad, "
                              "thetadot rad/s")
        if self.actuator_band not in ACTUATOR_BANDS:
            raise ConfigError(f"[sim] actuator_band must be one of {ACTUATOR_BANDS}")
        if self.platform_scale < 0 or self.encoder_noise_counts < 0:
            raise ConfigError("[sim] platform_scale and encoder_noise_counts must be >= 0")
        if self.coulomb_friction_Nm < 0 or self.feed_constant_counts_per_rev < 0:
            raise ConfigError("[sim] coulomb_friction_Nm and feed_constant_counts_per_rev must "
                              "be >= 0")
        if abs(self.cart_zero_offset_m) >= 0.1:
            raise ConfigError(f"[sim] cart_zero_offset_m = {self.cart_zero_offset_m:g} m: "
                              "within +/-0.1 m, or the track's centre is off the track")


@dataclass(frozen=True)
class RigConfig:
    rig: RigInfo = field(default_factory=RigInfo)
    plant: PlantParams = field(default_factory=PlantParams)
    plant_intervals: PlantIntervals = field(default_factory=PlantIntervals)
    platform: PlatformMotion = field(default_factory=PlatformMotion)
    control: ControlParams = field(default_factory=ControlParams)
    design: DesignParams = field(default_factory=DesignParams)
    bus: BusParams = field(default_factory=BusParams)
    drive: DriveParams = field(default_factory=DriveParams)
    encoder: EncoderParams = field(default_factory=EncoderParams)
    sensors: SensorParams = field(default_factory=SensorParams)
    commissioning: CommissioningParams = field(default_factory=CommissioningParams)
    sim: SimParams = field(default_factory=SimParams)
    supervisor: SupervisorParams = field(default_factory=SupervisorParams)
    loop: LoopParams = field(default_factory=LoopParams)
    estimator: EstimatorParams = field(default_factory=EstimatorParams)
    paths: PathParams = field(default_factory=PathParams)
    telemetry: TelemetryParams = field(default_factory=TelemetryParams)
    source: str = ""  # the file this was read from (for relative paths in it)
    # (table, key) of each key the file left out: it took its field's default.
    defaulted: tuple[tuple[str, str], ...] = ()


NOT_KEYS = {"source", "defaulted"}  # RigConfig fields that are not read from the file

# Units of the key suffixes, longest first, for the defaults line.
_UNITS = sorted({"_m": "m", "_s": "s", "_ms": "ms", "_us": "us", "_hz": "Hz", "_Nm": "N*m",
                 "_mNm": "mN*m", "_kg": "kg", "_mps2": "m/s^2", "_mps": "m/s", "_rad": "rad",
                 "_radps": "rad/s", "_mb": "MiB", "_kb": "KiB", "_m_per_rev": "m/rev",
                 "_counts": "counts", "_counts_per_rev": "counts/rev",
                 "_Nm_per_radps": "N*m/(rad/s)",
                 "_Nm_per_s": "N*m/s", "_N": "N", "_N_per_mps": "N/(m/s)"}.items(),
               key=lambda kv: -len(kv[0]))


def _default(f: dataclasses.Field) -> Any:
    return f.default_factory() if f.default is dataclasses.MISSING else f.default


def _with_unit(table: str, key: str, value: Any) -> str:
    unit = next((u for suffix, u in _UNITS if key.endswith(suffix)), "")
    shown = f"{value:g}" if isinstance(value, float) else repr(value)
    return f"[{table}] {key} = {shown}" + (f" {unit}" if unit else "")


def _require_positive(obj: Any, table: str, may_be_zero: tuple[str, ...] = ()) -> None:
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if isinstance(value, bool) or not isinstance(value, int | float):
            continue
        if f.name in may_be_zero:
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"[{table}] {f.name} must be a finite number >= 0, got "
                                  f"{value}")
        elif not (math.isfinite(value) and value > 0):
            raise ConfigError(f"[{table}] {f.name} must be a finite number > 0, got {value}")


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _build(cls: type, table: dict[str, Any], where: str, defaulted: list[tuple[str, str]],
           name_of_table: str = "") -> Any:
    """Build dataclass `cls` from a TOML table, refusing unknown keys and wrong types;
    every key left out is added to `defaulted` as (table, key)."""
    hints = get_type_hints(cls)
    fields = [f for f in dataclasses.fields(cls) if f.name not in NOT_KEYS]
    known = {f.name for f in fields}
    unknown = sorted(set(table) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {sorted(known)}")
    for f in fields:
        if f.name in table:
            continue
        if dataclasses.is_dataclass(hints[f.name]):
            _build(hints[f.name], {}, f"{where} [{f.name}]", defaulted, f.name)
        else:
            defaulted.append((name_of_table, f.name))
    kwargs: dict[str, Any] = {}
    for name, value in table.items():
        expected = hints[name]
        if dataclasses.is_dataclass(expected):
            if not isinstance(value, dict):
                raise ConfigError(f"{where}: [{name}] must be a table")
            kwargs[name] = _build(expected, value, f"{where} [{name}]", defaulted, name)
        elif expected is float:
            if not _is_number(value) or not math.isfinite(value):
                raise ConfigError(f"{where}: {name} must be a finite number, got {value!r}")
            kwargs[name] = float(value)
        elif expected is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"{where}: {name} must be an integer, got {value!r}")
            kwargs[name] = value
        elif expected == tuple[float, ...]:
            if not isinstance(value, list) or not all(
                    _is_number(v) and math.isfinite(v) for v in value):
                raise ConfigError(f"{where}: {name} must be a list of finite numbers, got "
                                  f"{value!r}")
            kwargs[name] = tuple(float(v) for v in value)
        elif not isinstance(value, expected):
            raise ConfigError(
                f"{where}: {name} must be {expected.__name__}, got {type(value).__name__}"
            )
        else:
            kwargs[name] = value
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def load_config(path: str | Path | None = None) -> RigConfig:
    """Read a rig config; `None` reads the packaged `configs/rig.toml` (the paper's rig)."""
    path = Path(path) if path is not None else DEFAULT_CONFIG
    raw = read_bounded(path, MAX_CONFIG_BYTES, "a rig config",
                       lambda text: ConfigError(f"{path}: {text}"))
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte offset {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    defaulted: list[tuple[str, str]] = []
    cfg = _build(RigConfig, data, str(path), defaulted)
    problems = check_config(cfg)
    cfg = dataclasses.replace(cfg, source=str(path.resolve()))
    problems += [p for key in ("drive", "encoder", "sim") if (p := eds_problem(cfg, key))]
    problems += named_file_problems(cfg)
    if problems:
        raise ConfigError(f"{path}: " + "; ".join(problems))
    return dataclasses.replace(cfg, defaulted=tuple(defaulted))


def defaults_line(cfg: RigConfig, unused: Collection[str] = ()) -> str:
    """"config F: defaults used for [loop] spin_us = 200 us, ...": each key the file left
    out that still holds its default, so not one replaced since (--slowdown, --state-dir),
    nor any of the tables `unused` names (the [estimator] a gain file's own stands in for);
    "" when there is none. A process logs it once, at start-up."""
    shown = []
    for table, key in cfg.defaulted:
        params = getattr(cfg, table)
        default = _default(next(f for f in dataclasses.fields(params) if f.name == key))
        if table not in unused and getattr(params, key) == default:
            shown.append(_with_unit(table, key, default))
    return f"config {cfg.source}: defaults used for {', '.join(shown)}" if shown else ""


def set_in_file(cfg: RigConfig, table: str, key: str) -> bool:
    """Whether `[table] key` holds a value of its own: the file's, or one replaced since
    (--slowdown, a test's), not the default of a key the file left out."""
    params = getattr(cfg, table)
    default = _default(next(f for f in dataclasses.fields(params) if f.name == key))
    return (table, key) not in cfg.defaulted or getattr(params, key) != default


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
    for key, timeout_ms in (("[supervisor] heartbeat_timeout_ms", sup.heartbeat_timeout_ms),
                            ("[bus] heartbeat_timeout_ms", bus.heartbeat_timeout_ms)):
        if timeout_ms <= bus.heartbeat_ms:
            problems.append(f"{key} = {timeout_ms} ms must exceed [bus] heartbeat_ms = "
                            f"{bus.heartbeat_ms} ms, or every heartbeat is late")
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


# What the drivers are given: drivers/ knows nothing of this module, so the config is
# turned into their own small dataclasses here.

def heartbeats(bus: BusParams) -> Heartbeats:
    return Heartbeats(heartbeat_ms=bus.heartbeat_ms, heartbeat_timeout_ms=bus.heartbeat_timeout_ms,
                      master_node_id=bus.master_node_id)


def identity(dev: DeviceParams, table: str) -> Identity:
    return Identity(dev.vendor_id, dev.product_code, None if dev.revision < 0 else dev.revision,
                    f"[{table}] vendor_id, product_code"
                    + ("" if dev.revision < 0 else ", revision"))


def eds_problem(cfg: RigConfig, key: str) -> str:
    """Why `key`'s EDS/DCF ("drive", "encoder": [table] eds; "sim": [sim] drive_eds) cannot
    be read, or "" (the project's own needs no check)."""
    name = cfg.sim.drive_eds if key == "sim" else getattr(cfg, key).eds
    if not name:
        return ""
    path = _beside_config(cfg, name)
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
        base = Path(cfg.source).parent if cfg.source else Path.cwd()
        named.append(("[telemetry] zenoh_config", z, base / z, "a Zenoh config (JSON5)",
                      MAX_ZENOH_CONFIG_BYTES))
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


def _beside_config(cfg: RigConfig, name: str) -> str:
    """A file a config names, relative to the config's directory."""
    return str(Path(cfg.source).parent / name if cfg.source else Path(name))


def device_eds(cfg: RigConfig, dev: DeviceParams, default: str) -> str:
    """The EDS/DCF a device is read with: the project's, or [..] eds from the config's dir."""
    return _beside_config(cfg, dev.eds) if dev.eds else default


def sim_drive_eds(cfg: RigConfig) -> str:
    """The EDS/DCF of the drive the simulator plays: [sim] drive_eds, else the project's."""
    return _beside_config(cfg, cfg.sim.drive_eds) if cfg.sim.drive_eds else cia402.EDS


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


def with_slowdown(cfg: RigConfig, slowdown: float | None) -> RigConfig:
    """The config with `--slowdown` in place of [loop] slowdown, if one was given (checked
    like the config's own)."""
    if slowdown is None:
        return cfg
    return dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, slowdown=slowdown))
