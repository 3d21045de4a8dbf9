"""The rig config's tables as frozen dataclasses: every key, its default, its unit (in its
name) and what it may hold (declared with `allowed`, checked by `Table`). A table's
`__post_init__` holds only the rules that tie its keys together."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from enum import StrEnum
from importlib import resources
from pathlib import Path

from rtctl.config.rules import (
    NODE_ID,
    NOT_NEGATIVE,
    POSITIVE,
    REVISION,
    SCALE,
    UNSIGNED32,
    ConfigError,
    Table,
    allowed,
)


def configs_dir() -> Path:
    """The configs shipped as rtctl's package data (a checkout's configs/ links to them)."""
    # A directory, not a Traversable: a config names files beside it (zenoh_config), and
    # pip installs a wheel unpacked, so the package's data is always one.
    return Path(str(resources.files("rtctl") / "configs"))


DEFAULT_CONFIG = configs_dir() / "rig.toml"


# What each file a config names may weigh: far above any real one, far below harm.
MAX_CONFIG_BYTES = 1 << 20
MAX_EDS_BYTES = 4 << 20  # a vendor's EDS/DCF with every object: a few hundred kB
MAX_ZENOH_CONFIG_BYTES = 1 << 20
MAX_PLATFORM_PROFILE_BYTES = 64 << 20  # rows of t_s,x_p_m,z_p_m: hours of motion at 1 kHz


RIG_NAME = r"[A-Za-z0-9_-]{1,64}"  # [rig] name: one Zenoh key chunk, no wildcard


@dataclass(frozen=True)
class RigInfo(Table):
    NAME = "rig"
    # One chunk of a Zenoh key (rtctl/<name>/status): letters, digits, "-" and "_".
    name: str = "pendulum"

    def __post_init__(self) -> None:
        if not re.fullmatch(RIG_NAME, self.name):
            raise ConfigError(f"[rig] name must be 1 to 64 letters, digits, '-' or '_' (it "
                              f"names the rig's Zenoh keys rtctl/<name>/...), got {self.name!r}")


@dataclass(frozen=True)
class PlantParams(Table):
    """Physical parameters of the rig (paper Table 1)."""

    NAME, NUMBERS = "plant", POSITIVE
    stick_half_length_m: float = 0.16
    stick_mass_kg: float = 0.48
    cart_mass_kg: float = 5.73
    ballscrew_pitch_m_per_rev: float = 0.02
    ballscrew_efficiency: float = allowed(0.9, above=0, most=1)
    gravity_mps2: float = 9.8
    track_half_length_m: float = 0.15
    deadzone_Nm: float = 0.0228
    # Friction at the cart, beyond the paper: `rtctl identify` measures both. Coulomb
    # friction widens the actuator band (as torque, with the deadzone); viscous damps A.
    coulomb_friction_N: float = allowed(0.0, **NOT_NEGATIVE)
    viscous_friction_N_per_mps: float = allowed(0.0, **NOT_NEGATIVE)


FRICTIONS = ("coulomb_friction_N", "viscous_friction_N_per_mps")
# The [plant] keys whose uncertainty a design can take over, as [low, high] intervals: all
# that shape A, B_u or the actuator band (pitch, gravity and track are known exactly).
INTERVAL_KEYS = ("cart_mass_kg", "stick_mass_kg", "stick_half_length_m",
                 "ballscrew_efficiency", "deadzone_Nm", *FRICTIONS)


@dataclass(frozen=True)
class PlantIntervals(Table):
    """[plant_intervals]: what the rig's parameters may be, [low, high] in the units of the
    [plant] key of the same name (`rtctl identify` writes its 95 % intervals here). The
    design's polytope takes every corner; a key left out is known exactly."""

    NAME = "plant_intervals"
    cart_mass_kg: tuple[float, ...] = ()
    stick_mass_kg: tuple[float, ...] = ()
    stick_half_length_m: tuple[float, ...] = ()
    ballscrew_efficiency: tuple[float, ...] = ()
    deadzone_Nm: tuple[float, ...] = ()
    coulomb_friction_N: tuple[float, ...] = ()
    viscous_friction_N_per_mps: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        super().__post_init__()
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
class PlatformMotion(Table):
    """Translational platform motion: x_p = a sin(2πt/T), z_p = z0 + a sin(2πt/T)."""

    NAME = "platform"
    x_amplitude_m: float = allowed(0.1, **NOT_NEGATIVE)
    x_period_s: float = allowed(10.0, above=0)
    z_offset_m: float = 0.8
    z_amplitude_m: float = allowed(0.1, **NOT_NEGATIVE)
    z_period_s: float = allowed(10.0, above=0)

    @property
    def x_accel_bound_mps2(self) -> float:
        return self.x_amplitude_m * (2 * math.pi / self.x_period_s) ** 2

    @property
    def z_accel_bound_mps2(self) -> float:
        return self.z_amplitude_m * (2 * math.pi / self.z_period_s) ** 2


@dataclass(frozen=True)
class ControlParams(Table):
    NAME, NUMBERS = "control", POSITIVE
    rate_hz: float = 1000.0
    torque_limit_Nm: float = 8.0
    # The deadzone's inverse: u + this·sign(u) out; a design's band is |deadzone - this|.
    deadzone_compensation_Nm: float = allowed(0.0, least=0, most=1.0)


@dataclass(frozen=True)
class DesignParams(Table):
    """Inputs of the offline gain design (problem (33) and its variants)."""

    NAME, NUMBERS = "design", POSITIVE
    gamma0: float = 20.0
    weight_tau_inv: float = 50.0
    weight_Y: float = 1.0
    lmi_margin: float = 1e-6

    @property
    def check_tol(self) -> float:
        """The tolerance of every judgement (synth, verify, install, the daemon): a strict
        LMI passes as v <= -check_tol. A tenth of the margin synthesis imposes, so that a
        certificate still passes once its numbers are rounded into the gain file."""
        return self.lmi_margin / 10


@dataclass(frozen=True)
class BusParams(Table):
    """The CAN bus and the CANopen network on it (DESIGN.md §4)."""

    NAME, NUMBERS = "bus", POSITIVE
    interface: str = "virtual"
    channel: str = "rtctl"
    bitrate: int = 1_000_000
    master_node_id: int = allowed(127, **NODE_ID)
    drive_node_id: int = allowed(1, **NODE_ID)
    encoder_node_id: int = allowed(2, **NODE_ID)
    heartbeat_ms: int = 100
    # A heartbeat older than this is lost, both ways: a device that misses the master's
    # stops the torque (0x1016), and the supervisor trips HEARTBEAT_LOST on a device's.
    heartbeat_timeout_ms: int = 300
    # The drive stops the torque when no RPDO/SYNC arrives this long (0x1400:05).
    rpdo_timeout_ms: int = 20

    def __post_init__(self) -> None:
        super().__post_init__()
        ids = {self.master_node_id, self.drive_node_id, self.encoder_node_id}
        if len(ids) != 3:
            raise ConfigError("[bus] master_node_id, drive_node_id and encoder_node_id must "
                              "differ")


@dataclass(frozen=True)
class DeviceParams(Table):
    """One CANopen device as the rig has it: its EDS/DCF and the identity (0x1018) it must
    report at start-up, or the daemon refuses it. The defaults are the simulated devices'
    (the project's EDS files); a real rig gives its vendor's file and values."""

    # "": the project's EDS (what the simulator serves); else a path, relative to this file.
    NAME = "device"
    eds: str = ""
    vendor_id: int = allowed(0, **UNSIGNED32)
    product_code: int = allowed(0, **UNSIGNED32)
    revision: int = allowed(-1, **REVISION)  # -1: any revision


@dataclass(frozen=True)
class DriveParams(DeviceParams):
    """[drive]: the servo drive (CiA 402)."""

    NAME = "drive"
    product_code: int = allowed(0x402, **UNSIGNED32)
    revision: int = allowed(0x00010000, **REVISION)


@dataclass(frozen=True)
class EncoderParams(DeviceParams):
    """[encoder]: the stick's encoder (CiA 406)."""

    NAME = "encoder"
    product_code: int = allowed(0x406, **UNSIGNED32)
    revision: int = allowed(0x00010000, **REVISION)


@dataclass(frozen=True)
class SensorParams(Table):
    """Counts ↔ SI units of the two encoders and the drive's torque unit."""

    NAME = "sensors"
    cart_counts_per_rev: int = allowed(10000, above=0)
    stick_counts_per_rev: int = allowed(10000, above=0)
    cart_sign: int = allowed(1, one_of=(1, -1))
    stick_sign: int = allowed(1, one_of=(1, -1))
    cart_zero_counts: int = 0
    stick_zero_counts: int = 0
    # 0x6076: 0x6071/0x6077 are in per mille of this.
    rated_torque_mNm: int = allowed(2000, above=0)


@dataclass(frozen=True)
class CommissioningParams(Table):
    """`rtctl commission` (DESIGN.md §11): how it moves the rig, and whether the daemon needs
    its record to arm."""

    NAME, NUMBERS = "commissioning", POSITIVE
    # A real rig's daemon arms only with a commissioning record of the devices on its bus;
    # the simulator's config waives it ([sensors] are then taken as they are).
    required: bool = True
    # The drive's torque limit 0x6072 during commissioning: what a stalled cart pushes the
    # end stop with, and all the torque a crashed `rtctl commission` can leave on.
    torque_limit_Nm: float = allowed(0.3, above=0, most=1.0,
                                     why="homing pushes an end stop with it")
    homing_speed_mps: float = allowed(0.03, above=0, most=0.1,
                                      why="the cart meets the end stops at it")
    breakaway_ramp_Nm_per_s: float = 0.05
    # The cart has broken away once it moved this far from where the ramp began.
    breakaway_move_m: float = 0.0002
    # The stick held upright: read this long; steady if it spans at most this many counts.
    stick_hold_s: float = 2.0
    stick_steady_counts: int = 10
    # The tilt that shows the stick's sign: at least this far from the zero.
    stick_tilt_rad: float = 0.05


@dataclass(frozen=True)
class SupervisorParams(Table):
    """Thresholds of the interlocks of DESIGN.md §5."""

    NAME, NUMBERS = "supervisor", POSITIVE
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
        super().__post_init__()
        if not self.soft_track_m < self.hard_track_m:
            raise ConfigError("[supervisor] soft_track_m must be below hard_track_m")


@dataclass(frozen=True)
class LoopParams(Table):
    """How the cycle keeps time (DESIGN.md §3)."""

    NAME = "loop"
    # "loop": the loop sends SYNC; "bcm": the kernel's broadcast manager (SocketCAN only).
    sync_source: str = allowed("loop", one_of=("loop", "bcm"))
    # Wait for the TPDOs this fraction of the period after SYNC; then count them missing.
    read_budget_fraction: float = allowed(0.6, least=0.05, most=0.95)
    # Sleep to this long before the deadline, then spin: steadier wake-ups, ~20 % of a core.
    spin_us: float = allowed(200.0, **NOT_NEGATIVE)
    realtime_priority: int = allowed(80, least=1, most=99, why="SCHED_FIFO's priorities")
    # CPU to pin the loop to; -1 leaves it to the scheduler.
    cpu: int = allowed(-1, least=-1, why="a CPU number, or -1 for any")
    # Wall seconds per plant second: 1 on a rig. A slow VM (the HIL suite under TCG) runs
    # the loop and `rtctl sim --slowdown` at the same factor; the plant sees the rate.
    slowdown: float = allowed(1.0, least=1, why="wall s per plant s")


class EstimatorKind(StrEnum):
    FINITE_DIFFERENCE = "finite_difference"  # the paper's backward difference
    FILTERED = "filtered"  # a first-order filtered derivative
    OBSERVER = "observer"  # a steady-state Kalman filter, stored in its gain file


# What the config may name for gain files that carry no estimator of their own.
CONFIG_ESTIMATORS = (EstimatorKind.FINITE_DIFFERENCE, EstimatorKind.FILTERED)


@dataclass(frozen=True)
class EstimatorParams(Table):
    """The estimator for gain files that name none, and the observer design's noise."""

    NAME = "estimator"
    kind: str = allowed(EstimatorKind.FINITE_DIFFERENCE.value, one_of=CONFIG_ESTIMATORS,
                        why="an observer comes in its gain file: `rtctl gains synth` "
                            "designs one")
    cutoff_hz: float = allowed(50.0, above=0)  # the filtered derivative's, Hz
    # `rtctl gains synth`'s observer: sensor noise beyond the encoders' quantization
    # (1 sigma, counts), and the disturbance bounds' variance as process noise, times this.
    # 1000: the paper's bounds alone make an observer too slow to follow x0's release (max
    # |x_c| 0.1190 m vs 0.1185 m with finite differences, in lockstep); at 1000 it follows
    # it (0.11852 m) with 0.05 N*m of torque chatter, and holds 4 counts of noise.
    extra_sensor_noise_counts: float = allowed(0.0, least=0, most=1000)
    process_noise_scale: float = allowed(1000.0, least=1e-6, most=1e6)


@dataclass(frozen=True)
class PathParams(Table):
    NAME = "paths"
    state_dir: str = "/var/lib/rtctl"
    control_socket: str = "/run/rtctl/control.sock"


@dataclass(frozen=True)
class TelemetryParams(Table):
    """The telemetry process: Zenoh out, MCAP on disk (DESIGN.md §7)."""

    NAME, NUMBERS = "telemetry", POSITIVE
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


ACTUATOR_BANDS = ("deadzone", "hysteresis", "backlash", "quantization", "none")


@dataclass(frozen=True)
class SimParams(Table):
    """The simulated rig: integration, initial state, actuator band, sensor noise."""

    NAME = "sim"
    rk4_substeps: int = allowed(10, least=1)
    x0: tuple[float, ...] = (-0.117, 0.0, -0.014, 0.128)
    # Figure 1's band of width ±deadzone_Nm: which nonlinearity fills it.
    actuator_band: str = allowed("deadzone", one_of=ACTUATOR_BANDS)
    # "sinusoid" (the paper's motion, [platform]) or a CSV file of t_s, x_p_m, z_p_m.
    platform_profile: str = "sinusoid"
    platform_scale: float = allowed(1.0, **NOT_NEGATIVE)
    encoder_noise_counts: float = allowed(0.0, **NOT_NEGATIVE)
    seed: int = 0
    # The stick is held at x0 (a hand on the rig) until the drive is first enabled.
    hold_until_enabled: bool = True
    # A disabled servo drive shorts its motor (dynamic brake): -b * motor speed, N*m/(rad/s).
    dynamic_brake_Nm_per_radps: float = allowed(0.002, **NOT_NEGATIVE)
    # A rig other than [sensors] says, for `rtctl commission` to find out: the stick encoder
    # counting the other way, both zeros elsewhere, Coulomb friction at the motor, and a
    # drive whose 0x6064 counts position units of its feed constant 0x6092 (0: encoder
    # increments, [sensors] cart_counts_per_rev per turn).
    stick_sign_flipped: bool = False
    stick_zero_offset_counts: int = 0
    cart_zero_offset_m: float = allowed(0.0, above=-0.1, below=0.1,
                                        why="else the track's centre is off the track")
    coulomb_friction_Nm: float = allowed(0.0, **NOT_NEGATIVE)
    feed_constant_counts_per_rev: int = allowed(0, **NOT_NEGATIVE)
    # The drive the simulator plays, as its EDS/DCF (relative to this file): another make,
    # its PDO maps fixed, say. "": the project's (drivers/eds/cia402_drive.eds).
    drive_eds: str = ""
    # A plant other than [plant] says, for `rtctl identify` to find out: its masses, the
    # stick's half-length and the deadzone times these, and viscous friction at the cart.
    cart_mass_scale: float = allowed(1.0, **SCALE)
    stick_mass_scale: float = allowed(1.0, **SCALE)
    stick_half_length_scale: float = allowed(1.0, **SCALE)
    deadzone_scale: float = allowed(1.0, **SCALE)
    viscous_friction_N_per_mps: float = allowed(0.0, least=0, most=1000)

    def __post_init__(self) -> None:
        super().__post_init__()
        if len(self.x0) != 4:
            raise ConfigError("[sim] x0 must have 4 entries: x_c m, xdot_c m/s, theta rad, "
                              "thetadot rad/s")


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
