# Over 450 lines: one lock and one clock hold the devices, the physics and the faults.
"""The simulated rig on a python-can bus: physics + the CiA 402 drive + the CiA 406 encoder.

Two ways to keep time:
- lockstep: every SYNC on the bus advances the plant to its plant time (one loop period
  after the last, or what a `LockstepSchedule` shared with the loop says: the master's
  stalls and late cycles) and nothing reads the wall clock, so a closed-loop run is
  deterministic and as fast as the two sides can exchange frames;
- real time: the physics follows the wall clock (stretched by `slowdown` for slow VMs, and
  stopped while the simulator itself was held off the CPUs: `PlantClock`), a thread
  advances it between SYNCs, and each SYNC samples it at the moment it arrives.

At SYNC k the devices sample x(t_k) into their TPDOs and the drive latches the RPDO sent
after SYNC k−1, so the torque that acts over [t_k, t_k+1) was computed from y_k−1: the
one-cycle delay that `rtctl.design.certify` models.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
import os
import threading
import time
from collections.abc import Iterable

import can
import canopen
import numpy as np

from rtctl.config import PlantParams, RigConfig
from rtctl.design.plant import force_per_torque
from rtctl.driver_setup import sim_drive_eds
from rtctl.lockstep import LockstepSchedule
from rtctl.platform import platform_profile
from rtctl.sim.clock import PlantClock
from rtctl.sim.drive import SimDrive
from rtctl.sim.encoder import SimEncoder
from rtctl.sim.faults import Fault, Step
from rtctl.sim.localbus import INTERFACE, LocalBus, canopen_handler
from rtctl.sim.node import EMCY_LIMIT_SWITCH
from rtctl.sim.physics import ActuatorBand, Physics
from rtctl_drivers import objects
from rtctl_drivers.canopen_ids import SYNC_ID
from rtctl_drivers.cia402 import PowerState

log = logging.getLogger("rtctl.sim")

MASTER_QUIET_S = 0.1
LIMIT_SWITCH_M = 0.002  # a limit switch closes this far before its end stop


class _LockedNetwork(canopen.Network):
    """Dispatches every received frame under the simulator's lock.

    When deaf (bus silence) the devices hear nothing; SYNC still reaches the simulator,
    whose clock it is in lockstep, but not the devices.
    """

    # canopen polls with a 1 s cycle by default, and shutting down waits for it.
    NOTIFIER_CYCLE = 0.05

    def __init__(self, bus: can.BusABC, lock: threading.RLock) -> None:
        super().__init__(bus)
        self._lock = lock
        self.deaf = False

    def notify(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.deaf and can_id != SYNC_ID:
            return
        with self._lock:
            super().notify(can_id, data, timestamp)


@dataclasses.dataclass
class _Channel:
    """Per-encoder fault state: dropped, frozen, shifted or delayed readings."""

    drop_left: int = 0  # -1: forever
    frozen_counts: int | None = None
    frozen_until: float = math.inf
    jump_counts: int = 0
    # A jump spread over time (a slipping coupling): counts added linearly in [start, end).
    ramp_counts: int = 0
    ramp_start: float = 0.0
    ramp_end: float = 0.0
    delay_s: float = 0.0
    delay_until: float = math.inf


def true_plant(cfg: RigConfig) -> PlantParams:
    """The plant the simulator runs: [plant], unless [sim] makes it other than it says. The
    motor's Coulomb friction acts at the cart through the ballscrew, as the cart's own does:
    one rigid drive train, one friction in coulomb_friction_N."""
    p, s = cfg.plant, cfg.sim
    return dataclasses.replace(
        p, cart_mass_kg=p.cart_mass_kg * s.cart_mass_scale,
        stick_mass_kg=p.stick_mass_kg * s.stick_mass_scale,
        stick_half_length_m=p.stick_half_length_m * s.stick_half_length_scale,
        deadzone_Nm=p.deadzone_Nm * s.deadzone_scale,
        coulomb_friction_N=p.coulomb_friction_N + s.coulomb_friction_Nm * force_per_torque(p),
        viscous_friction_N_per_mps=s.viscous_friction_N_per_mps or p.viscous_friction_N_per_mps)


_embedded = itertools.count()


def on_local_bus(cfg: RigConfig, name: str) -> tuple[RigConfig, can.BusABC]:
    """`cfg` on a fresh `rtctl_local` channel of this process, and the simulator's bus on
    it: the rig embedded in a program (demo, tests, `--embedded-sim`)."""
    channel = f"{name}-{os.getpid()}-{next(_embedded)}"
    cfg = dataclasses.replace(cfg, bus=dataclasses.replace(cfg.bus, interface=INTERFACE,
                                                           channel=channel))
    return cfg, LocalBus(channel)


class Simulator:
    """The rig without hardware: the paper's nonlinear cart and stick (`Physics`) behind a
    simulated CiA 402 drive and CiA 406 encoder on a python-can bus.

    In lockstep each SYNC advances the plant one period (1 / rate_hz s), or to the shared
    `schedule`'s plant time; in real time the
    plant follows the wall clock, slowed `slowdown` times, sampled at each SYNC's timestamp.
    Faults (`Step`s of a scenario, or `inject`) act on the devices and the readings.
    """

    def __init__(self, cfg: RigConfig, bus: can.BusABC, *, lockstep: bool = False,
                 rate_hz: float | None = None, scenario: Iterable[Step] = (),
                 slowdown: float = 1.0, x0: Iterable[float] | None = None,
                 tick_s: float | None = None, truth_capacity: int = 0,
                 schedule: LockstepSchedule | None = None) -> None:
        self.cfg = cfg
        self.lockstep = lockstep
        self.period_s = 1.0 / (rate_hz or cfg.control.rate_hz)
        self.slowdown = slowdown
        self.lock = threading.RLock()
        self.rng = np.random.default_rng(cfg.sim.seed)
        s = cfg.sim
        plant = true_plant(cfg)
        self.physics = Physics(
            plant=plant,
            profile=platform_profile(s.platform_profile, cfg.platform, s.platform_scale),
            band=ActuatorBand(s.actuator_band, plant.deadzone_Nm),
            x=np.array(tuple(x0) if x0 is not None else s.x0, float),
            substeps=s.rk4_substeps,
        )
        self.scenario = sorted(scenario, key=lambda st: st.at_s)
        self.events: list[tuple[float, str]] = []
        self.channels = {"encoder": _Channel(), "drive": _Channel()}
        self.encoder_noise_counts = cfg.sim.encoder_noise_counts
        self.sync_count = 0
        self._t_lockstep = 0.0
        # Lockstep: the plant time of the last SYNC, in periods (None: none yet), and the
        # schedule that says when the next one is (None: one period on).
        self.lockstep_schedule = schedule
        self._sync_periods: float | None = None
        self._last_sync_t = -math.inf
        self._timed_ends: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._timers: list[threading.Timer] = []
        # Real time: the thread that advances physics between SYNCs and runs the devices'
        # timers wakes every tick_s (one loop period by default).
        self.tick_s = tick_s or self.period_s
        self.clock = PlantClock(slowdown, self.tick_s * slowdown)
        # The stick is held at x0 until the drive is first enabled: physics time starts then.
        self.held = cfg.sim.hold_until_enabled
        self._t_release = 0.0
        # The true plant state at each SYNC: t_s, x (4), torque applied (N·m).
        self.truth = np.zeros((truth_capacity, 6))
        self.truth_count = 0
        self._late: list[tuple[int, bytes, object]] = []  # delayed frames, lockstep

        self.network = _LockedNetwork(bus, self.lock)
        self.handle_frame = canopen_handler(self.network, "simulator")  # for handle_in_sender
        b = cfg.bus
        self.drive = SimDrive(self.network, b.drive_node_id, b.master_node_id, self.now,
                              self._cart_counts, sim_drive_eds(cfg))
        self.encoder = SimEncoder(self.network, b.encoder_node_id, b.master_node_id, self.now,
                                  self._stick_counts)
        self._configure_devices()
        self.network.subscribe(SYNC_ID, self._on_sync)

    def _configure_devices(self) -> None:
        """The simulated rig's own settings, as the devices' factory defaults would be."""
        sn = self.cfg.sensors
        drive = self.drive.od_node.object_dictionary
        encoder = self.encoder.od_node.object_dictionary
        drive[objects.RATED_TORQUE].default = sn.rated_torque_mNm
        drive[objects.POSITION_ENCODER_RESOLUTION][1].default = sn.cart_counts_per_rev
        # Feed constant: by default one position unit (0x6064) per encoder increment.
        feed = self.cfg.sim.feed_constant_counts_per_rev or sn.cart_counts_per_rev
        drive[objects.FEED_CONSTANT][1].default = feed
        encoder[objects.MEASURING_UNITS_PER_REVOLUTION].default = sn.stick_counts_per_rev

    # -- time ------------------------------------------------------------------------------
    def now(self) -> float:
        """Simulated time, s: SYNCs × period in lockstep, `PlantClock` otherwise."""
        if self.lockstep:
            return self._t_lockstep
        return self.clock.now()

    # -- sensors ---------------------------------------------------------------------------
    def _reading(self, key: str, exact_counts: float) -> int:
        ch = self.channels[key]
        noise = self.encoder_noise_counts
        counts = round(exact_counts + (self.rng.normal(0.0, noise) if noise else 0.0))
        counts += ch.jump_counts + self._ramp(ch)
        if ch.frozen_counts is not None:
            if self.now() < ch.frozen_until:
                return ch.frozen_counts
            ch.frozen_counts = None
        return counts

    def _ramp(self, ch: _Channel) -> int:
        if not ch.ramp_counts:
            return 0
        done = (self.now() - ch.ramp_start) / (ch.ramp_end - ch.ramp_start)
        return round(ch.ramp_counts * min(1.0, max(0.0, done)))

    # The rig as built: [sensors] as the config has them, but for [sim]'s errors in them.
    def _cart_counts(self) -> int:
        """0x6064: the ballscrew's turns in position units of the drive's feed constant."""
        sn, p, s = self.cfg.sensors, self.cfg.plant, self.cfg.sim
        turns = (self.physics.x.item(0) - s.cart_zero_offset_m) / p.ballscrew_pitch_m_per_rev
        feed = self.drive.get(objects.FEED_CONSTANT, 1) / self.drive.get(objects.FEED_CONSTANT, 2)
        return self._reading("drive", sn.cart_sign * turns * feed + sn.cart_zero_counts)

    def _stick_counts(self, counts_per_rev: int) -> int:
        sn, s = self.cfg.sensors, self.cfg.sim
        sign = -sn.stick_sign if s.stick_sign_flipped else sn.stick_sign
        exact = sign * self.physics.x.item(2) / (2 * math.pi) * counts_per_rev
        return self._reading("encoder", exact + sn.stick_zero_counts + s.stick_zero_offset_counts)

    def _stick_counts_now(self) -> int:
        """0x6004 at the encoder's own resolution now (a master may have changed it)."""
        return self._stick_counts(self.encoder.get(objects.MEASURING_UNITS_PER_REVOLUTION))

    def true_zero_counts(self) -> tuple[int, int]:
        """What commissioning should find: 0x6064 with the cart at the track's centre, and
        0x6004 with the stick upright (noise and faults aside)."""
        with self.lock:
            x, self.physics.x = self.physics.x, np.zeros(4)
            noise, self.encoder_noise_counts = self.encoder_noise_counts, 0.0
            try:
                return self._cart_counts(), self._stick_counts_now()
            finally:
                self.physics.x, self.encoder_noise_counts = x, noise

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> Simulator:
        """Power on both devices (boot-up, PRE-OPERATIONAL) and start listening."""
        with self.lock:
            self.drive.boot()
            self.encoder.boot()
        self.network.connect()
        if isinstance(self.network.bus, LocalBus):
            # The loop's SYNC is answered before its send returns: no thread hand-off.
            self.network.bus.handle_in_sender(self.handle_frame)
        if not self.lockstep:
            self._thread = threading.Thread(target=self._run_real_time, name="rtctl-sim",
                                            daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        if isinstance(self.network.bus, LocalBus):
            self.network.bus.handle_in_sender(None)
        self._stop.set()
        for t in self._timers:
            t.cancel()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.network.disconnect()

    def __enter__(self) -> Simulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run_real_time(self) -> None:
        """Physics on the wall clock between SYNCs, and the devices' timers."""
        period = self.tick_s * self.slowdown
        deadline = time.monotonic()
        while not self._stop.is_set():
            deadline += period
            delay = deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                deadline = time.monotonic()  # behind (a stalled VM): do not try to catch up
            with self.lock:
                # Between SYNCs the plant moves at the next SYNC (sampled at its timestamp);
                # only a master gone quiet leaves it to this thread. Not sooner than
                # MASTER_QUIET_S: SYNCs held up in this process's own queue would otherwise
                # be sampled from a plant already moved past them (an apparent jump).
                now = self.now()
                if now - self._last_sync_t > max(2 * self.period_s, MASTER_QUIET_S):
                    self._advance_to(now)
                self._housekeeping()

    def _advance_to(self, t: float) -> None:
        if self._holding(t):
            return
        dt = (t - self._t_release) - self.physics.t_s
        if dt > 0:
            self.physics.step(dt, self._motor_torque())
            self._take_physics_events()
            self._limit_switches()

    def _motor_torque(self) -> float:
        """The drive's torque when enabled; its dynamic brake when the power stage is off."""
        if self.drive.power == PowerState.ENABLED:
            return self.drive.torque_Nm()
        p = self.physics.plant
        motor_radps = self.physics.x.item(1) * 2 * math.pi / p.ballscrew_pitch_m_per_rev
        return -self.cfg.sim.dynamic_brake_Nm_per_radps * motor_radps

    def _holding(self, t: float) -> bool:
        """While held, nothing moves; the first OPERATION ENABLED lets go of the stick."""
        if self.held and self.drive.power == PowerState.ENABLED:
            self.held = False
            self._t_release = t - self.physics.t_s  # plant time goes on from where it stood
            self._event("stick released: the drive is enabled")
        return self.held

    def _housekeeping(self) -> None:
        self._apply_due_steps()
        self.drive.tick()
        self.encoder.tick()

    # -- SYNC: sample, send, advance -------------------------------------------------------
    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self.sync_count += 1
        if self.lockstep:
            self._advance_lockstep()
        else:
            # A device samples at the SYNC edge, not when this thread gets to it: the
            # frame's timestamp, so the samples are as evenly spaced as the SYNCs are.
            t = min(self.now(), self.clock.at_stamp(timestamp))
            self._last_sync_t = t
            self._advance_to(t)
        self._housekeeping()
        for key, node in (("drive", self.drive), ("encoder", self.encoder)):
            if self.network.deaf:
                break
            payload = node.on_sync()
            cob = node.tpdo_cob_id()
            if payload is not None and cob is not None:
                self._emit(key, node, cob, payload)
        if self.truth_count < len(self.truth):
            self.truth[self.truth_count] = (self.physics.t_s, *self.physics.x,
                                            self._motor_torque())
            self.truth_count += 1

    def _advance_lockstep(self) -> None:
        """To this SYNC's plant time: one period after the last, or the shared schedule's
        (a master's stall: period by period, the devices' timers between, the torque held;
        a late SYNC: the fraction more, and as much less to the next)."""
        shared = self.lockstep_schedule
        if self._sync_periods is None:  # the first SYNC samples where the plant starts
            self._sync_periods = shared.sync_periods if shared else 0.0
            return
        target = shared.sync_periods if shared else self._sync_periods + 1.0
        while target - self._sync_periods > 1.0:
            self._step_lockstep(1.0)
            self._housekeeping()
        self._step_lockstep(target - self._sync_periods)

    def _step_lockstep(self, periods: float) -> None:
        dt = self.period_s if periods == 1.0 else periods * self.period_s
        if dt > 0 and not self._holding(self._t_lockstep):
            self.physics.step(dt, self._motor_torque())
            self._take_physics_events()
            self._limit_switches()
        self._t_lockstep += dt
        self._sync_periods += periods

    def _emit(self, key: str, node, cob: int, payload: bytes) -> None:
        ch = self.channels[key]
        if ch.drop_left:
            if ch.drop_left > 0:
                ch.drop_left -= 1
            return
        if ch.delay_s and self.now() < ch.delay_until:
            if self.lockstep:
                # No wall clock here: a delayed frame arrives after the next SYNC instead.
                self._late.append((cob, payload, node))
            else:
                timer = threading.Timer(ch.delay_s * self.slowdown, node.send, (cob, payload))
                timer.daemon = True
                self._timers.append(timer)
                timer.start()
            return
        node.send(cob, payload)

    # -- faults ----------------------------------------------------------------------------
    def _apply_due_steps(self) -> None:
        now = self.now()
        if self.lockstep and self._late:
            late, self._late = self._late, []
            for cob, payload, node in late:
                node.send(cob, payload)
        while self.scenario and self.scenario[0].at_s <= now:
            self.inject(self.scenario.pop(0))
        for end, what in [e for e in self._timed_ends if e[0] <= now]:
            self._timed_ends.remove((end, what))
            self._end(what)

    def inject(self, step: Step) -> None:
        """Apply one fault now (scenario steps arrive here when their time comes)."""
        with self.lock:
            now = self.now()
            p = step.params
            self._event(f"inject {step.describe()}")
            duration = p.get("duration_s", -1.0)
            ends_at = now + duration if duration >= 0 else math.inf
            ch = self.channels.get(p.get("node", ""))
            if step.fault == Fault.DROP:
                ch.drop_left = p["count"]
            elif step.fault == Fault.FREEZE:
                ch.frozen_counts = (self._cart_counts() if p["node"] == "drive"
                                    else self._stick_counts_now())
                ch.frozen_until = ends_at
            elif step.fault == Fault.JUMP:
                if p["over_s"] > 0:
                    ch.jump_counts += self._ramp(ch)  # a ramp still under way ends here
                    ch.ramp_counts, ch.ramp_start, ch.ramp_end = p["counts"], now, now + p[
                        "over_s"]
                else:
                    ch.jump_counts += p["counts"]
            elif step.fault == Fault.DELAY:
                ch.delay_s, ch.delay_until = p["delay_ms"] / 1000.0, ends_at
            elif step.fault == Fault.DRIVE_FAULT:
                self.drive.fault_cause_active = True
                self.drive.fault(p["code"])
                self._timed_ends.append((now + p["duration_s"], Fault.DRIVE_FAULT))
            elif step.fault == Fault.DRIVE_SILENT:
                if p["frames"] == "heartbeat":
                    self.drive.heartbeat_silent = True
                else:
                    self.drive.set_silent(True)
                self._timed_ends.append((ends_at, Fault.DRIVE_SILENT))
            elif step.fault == Fault.EMCY:
                self.drive.send_emcy(p["code"], p["register"])
            elif step.fault == Fault.BUS_SILENCE:
                for node in (self.drive, self.encoder):
                    node.set_silent(True)
                self.network.deaf = True
                self._timed_ends.append((ends_at, Fault.BUS_SILENCE))
            elif step.fault == Fault.PLATFORM_SCALE:
                self.physics.profile.scale = p["scale"]
            elif step.fault == Fault.PARAMETER:
                self._set_parameter(p["name"], p["value"])
            elif step.fault == Fault.CATCH:
                self._catch(p["theta_rad"])
            elif step.fault == Fault.DERATE:
                self.drive.derated_Nm = p["torque_Nm"]
                self._timed_ends.append((ends_at, Fault.DERATE))

    def schedule(self, step: Step) -> None:
        """A step from another thread (stdin): due at its at_s, at once if that has passed."""
        with self.lock:
            self.scenario = sorted([*self.scenario, step], key=lambda st: st.at_s)

    def _catch(self, theta_rad: float) -> None:
        """The stick back at x0 (tilted to theta_rad unless NaN), held there; whatever it
        hit is forgiven."""
        ph = self.physics
        ph.x = np.array(self.cfg.sim.x0, float)
        if not math.isnan(theta_rad):
            ph.x[2:] = (theta_rad, 0.0)
        ph.fallen = ph.crashed = False
        self.held = True

    def hold_stick(self, theta_rad: float) -> None:
        """The lab's hand on the stick alone: held at theta_rad wherever the cart stands,
        still, until the drive is next enabled (what `rtctl commission` asks an operator)."""
        with self.lock:
            ph = self.physics
            ph.x = np.array([ph.x[0], 0.0, theta_rad, 0.0])
            ph.fallen = False
            self.held = True
            self._event(f"stick held at {theta_rad:+.3f} rad")

    def _end(self, what: str) -> None:
        self._event(f"end {what}")
        if what == Fault.DRIVE_FAULT:
            self.drive.fault_cause_active = False
        elif what == Fault.DRIVE_SILENT:
            self.drive.set_silent(False)
            self.drive.heartbeat_silent = False
        elif what == Fault.DERATE:
            self.drive.derated_Nm = math.inf
        elif what == Fault.BUS_SILENCE:
            for node in (self.drive, self.encoder):
                node.set_silent(False)
            self.network.deaf = False

    def _set_parameter(self, name: str, value: float) -> None:
        if name == "encoder_noise_counts":
            self.encoder_noise_counts = value
            return
        if name == "deadzone_Nm":
            self.physics.band.delta_Nm = value
        self.physics.plant = dataclasses.replace(self.physics.plant, **{name: value})

    # -- events ----------------------------------------------------------------------------
    def _event(self, text: str) -> None:
        t = self.now()
        self.events.append((t, text))
        log.info("t=%.3f s %s", t, text)

    def _take_physics_events(self) -> None:
        while self.physics.events:
            t, text = self.physics.events.pop(0)
            self.events.append((t, text))
            log.warning("t=%.3f s %s", t, text)

    def _limit_switches(self) -> None:
        """The track's limit switches, closed within LIMIT_SWITCH_M of either end stop."""
        x, reach = self.physics.x.item(0), self.physics.plant.track_half_length_m - LIMIT_SWITCH_M
        inputs = int(x <= -reach) | int(x >= reach) << 1
        if inputs & ~self.drive.inputs:
            self._event(f"the {'negative' if inputs & 1 else 'positive'} limit switch closed at "
                        f"x_c = {x:+.4f} m: 0x60FD = {inputs}, EMCY 0x{EMCY_LIMIT_SWITCH:04X}")
        self.drive.limit_switches(inputs)

    @property
    def crashed(self) -> bool:
        return self.physics.crashed

    @property
    def fallen(self) -> bool:
        return self.physics.fallen
