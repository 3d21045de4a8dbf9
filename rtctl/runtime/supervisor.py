"""The supervisor: modes, interlocks and latched faults (DESIGN.md §5).

Modes: IDLE (drive disabled) → ARMED (enabled, zero torque, waiting for the state to enter
the certified set) → RUNNING (u = Kx) → STOPPING → IDLE; any interlock → FAULT, latched
with its cause until an explicit reset, which is refused while the cause persists (the
LinuxCNC estop_latch). `update` is called once per cycle with that cycle's slots and
decides the torque and the drive's target for the RPDO of the same cycle.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from dataclasses import dataclass
from enum import IntEnum

from rtctl.config import BusParams, SupervisorParams
from rtctl.errors import RtctlError
from rtctl.vocabulary import Cause, Mode
from rtctl_drivers import cia402
from rtctl_drivers.cia402 import PowerState

# How each cause stops the drive, in the RPDO of the cycle that detects it.
REACTION = {
    Cause.SOFT_TRACK: cia402.QUICK_STOP,
    Cause.ENCODER_STALE: cia402.QUICK_STOP,
    Cause.ENCODER_IMPLAUSIBLE: cia402.QUICK_STOP,
    Cause.OVERRUN: cia402.QUICK_STOP,
    Cause.LEFT_CERTIFIED_SET: cia402.QUICK_STOP,
    Cause.EMCY: cia402.QUICK_STOP,
    Cause.DRIVE_NOT_ENABLED: cia402.QUICK_STOP,
    Cause.MODEL_MISMATCH: cia402.QUICK_STOP,
    Cause.TORQUE_TRACKING: cia402.QUICK_STOP,
    Cause.HARD_TRACK: cia402.DISABLE_NOW,
    Cause.STICK_ANGLE: cia402.DISABLE_NOW,
    Cause.DRIVE_FAULT: cia402.DISABLE_NOW,
    Cause.HEARTBEAT_LOST: cia402.DISABLE_NOW,
}


class Request(IntEnum):
    NONE = 0
    ARM = 1
    STOP = 2
    RESET = 3


@dataclass
class Slots:
    """What the loop hands the supervisor each cycle (filled in place, never reallocated)."""

    xc: float = 0.0
    xc_dot: float = 0.0
    theta: float = 0.0
    xPx: float = 0.0
    u: float = 0.0  # K x̂ plus the excitation, N·m
    excitation_Nm: float = 0.0  # the excitation's share of u
    statusword: int = 0
    drive_missing: int = 0  # consecutive cycles without the drive's TPDO
    encoder_missing: int = 0
    # Apparent speeds between this reading and the last one that arrived, |Δ| / Δt, with
    # the encoders' quantization taken off |Δ|.
    cart_speed_mps: float = 0.0
    stick_rate_radps: float = 0.0
    heartbeat_age_s: float = 0.0  # the older of the two devices' heartbeats
    emcy_count: int = 0
    late_streak: int = 0
    # The observer's innovations this cycle, reading − prediction (m, rad); 0 where no
    # reading corrected it, and always with an estimator that predicts none.
    innovation_m: float = 0.0
    innovation_rad: float = 0.0
    # The drive's torque actual 0x6077 (N*m) in this cycle's reply; False: no reply.
    torque_actual_Nm: float = 0.0
    torque_reported: bool = False


class TimingLimitsError(RtctlError):
    """The config sets a timing interlock looser than the gains' timing certificate."""


@dataclass(frozen=True)
class TimingLimits:
    """The timing interlocks in effect with one gain file, and where they come from."""

    stale_cycles: int
    overrun_streak: int
    source: str  # a line for the start-up log and the swap's event
    waived: str = ""  # what runs looser than certified ([supervisor] waive_timing_certificate)


TIMING_KEYS = ("stale_cycles", "overrun_streak")


def timing_limits(params: SupervisorParams, given: Collection[str],
                  certified: Mapping[str, int] | None, gains_id: str) -> TimingLimits:
    """stale_cycles and overrun_streak: a key the config leaves out takes the certificate's
    limit (`certified`: None when the gains have none that holds here; then the config's
    values, defaults included, as they are); a key it sets is kept if no looser, and a looser
    one is refused unless waived."""
    if certified is None:
        return TimingLimits(params.stale_cycles, params.overrun_streak,
                            f"the config's ({gains_id} has no timing certificate that holds "
                            "here)")
    out, from_cert, loose = {}, [], []
    for key in TIMING_KEYS:
        value, allowed = getattr(params, key), certified[key]
        if key not in given:
            out[key] = allowed
            from_cert.append(key)
        else:
            out[key] = value
            if value > allowed:
                loose.append(f"[supervisor] {key} = {value} is looser than {allowed}, the "
                             f"most the timing certificate of {gains_id} allows")
    if loose and not params.waive_timing_certificate:
        raise TimingLimitsError("; ".join(loose) + ": set it no looser, or [supervisor] "
                                "waive_timing_certificate = true to run uncertified")
    source = (f"{', '.join(from_cert)} from the timing certificate of {gains_id}"
              if from_cert else "the config's")
    waived = ("; ".join(loose) + " (waived: [supervisor] waive_timing_certificate = true)"
              if loose else "")
    return TimingLimits(out["stale_cycles"], out["overrun_streak"], source, waived)


class Supervisor:
    """The mode machine and the interlocks (DESIGN.md §5), updated once a cycle by the loop.

    `update` reads the cycle's Slots (positions m and rad, speeds m/s and rad/s, x'Px, the
    statusword, the control law's torque `u` in N*m) and sets `mode`, `cause`, the CiA 402
    `target` and `torque_Nm`: the torque to send, clamped to ±torque_limit_Nm, zero unless
    RUNNING. Streaks count cycles of `period_s` (s of plant time).
    """

    ARM_TIMEOUT_CYCLES = 500  # ARMED this long with the drive not enabled: DRIVE_NOT_ENABLED

    def __init__(self, params: SupervisorParams, period_s: float, torque_limit_Nm: float,
                 heartbeat_timeout_ms: int = BusParams.heartbeat_timeout_ms) -> None:
        self.p = params
        self.heartbeat_timeout_s = heartbeat_timeout_ms / 1000  # [bus]'s, as the devices'
        # The timing interlocks: the config's, or the running gains' timing certificate's.
        self.stale_cycles, self.overrun_streak = params.stale_cycles, params.overrun_streak
        self.period_s = period_s
        self.torque_limit_Nm = torque_limit_Nm
        self.mode = Mode.IDLE
        self.cause = Cause.NONE
        self.cause_figures = ""  # what the interlock saw when it tripped, with units
        # Set by the daemon at start-up: why this rig may not arm at all (not commissioned).
        self.arm_refusal = ""
        self.target = cia402.DISABLED
        self.torque_Nm = 0.0
        self.saturated_cycles = 0
        self.left_set_events = 0
        self._left_streak = 0
        self._armed_cycles = 0
        self._emcy_seen = 0
        self._reset_cycles = 0
        # The innovations' exponential means (m, rad), from the arm on.
        self.mismatch_m = self.mismatch_rad = 0.0
        self._mismatch_a = 1.0 / params.mismatch_window_cycles
        self._off_torque_streak = 0
        self._off_torque = (0.0, 0.0)  # the last cycle off: reported, sent (N*m)
        self._mismatch_streak = 0

    # -- commands, at a cycle boundary -----------------------------------------------------
    def request(self, req: Request, s: Slots) -> tuple[bool, str]:
        if req == Request.ARM:
            if self.arm_refusal:
                return False, self.arm_refusal
            if self.mode != Mode.IDLE:
                return False, f"cannot arm in {self.mode.name}: arm works from IDLE"
            self.mode = Mode.ARMED
            self._armed_cycles = 0
            self.mismatch_m = self.mismatch_rad = 0.0
            self._off_torque_streak = self._mismatch_streak = 0
            return True, "armed: enabling the drive at zero torque, waiting for x'Px <= 1"
        if req == Request.STOP:
            if self.mode in (Mode.ARMED, Mode.RUNNING):
                self.mode = Mode.STOPPING
                return True, "stopping: zero torque, drive disabled"
            return True, f"nothing to stop in {self.mode.name}"
        if req == Request.RESET:
            if self.mode != Mode.FAULT:
                return False, f"no fault to reset (mode {self.mode.name})"
            persists = self._cause_persists(s)
            if persists:
                return False, f"refused: {self.cause.name} persists ({persists})"
            self._reset_cycles = 1
            return True, f"fault {self.cause.name} reset"
        return False, "unknown request"

    def _cause_persists(self, s: Slots) -> str:
        p, c = self.p, self.cause
        if c in (Cause.SOFT_TRACK, Cause.HARD_TRACK) and abs(s.xc) >= p.soft_track_m:
            return f"|x_c| = {abs(s.xc):.4f} m >= soft limit {p.soft_track_m} m"
        if c == Cause.STICK_ANGLE and abs(s.theta) >= p.stick_angle_rad:
            return f"|theta| = {abs(s.theta):.3f} rad >= {p.stick_angle_rad} rad"
        # Stale as the interlock counts it: a reply missed now and then is a working device.
        if c == Cause.ENCODER_STALE and self.stale(s):
            return self._figures(c, s)
        if c == Cause.HEARTBEAT_LOST and s.heartbeat_age_s > self.heartbeat_timeout_s:
            return f"no heartbeat for {s.heartbeat_age_s * 1000:.0f} ms"
        return ""

    # -- the cycle -------------------------------------------------------------------------
    def update(self, s: Slots) -> None:
        """Decide `torque_Nm` and `target` for this cycle's RPDO."""
        if self.mode == Mode.FAULT:
            self._in_fault(s)
            return
        cause = self._interlock(s)
        if cause != Cause.NONE:
            self._fault(cause, s)
            return
        state = cia402.power_state(s.statusword)
        self.torque_Nm = 0.0
        if self.mode == Mode.IDLE:
            self.target = cia402.DISABLED
        elif self.mode == Mode.ARMED:
            self.target = cia402.ENABLED
            self._armed_cycles += 1
            if state == PowerState.ENABLED and s.xPx <= 1.0:
                self.mode = Mode.RUNNING
            elif self._armed_cycles > self.ARM_TIMEOUT_CYCLES and state != PowerState.ENABLED:
                self._fault(Cause.DRIVE_NOT_ENABLED, s)
        elif self.mode == Mode.RUNNING:
            self.target = cia402.ENABLED
            if state != PowerState.ENABLED:
                self._fault(Cause.DRIVE_FAULT, s)
                return
            self.torque_Nm = self._clamp(s.u)
            if s.xPx > 1.0 + self.p.certified_set_margin:
                if self._left_streak == 0:
                    self.left_set_events += 1
                self._left_streak += 1
                if self._left_streak >= self.p.certified_set_streak:
                    self._fault(Cause.LEFT_CERTIFIED_SET, s)
            else:
                self._left_streak = 0
        elif self.mode == Mode.STOPPING:
            self.target = cia402.DISABLED
            if state != PowerState.ENABLED:
                self.mode = Mode.IDLE

    def _clamp(self, u: float) -> float:
        lim = self.torque_limit_Nm
        if u > lim or u < -lim:
            self.saturated_cycles += 1
            return lim if u > 0 else -lim
        return u

    def _interlock(self, s: Slots) -> Cause:
        p = self.p
        # First: a loop that is behind also misses frames; the overrun is the root cause.
        if s.late_streak >= self.overrun_streak:
            return Cause.OVERRUN
        if self.stale(s):
            return Cause.ENCODER_STALE
        if (s.cart_speed_mps > p.max_cart_speed_mps
                or s.stick_rate_radps > p.max_stick_rate_radps):
            return Cause.ENCODER_IMPLAUSIBLE
        if s.statusword & cia402.SW_FAULT:
            return Cause.DRIVE_FAULT
        if s.heartbeat_age_s > self.heartbeat_timeout_s:
            return Cause.HEARTBEAT_LOST
        if s.emcy_count != self._emcy_seen:
            self._emcy_seen = s.emcy_count
            return Cause.EMCY
        if self.mode in (Mode.ARMED, Mode.RUNNING):
            if abs(s.xc) >= p.hard_track_m:
                return Cause.HARD_TRACK
            if abs(s.theta) >= p.stick_angle_rad:
                return Cause.STICK_ANGLE
            if self._torque_off(s):
                return Cause.TORQUE_TRACKING
            # Before the soft limit: with the model wrong, its stop point is no measure.
            a = self._mismatch_a
            self.mismatch_m += a * (s.innovation_m - self.mismatch_m)
            self.mismatch_rad += a * (s.innovation_rad - self.mismatch_rad)
            if (abs(self.mismatch_m) > p.mismatch_cart_m
                    or abs(self.mismatch_rad) > p.mismatch_stick_rad):
                self._mismatch_streak += 1
                if self._mismatch_streak >= p.mismatch_streak_cycles:
                    return Cause.MODEL_MISMATCH
            else:
                self._mismatch_streak = 0
            stop_at = s.xc + s.xc_dot * abs(s.xc_dot) / (2 * p.soft_track_decel_mps2)
            if abs(s.xc) >= p.soft_track_m or abs(stop_at) >= p.soft_track_m:
                # The same stop, named for its root: an estimate off its model already.
                return Cause.MODEL_MISMATCH if self._mismatch_streak else Cause.SOFT_TRACK
        return Cause.NONE

    def stale(self, s: Slots) -> bool:
        """A device has missed `stale_cycles` replies in a row: ENCODER_STALE."""
        return max(s.drive_missing, s.encoder_missing) >= self.stale_cycles

    def _figures(self, cause: Cause, s: Slots) -> str:
        """The measurements behind a trip, for its event and the status: what a reader
        needs to tell a real excursion from a bad estimate."""
        p = self.p
        if cause in (Cause.SOFT_TRACK, Cause.HARD_TRACK):
            stop_at = s.xc + s.xc_dot * abs(s.xc_dot) / (2 * p.soft_track_decel_mps2)
            return (f"x_c {s.xc:+.4f} m, x_c' {s.xc_dot:+.3f} m/s: stops at {stop_at:+.4f} m "
                    f"at {p.soft_track_decel_mps2:g} m/s^2 (soft limit {p.soft_track_m} m, "
                    f"hard {p.hard_track_m} m)")
        if cause == Cause.STICK_ANGLE:
            return f"theta {s.theta:+.3f} rad (limit {p.stick_angle_rad} rad)"
        if cause == Cause.ENCODER_STALE:
            return (f"{s.drive_missing} drive and {s.encoder_missing} encoder TPDOs missing in "
                    f"a row (limit {self.stale_cycles})")
        if cause == Cause.ENCODER_IMPLAUSIBLE:
            return (f"apparent cart speed {s.cart_speed_mps:.2f} m/s (limit "
                    f"{p.max_cart_speed_mps} m/s), stick rate {s.stick_rate_radps:.1f} rad/s "
                    f"(limit {p.max_stick_rate_radps} rad/s)")
        if cause == Cause.OVERRUN:
            return f"{s.late_streak} late cycles in a row (limit {self.overrun_streak})"
        if cause == Cause.HEARTBEAT_LOST:
            return (f"no heartbeat for {s.heartbeat_age_s * 1000:.0f} ms (limit "
                    f"{self.heartbeat_timeout_s * 1000:.0f} ms)")
        if cause == Cause.MODEL_MISMATCH:
            return (f"innovations over about {p.mismatch_window_cycles} cycles, beyond a "
                    f"limit {self._mismatch_streak} cycles in a row: cart "
                    f"{self.mismatch_m * 1e3:+.4f} mm (limit {p.mismatch_cart_m * 1e3:g} mm), "
                    f"stick {self.mismatch_rad:+.4f} rad (limit {p.mismatch_stick_rad:g} rad)")
        if cause == Cause.TORQUE_TRACKING:
            reported, sent = self._off_torque
            return (f"0x6077 reported {reported:+.3f} N*m against {sent:+.3f} N*m sent, "
                    f"{self._off_torque_streak} cycles in a row off by more than "
                    f"{p.torque_tracking_Nm:g} N*m (limit {p.torque_tracking_cycles})")
        if cause == Cause.LEFT_CERTIFIED_SET:
            return (f"x'Px {s.xPx:.2f} for {self._left_streak} cycles (limit "
                    f"{1 + p.certified_set_margin:g} for {p.certified_set_streak})")
        if cause in (Cause.DRIVE_FAULT, Cause.DRIVE_NOT_ENABLED):
            return f"statusword 0x{s.statusword:04x}"
        return ""

    def _torque_off(self, s: Slots) -> bool:
        """This cycle's 0x6077 against the torque sent last cycle, which the drive applies
        from this SYNC on (`torque_Nm` is still that one); a cycle without a reply counts
        neither way."""
        if self.mode != Mode.RUNNING or not s.torque_reported:
            return False
        if abs(s.torque_actual_Nm - self.torque_Nm) > self.p.torque_tracking_Nm:
            self._off_torque_streak += 1
            self._off_torque = (s.torque_actual_Nm, self.torque_Nm)
        else:
            self._off_torque_streak = 0
        return self._off_torque_streak >= self.p.torque_tracking_cycles

    def _fault(self, cause: Cause, s: Slots) -> None:
        self.cause = cause
        self.cause_figures = self._figures(cause, s)
        self.mode = Mode.FAULT
        self.torque_Nm = 0.0
        self.target = REACTION[cause]

    def _in_fault(self, s: Slots) -> None:
        self.torque_Nm = 0.0
        self._emcy_seen = s.emcy_count
        if not self._reset_cycles:
            self.target = REACTION[self.cause]
            return
        # Reset: clear a drive fault first (rising edge of bit 7), then back to IDLE.
        self._reset_cycles += 1
        state = cia402.power_state(s.statusword)
        if state in (PowerState.FAULT, PowerState.FAULT_REACTION):
            self.target = cia402.FAULT_RESET if self._reset_cycles % 2 else cia402.DISABLED
            return
        self._reset_cycles = 0
        self.cause = Cause.NONE
        self.cause_figures = ""
        self.mode = Mode.IDLE
        self.target = cia402.DISABLED
