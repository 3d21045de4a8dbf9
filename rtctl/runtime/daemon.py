"""`rtctl run`: the control daemon, assembled (DESIGN.md §3–§6, §8).

Start-up: open two sockets on the bus, one for the loop (kernel-filtered to the two TPDOs)
and one for canopen's services (SDO answers, heartbeats, EMCY), so that neither thread
wakes for the other's frames; configure both devices by SDO; NMT start; then the loop.
Its other jobs have their own rooms: the control socket's requests (`requests.py`), the
gains' verification and swap (`gain_install.py`), an excitation's bounds (`excitation.py`).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from pathlib import Path

import can

from rtctl.config import RigConfig, defaults_line
from rtctl.design.plant import rig_polytope
from rtctl.driver_setup import beside_config, cycle_timing, driver_units
from rtctl.errors import RtctlError
from rtctl.lockstep import LockstepSchedule
from rtctl.ring import Ring, RingWriter
from rtctl.runtime.commissioning import CommissioningStore, Record
from rtctl.runtime.control import ControlServer
from rtctl.runtime.devices import Devices
from rtctl.runtime.excitation import Excitations
from rtctl.runtime.gain_install import GainInstaller, mismatch_line
from rtctl.runtime.gain_store import GainStore
from rtctl.runtime.loop import ControlLoop
from rtctl.runtime.realtime import RealtimeState, enter_realtime, freeze_heap
from rtctl.runtime.requests import Requests
from rtctl.runtime.supervisor import Supervisor
from rtctl.runtime.telemetry_child import TelemetryProcess
from rtctl.runtime.update import Update
from rtctl.vocabulary import DESCRIPTIONS, Cause, Mode
from rtctl_drivers import cia402
from rtctl_drivers.bus import open_bus
from rtctl_drivers.canopen_ids import SYNC_ID
from rtctl_drivers.device import DeviceWatch
from rtctl_drivers.units import Units

log = logging.getLogger("rtctl")


class Daemon:
    def __init__(self, cfg: RigConfig, *, config_path: Path | None = None,
                 gains_file: Path | None = None, lockstep: bool = False,
                 state_dir: Path | None = None, control_socket: Path | None = None,
                 realtime: bool = True, ring_capacity: int = 1 << 16,
                 telemetry_log_level: str = "INFO",
                 schedule: LockstepSchedule | None = None) -> None:
        # --state-dir and --socket in the config's place: the config logged is the one run.
        self.cfg = cfg = dataclasses.replace(cfg, paths=dataclasses.replace(
            cfg.paths, state_dir=str(state_dir or cfg.paths.state_dir),
            control_socket=str(control_socket or cfg.paths.control_socket)))
        self.config_path = config_path
        self.lockstep = lockstep
        self.schedule = schedule  # lockstep's clock, when a simulator here shares it
        self.realtime_wanted = realtime and not lockstep
        self.state_dir = Path(cfg.paths.state_dir)
        self.socket_path = Path(cfg.paths.control_socket)
        self.store = GainStore(self.state_dir / "gains")
        self.installer = GainInstaller(cfg, rig_polytope(cfg), self.store, config_path,
                                       self.event)
        self.excitations = Excitations(cfg, self.installer.model, cfg.control.rate_hz)
        self.commissioning = CommissioningStore(self.state_dir / "commissioning")
        self.commissioning_status = ""
        self.arm_refusal = ""  # why arm is refused whatever the supervisor's mode, or ""
        self.devices: Devices | None = None
        self.rate = cfg.control.rate_hz
        self.gains_file = gains_file
        self.telemetry_log_level = telemetry_log_level
        self.ring = Ring.create(ring_capacity)
        self.loop: ControlLoop | None = None
        self.server: ControlServer | None = None
        self.telemetry: TelemetryProcess | None = None
        self.rt = RealtimeState()
        self.events: list[str] = []
        self.requests = Requests(self)

    # -- start-up --------------------------------------------------------------------------
    def start(self) -> None:
        """Devices configured, loop built, control socket open; READY after this returns."""
        # The socket path first: a bad --socket is refused before the store or the bus is
        # touched.
        self.server = ControlServer(self.socket_path, self.requests.handle).bind()
        stored, limits = self.installer.initial(self.gains_file)
        log.info("timing interlocks: stale_cycles %d, overrun_streak %d (%s)",
                 limits.stale_cycles, limits.overrun_streak, limits.source)
        if limits.waived:
            log.warning("timing interlocks not certified: %s", limits.waived)
        # A gain file that carries its estimator runs it: [estimator] is then not in effect.
        own_estimator = stored.gain.estimator is not None
        if line := defaults_line(self.cfg, ("estimator",) if own_estimator else ()):
            log.info("%s", line)
        self.devices = devices = Devices(self.cfg, lockstep=self.lockstep)
        rig = devices.rig(self._units(devices), max_lag=limits.stale_cycles)
        log.info("drive PDOs: %s %s", "ours," if rig.pdos is cia402.PROJECT_PDOS else
                 "the drive's own (its maps are fixed), used as they are:", rig.pdos.describe())
        for dev in (devices.drive, devices.encoder):
            if dev.dcf:
                log.info("%s: its DCF's ParameterValues written: %s", dev.label, ", ".join(
                    f"0x{i:04X}:{sub:02X} = {v}" for i, sub, v in dev.dcf))
        b, c = self.cfg.bus, self.cfg.control
        period = 1.0 / self.rate
        update = Update(
            units=rig.units, period_s=period, gains=self.installer.active(stored, limits),
            supervisor=Supervisor(self.cfg.supervisor, period, c.torque_limit_Nm,
                                  b.heartbeat_timeout_ms),
            deadzone_compensation_Nm=c.deadzone_compensation_Nm)
        self.loop = ControlLoop(
            rig=rig, update=update, ring=RingWriter(self.ring),
            timing=cycle_timing(self.cfg, self.lockstep), spin_us=self.cfg.loop.spin_us,
            schedule=self.schedule)
        self.loop.sup.arm_refusal = self.arm_refusal
        self.loop.watches = [DeviceWatch(devices.drive.node, self.loop.now, "drive"),
                             DeviceWatch(devices.encoder.node, self.loop.now, "encoder")]
        self.loop.on_mode_change = self._on_mode_change
        log.info("model-mismatch interlock: %s", mismatch_line(self.loop))
        devices.start()
        if self.cfg.loop.sync_source == "bcm":
            self._bcm = open_bus(b.interface, b.channel, [])
            self._bcm.send_periodic(can.Message(arbitration_id=SYNC_ID, data=b"",
                                                is_extended_id=False),
                                    period * self.cfg.loop.slowdown)
        self.telemetry = self._start_telemetry()
        self.server.serve()
        if self.arm_refusal:
            self.event(f"arm refused until commissioned: {self.arm_refusal}",
                        level=logging.WARNING, fields="event=commissioning state=missing")
        self.event(f"ready: drive node {b.drive_node_id} and encoder node "
                    f"{b.encoder_node_id} configured on {b.interface} {b.channel}; gains "
                    f"{self.loop.gains.id} at {self.rate:g} Hz with the "
                    f"{self.loop.gains.estimator.kind} estimator ("
                    + ("the gain file's" if own_estimator else "[estimator]'s")
                    + f"); control socket {self.socket_path}; state dir {self.state_dir}")

    def _units(self, devices: Devices) -> Units:
        """Counts to SI: the commissioning record's when it is this rig's; else [sensors],
        and then a config that requires a record cannot arm (`arm_refusal`)."""
        cfg = self.cfg
        try:
            current = self.commissioning.current()
        except RtctlError as exc:  # a damaged record is not this rig's: said, not fatal
            current, problems = None, [str(exc)]
        else:
            problems = ["there is none"] if current is None else current[1].problems(
                devices.seen, cfg)
        if not problems:
            version, record = current
            self.commissioning_status = f"version {version}: {record.summary()}"
            self.event(f"commissioning record {self.commissioning_status}",
                        fields=f"event=commissioning state=used version={version}")
            self._check_deadzone(record)
            return record.units(cfg)
        where = (f"commissioning record version {current[0]}" if current is not None
                 else "commissioning record")
        why = f"{where} in {self.commissioning.root}: " + "; ".join(problems)
        if cfg.commissioning.required:
            self.arm_refusal = (f"no commissioning record for the devices on the bus ({why}): "
                                f"run `rtctl commission"
                                + (f" --config {self.config_path}" if self.config_path else "")
                                + "` with the daemon stopped")
            self.commissioning_status = f"missing: {why}"
        else:  # the loop will act on [sensors]: the drive's scaling must be theirs
            devices.drive.check_scaling(cfg.sensors.cart_counts_per_rev)
            self.commissioning_status = (f"not used ({why}); [sensors] as configured "
                                         "([commissioning] required = false)")
        return driver_units(cfg.sensors, cfg.plant)

    def _check_deadzone(self, record: Record) -> None:
        b = record.breakaway
        if b is not None and b.deadzone_Nm > self.cfg.plant.deadzone_Nm:
            self.event(f"the rig's breakaway torque {b.deadzone_Nm:.4f} N*m (commissioning) "
                        f"exceeds [plant] deadzone_Nm = {self.cfg.plant.deadzone_Nm:g} N*m, the "
                        "band the gains were certified for: set it in the config and design "
                        "for it (`rtctl gains synth`)", level=logging.WARNING,
                        fields="event=commissioning state=deadzone")

    def _start_telemetry(self) -> TelemetryProcess | None:
        t = self.cfg.telemetry
        if not t.enabled:
            return None
        args = ["--ring", self.ring.name, "--rig", self.cfg.rig.name,
                "--gains-dir", str(self.store.root), "--state-batch", str(t.state_batch),
                "--status-hz", str(t.status_hz), "--rotate-mb", str(t.rotate_mb),
                "--chunk-kb", str(t.chunk_kb), "--log-level", self.telemetry_log_level,
                "--slowdown", repr(self.cfg.loop.slowdown)]
        if self.config_path is not None:
            args += ["--config", str(self.config_path)]
        if t.zenoh_config:
            inline = t.zenoh_config.lstrip().startswith("{")
            args += ["--zenoh-config",
                     t.zenoh_config if inline else beside_config(self.cfg, t.zenoh_config)]
        if t.record:
            args += ["--record-dir", t.record_dir or str(self.state_dir / "recordings")]
        proc = TelemetryProcess(args).start()
        if proc.recording:
            self.event(f"recording to {proc.recording}", fields="event=recording state=on")
        elif t.record:  # the loop runs on without a recording: said, not hidden
            self.event(proc.first_line, level=logging.WARNING,
                        fields="event=recording state=off")
        return proc

    # -- running ---------------------------------------------------------------------------
    def run(self, stop: threading.Event, cycles: int | None = None,
            whole_process: bool = False, stop_at: int | None = None) -> None:
        """The loop in this thread until `stop` (or cycle `stop_at`: `ControlLoop.run`);
        whole_process: the process is the daemon's alone (`rtctl run`), and all its threads
        run SCHED_FIFO (rtctl/runtime/realtime.py)."""
        assert self.loop is not None
        self.rt = enter_realtime(self.cfg.loop.realtime_priority, self.cfg.loop.cpu,
                                 self.realtime_wanted, whole_process)
        slow = self.loop.slowdown
        clock = "lockstep" if self.lockstep else "real time" + (
            f", slowed {slow:g}x: SYNC every {1e3 * self.loop.wall_period:g} ms of wall time"
            if slow != 1 else "")
        self.event(f"loop at {self.rate:g} Hz ({clock}): {self.rt.summary()}")
        freeze_heap()
        try:
            self.loop.run(stop, cycles, stop_at)
        finally:
            self.rt.release()
        self.event(f"loop stopped after {self.loop.k} cycles in {self.loop.sup.mode.name}")

    def close(self) -> None:
        self.installer.stop()
        if self.server is not None:
            self.server.stop()
        if self.telemetry is not None:
            self.telemetry.stop()  # it reads the ring to the end before the ring goes
        if self.devices is not None:
            self.devices.close()
        if getattr(self, "_bcm", None) is not None:
            self._bcm.shutdown()
        self.ring.close()

    def _on_mode_change(self, before: Mode, after: Mode, cause: Cause) -> None:
        # One line per event, key=value fields first (journald keeps them greppable).
        fault = after == Mode.FAULT
        fields = f"event=mode mode={after.name} previous={before.name}" + (
            f" fault={cause.name}" if fault else "")
        figures = self.loop.sup.cause_figures if fault and self.loop is not None else ""
        why = (f" ({cause.name}: {DESCRIPTIONS[cause]}" + (f"; {figures}" if figures else "")
               + ")") if fault else ""
        self.event(f"mode {before.name} -> {after.name}{why}", level=logging.WARNING
                    if fault else logging.INFO, fields=fields)

    def event(self, text: str, level: int = logging.INFO, fields: str = "event=info") -> None:
        self.events.append(text)
        log.log(level, "%s: %s", fields, text)
