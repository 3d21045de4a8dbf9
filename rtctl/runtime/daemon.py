# Over 450 lines: assembly, dispatch, installs, excitation: to split along them (issue 29).
"""`rtctl run`: the control daemon, assembled (DESIGN.md §3–§6, §8).

Start-up: open two sockets on the bus, one for the loop (kernel-filtered to the two TPDOs)
and one for canopen's services (SDO answers, heartbeats, EMCY), so that neither thread
wakes for the other's frames; configure both devices by SDO; NMT start; then the loop.
Installing gains is verified in a separate process, so a 50 ms numpy job never holds the
GIL against the loop; the swap itself is one assignment at a cycle boundary. An install
runs in its own request thread of the control server (one at a time), never in the way of
`status`, `stop` or `arm`; the store changes only once the loop has swapped the gain in.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

from rtctl.config import RigConfig, defaults_line, driver_units, set_in_file
from rtctl.design import gains as gainfile
from rtctl.design.certify import Certificate
from rtctl.design.gains import GainFile
from rtctl.design.plant import rig_polytope
from rtctl.design.timing import supervisor_limits
from rtctl.design.workflow import (
    check_shape,
    encoder_counts,
    estimator_for,
    format_judgement,
    verify_for_rig,
)
from rtctl.errors import ExitStatus, RtctlError
from rtctl.lockstep import LockstepSchedule
from rtctl.processes import ordinary
from rtctl.ring import Ring, RingWriter
from rtctl.runtime.commands import LOOP_COMMANDS, CommandName
from rtctl.runtime.commissioning import CommissioningStore, Record
from rtctl.runtime.control import ControlServer
from rtctl.runtime.devices import Devices
from rtctl.runtime.excitation import (
    BIT_S,
    DEFAULT_FRACTION,
    Excitation,
    ExcitationError,
    allowance_Nm,
)
from rtctl.runtime.gain_store import GainStore, StoredGain
from rtctl.runtime.loop import ControlLoop
from rtctl.runtime.realtime import RealtimeState, enter_realtime, freeze_heap
from rtctl.runtime.supervisor import (
    TIMING_KEYS,
    Supervisor,
    TimingLimits,
    TimingLimitsError,
    timing_limits,
)
from rtctl.runtime.telemetry_child import TelemetryProcess
from rtctl.runtime.update import ActiveGains, Update
from rtctl.vocabulary import DESCRIPTIONS, Cause, Mode
from rtctl_drivers import cia402
from rtctl_drivers.bus import open_bus
from rtctl_drivers.canopen_ids import SYNC_ID
from rtctl_drivers.device import DeviceWatch
from rtctl_drivers.units import Units

log = logging.getLogger("rtctl")
VERIFY_TIMEOUT_S = 120.0
BLAS_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
SWAP_RESERVE_S = 0.5  # of an install's deadline, kept for the swap after the verification


class GainsRefusedError(RtctlError):
    """A gain file failed verification; the message names the failing checks."""

    exit_status = ExitStatus.FAILED



def mismatch_line(loop: ControlLoop) -> str:
    """Whether MODEL_MISMATCH can act with the running estimator, and its limits."""
    p = loop.sup.p
    if not loop.estimator.PREDICTS:
        return ("off: these gains' estimator (finite differences) predicts no reading; the "
                "observer's gains have it")
    return (f"on, the observer's innovations over about {p.mismatch_window_cycles} cycles "
            f"within {p.mismatch_cart_m * 1e3:g} mm (cart) and {p.mismatch_stick_rad:g} rad "
            "(stick)")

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
        self.commissioning = CommissioningStore(self.state_dir / "commissioning")
        self.commissioning_status = ""
        self.arm_refusal = ""  # why arm is refused whatever the supervisor's mode, or ""
        self.devices: Devices | None = None
        self.model = rig_polytope(cfg)
        self.rate = cfg.control.rate_hz
        self._allowance: tuple[str, float] = ("", 0.0)  # (gains id, N*m) for excitations
        self.gains_file = gains_file
        self.telemetry_log_level = telemetry_log_level
        self.ring = Ring.create(ring_capacity)
        self.loop: ControlLoop | None = None
        self.server: ControlServer | None = None
        self.telemetry: TelemetryProcess | None = None
        self.rt = RealtimeState()
        self.events: list[str] = []
        self._install_lock = threading.Lock()
        self._verifier: subprocess.Popen[str] | None = None

    # -- start-up --------------------------------------------------------------------------
    def start(self) -> None:
        """Devices configured, loop built, control socket open; READY after this returns."""
        # The socket path first: a bad --socket is refused before the store or the bus is
        # touched.
        self.server = ControlServer(self.socket_path, self.handle).bind()
        stored, limits = self._initial_gains()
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
        period, slowdown = 1.0 / self.rate, self.cfg.loop.slowdown
        update = Update(
            units=rig.units, period_s=period, gains=self._active(stored, limits),
            supervisor=Supervisor(self.cfg.supervisor, period, c.torque_limit_Nm))
        self.loop = ControlLoop(
            rig=rig, update=update, ring=RingWriter(self.ring), rate_hz=self.rate,
            heartbeat_ms=b.heartbeat_ms, read_budget_fraction=self.cfg.loop.read_budget_fraction,
            spin_us=self.cfg.loop.spin_us, lockstep=self.lockstep, slowdown=slowdown,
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
            self._event(f"arm refused until commissioned: {self.arm_refusal}",
                        level=logging.WARNING, fields="event=commissioning state=missing")
        self._event(f"ready: drive node {b.drive_node_id} and encoder node "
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
            self._event(f"commissioning record {self.commissioning_status}",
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
            self._event(f"the rig's breakaway torque {b.deadzone_Nm:.4f} N*m (commissioning) "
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
            base = Path(self.cfg.source).parent if self.cfg.source else Path.cwd()
            args += ["--zenoh-config", t.zenoh_config if inline else str(base / t.zenoh_config)]
        if t.record:
            args += ["--record-dir", t.record_dir or str(self.state_dir / "recordings")]
        proc = TelemetryProcess(args).start()
        if proc.recording:
            self._event(f"recording to {proc.recording}", fields="event=recording state=on")
        elif t.record:  # the loop runs on without a recording: said, not hidden
            self._event(proc.first_line, level=logging.WARNING,
                        fields="event=recording state=off")
        return proc

    def _initial_gains(self) -> tuple[StoredGain, TimingLimits]:
        """The gains to start with, verified, and the timing interlocks they run with."""
        current = self.store.current()
        if self.gains_file is not None:
            gain = gainfile.load(self.gains_file)
            holds = self._verify_in_process(gain)
            self._certificate(gain)
            limits = self._timing_limits(gain, holds)  # refused before the store changes
            if current is not None and current.gain.sha256 == gain.sha256:
                return current, limits
            return self.store.activate(self.store.add(gain)), limits
        if current is None:
            raise RtctlError(f"no gains installed in {self.store.root}: install some first "
                             "with `rtctl gains install --offline K.json`, or pass --gains")
        holds = self._verify_in_process(current.gain)
        return current, self._timing_limits(current.gain, holds)

    def _timing_limits(self, gain: GainFile, timing_holds: bool) -> TimingLimits:
        """The timing interlocks with these gains: their timing certificate's (where it
        holds here, as the verification found), within what the config sets."""
        certified = supervisor_limits(gain.timing) if timing_holds and gain.timing else None
        given = [k for k in TIMING_KEYS if set_in_file(self.cfg, "supervisor", k)]
        return timing_limits(self.cfg.supervisor, given, certified, gain.id)

    def _verify_in_process(self, gain: gainfile.GainFile) -> bool:
        """Start-up only (no loop yet): the same checks the install subprocess runs; whether
        the gains' timing certificate holds."""
        j = verify_for_rig(self.cfg, self.model, gain, self.rate, with_margin=False,
                           min_rate=False)
        if not j.report.passed:
            raise GainsRefusedError(f"gains {gain.id} refused at {self.rate:g} Hz: "
                               + "; ".join(c.name for c in j.report.failed())
                               + "\n" + format_judgement(j))
        return j.timing_holds

    @staticmethod
    def _certificate(gain: GainFile) -> Certificate:
        if gain.cert is None:
            raise GainsRefusedError(f"gains {gain.id} carry no certificate: run `rtctl gains "
                                    "verify` on the bare K and install the file it certifies")
        return gain.cert

    def _active(self, stored: StoredGain, limits: TimingLimits) -> ActiveGains:
        g = stored.gain
        cert = self._certificate(g)
        return ActiveGains.of(g.K, cert.P, cert.tau_inv, stored.version, g.id,
                              estimator_for(g, self.cfg), limits)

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
        self._event(f"loop at {self.rate:g} Hz ({clock}): {self.rt.summary()}")
        freeze_heap()
        try:
            self.loop.run(stop, cycles, stop_at)
        finally:
            self.rt.release()
        self._event(f"loop stopped after {self.loop.k} cycles in {self.loop.sup.mode.name}")

    def close(self) -> None:
        if (verifier := self._verifier) is not None:
            verifier.kill()  # an install in progress ends refused; its thread returns soon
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
        self._event(f"mode {before.name} -> {after.name}{why}", level=logging.WARNING
                    if fault else logging.INFO, fields=fields)

    def _event(self, text: str, level: int = logging.INFO, fields: str = "event=info") -> None:
        self.events.append(text)
        log.log(level, "%s: %s", fields, text)

    # -- the control socket ----------------------------------------------------------------
    def handle(self, request: dict[str, Any]) -> dict[str, Any]:
        """A request from the control server (its own thread): carried out by its
        "deadline_s" (CLOCK_MONOTONIC) or not at all."""
        assert self.loop is not None
        cmd, deadline = request["cmd"], request["deadline_s"]
        if cmd in LOOP_COMMANDS:
            left = deadline - time.monotonic()
            if left <= 0:
                return {"ok": False, "error": f"{cmd}: its deadline passed {-left:.3f} s ago, "
                                              "before the loop could take it; not carried out"}
            reply = self.loop.request(cmd, timeout=left)
            if cmd == CommandName.STATUS and reply.get("ok"):
                # In this thread, not the loop's: percentiles of arrays the loop keeps
                # writing (a few entries may be one cycle newer; statistics do not mind).
                # Only when asked: ~6 ms of numpy here, ~100 ms in a slowed TCG guest, for
                # a client that polls the mode once a second.
                reply["loop"] = self.loop.stats.summary(request.get("percentiles", False))
                reply["realtime"] = self.rt.summary()
                reply["commissioning"] = self.commissioning_status
            return reply
        if cmd == CommandName.EXCITE:
            return self._excite(request, deadline)
        if cmd == "gains_list":
            cur = self.store.current()
            return {"ok": True, "current": cur.version if cur else None,
                    "versions": [{"version": v, "file": self.store.path_of(v).name}
                                 for v in self.store.versions()]}
        if not self._install_lock.acquire(blocking=False):
            return {"ok": False, "error": f"{cmd}: an install is in progress; nothing changed, "
                                          "try again once it has finished"}
        try:
            if cmd == CommandName.GAINS_INSTALL:
                text = request.get("file")
                if not isinstance(text, str):
                    return {"ok": False, "error": "gains_install needs \"file\": the K.json text"}
                name = request.get("name", "K.json")
                return self._install(gainfile.parse(text, name if isinstance(name, str)
                                                    else "K.json"), deadline)
            version = self.store.previous()  # gains_rollback
            return self._install(self.store.load(version).gain, deadline, version=version)
        finally:
            self._install_lock.release()

    def excitation_allowance_Nm(self, g: ActiveGains | None = None) -> float:
        """What gain `g` (default the running one) leaves for an excitation (excitation.py),
        computed once per gain."""
        assert self.loop is not None
        g = g or self.loop.gains
        if self._allowance[0] != g.id:
            m_count, rad_count = encoder_counts(self.cfg)
            self._allowance = (g.id, allowance_Nm(
                self.model, np.reshape(g.K, (1, -1)), self.rate, g.estimator,
                (0.5 * m_count, 0.5 * rad_count), self.cfg.supervisor.soft_track_m))
        return self._allowance[1]

    def excitation(self, request: dict[str, Any]) -> Excitation:
        """{"seconds": S, "amplitude_Nm": A (default 0.8 of what the gain allows),
        "delay_s": D, "seed": N, "bit_s": B (each PRBS level held, default BIT_S)} → the
        bounded excitation; ExcitationError names what is wrong or too much."""
        assert self.loop is not None
        seconds = _number(request, "seconds", 1.0, 600.0)
        delay_s = _number(request, "delay_s", 0.0, 60.0, default=0.0)
        bit_s = _number(request, "bit_s", 0.005, 10.0, default=BIT_S)
        seed = request.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
            raise ExcitationError("\"seed\" must be an integer 0..2^32-1")
        limit = self.excitation_allowance_Nm()
        if limit <= 0:
            raise ExcitationError(
                f"gains {self.loop.gains.id} leave no room for an excitation: their sampled "
                "loop's disturbance margin against [supervisor] soft_track_m is used up by the "
                "design's disturbance bounds")
        amplitude = _number(request, "amplitude_Nm", 1e-6, 10.0, default=DEFAULT_FRACTION * limit)
        if amplitude > limit:
            raise ExcitationError(
                f"+/-{amplitude:.4g} N*m is more than gains {self.loop.gains.id} allow: "
                f"+/-{limit:.4g} N*m keeps |x_c| within [supervisor] soft_track_m = "
                f"{self.cfg.supervisor.soft_track_m:g} m on top of the design's disturbance "
                "bounds (the sampled loop's disturbance margin)")
        return Excitation(amplitude, round(seconds * self.rate), round(delay_s * self.rate), seed,
                          max(1, round(bit_s * self.rate)))

    def _excite(self, request: dict[str, Any], deadline: float) -> dict[str, Any]:
        """The control socket's "excite": a PRBS torque while balancing (`excitation`)."""
        assert self.loop is not None
        try:
            e = self.excitation(request)
        except ExcitationError as exc:
            return {"ok": False, "error": f"excite: {exc}; nothing started",
                    "allowance_Nm": self._allowance[1]}
        left = deadline - time.monotonic()
        if left <= 0:
            return {"ok": False, "error": "excite: the request's deadline passed while the "
                                          "allowance was computed; nothing started"}
        reply = self.loop.request(CommandName.START_EXCITATION, timeout=left, excitation=e)
        if reply.get("ok"):
            reply["allowance_Nm"] = self._allowance[1]
            if self.telemetry is not None and self.telemetry.recording:
                reply["recording"] = str(self.telemetry.recording)
            self._event(f"excitation: {reply['message']} (allowed +/-{self._allowance[1]:.4f} "
                        "N*m)")
        return reply

    def _install(self, gain: GainFile, deadline: float, version: int | None = None
                 ) -> dict[str, Any]:
        """Verify in a subprocess at the daemon's rate, swap at a cycle boundary, then store:
        a new file (`version` None) made current, or the store rolled back to `version`."""
        assert self.loop is not None
        check_shape(self.model, gain.K, gain.name or "gain")
        self._certificate(gain)
        verdict = self._verify_subprocess(gain, deadline - SWAP_RESERVE_S)
        if not verdict["passed"]:
            failed = "; ".join(verdict["failed"])
            self._event(f"gains {gain.id} refused: {failed}", level=logging.WARNING)
            return {"ok": False, "error": f"refused at {self.rate:g} Hz: {failed}",
                    "report": verdict["report"]}
        try:
            limits = self._timing_limits(gain, bool(verdict.get("timing_holds")))
        except TimingLimitsError as exc:
            self._event(f"gains {gain.id} refused: {exc}", level=logging.WARNING)
            return {"ok": False, "error": f"refused: {exc}; nothing changed",
                    "report": verdict["report"]}
        added = version is None
        if version is None:
            version = self.store.add(gain)  # a file only: `current` and history unchanged
        active = self._active(self.store.load(version), limits)
        # A running excitation is held to the new gain's room at the swap itself.
        room = self.excitation_allowance_Nm(active)
        left = deadline - time.monotonic()
        reply = ({"ok": False, "error": f"the request's deadline passed {-left:.3f} s ago "
                                        "during the verification; not swapped"} if left <= 0
                 else self.loop.request(CommandName.SWAP_GAINS, timeout=left, gains=active,
                                        excitation_allowance_Nm=room))
        if not reply.get("ok"):
            if added:
                self.store.discard(version)
            return {**reply, "error": f"gains {gain.id} not swapped in, nothing changed: "
                                      f"{reply.get('error')}", "report": verdict["report"]}
        if added:
            self.store.activate(version)
        else:
            self.store.rollback()
        if stopped := reply.get("excitation_stopped"):
            self._event(f"excitation stopped: {stopped}", level=logging.WARNING)
        self._event(f"gains swapped: {reply['message']}; timing interlocks: stale_cycles "
                    f"{limits.stale_cycles}, overrun_streak {limits.overrun_streak} "
                    f"({limits.source}); model-mismatch interlock: {mismatch_line(self.loop)}")
        return {**reply, "version": version, "report": verdict["report"]}

    def _verify_subprocess(self, gain: GainFile, deadline: float) -> dict[str, Any]:
        # SCHED_OTHER (this thread may be SCHED_FIFO, and a child inherits it), nice 10 and
        # one BLAS thread: seconds of numpy must not compete for both cores with anything
        # that keeps time (on a rig-less machine, the simulated devices). Not nice 19 or
        # SCHED_IDLE: in a busy TCG guest the verifier then hardly ran, and the install
        # timed out. A slowed machine's seconds are slowdown times longer.
        timeout_s = min(VERIFY_TIMEOUT_S * self.cfg.loop.slowdown, deadline - time.monotonic())
        if timeout_s <= 0:
            raise GainsRefusedError("the request's deadline leaves no time to verify; nothing "
                                    "changed")
        nice = ["nice", "-n", "10"] if shutil.which("nice") else []
        args = [*nice, sys.executable, "-m", "rtctl.design.verifier", "--rate", repr(self.rate),
                "--torque-limit", repr(self.cfg.control.torque_limit_Nm)]
        if self.config_path is not None:
            args += ["--config", str(self.config_path)]
        t0 = time.monotonic()
        env = {**os.environ, **dict.fromkeys(BLAS_THREAD_VARIABLES, "1")}
        with subprocess.Popen(ordinary(args), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env) as proc:
            self._verifier = proc
            try:
                out, err = proc.communicate(gainfile.dumps(gain), timeout=timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()
                raise GainsRefusedError(f"verification unfinished after {timeout_s:.1f} s "
                                        "(the request's deadline, or the daemon's limit of "
                                        f"{VERIFY_TIMEOUT_S:g} s x its slowdown); nothing "
                                        "changed") from None
            finally:
                self._verifier = None
        try:
            verdict = json.loads(out)
        except json.JSONDecodeError:
            raise GainsRefusedError(f"verification failed to run (exit {proc.returncode}): "
                                    f"{err.strip()[-500:]}") from None
        verdict["seconds"] = time.monotonic() - t0
        return verdict


def _number(request: dict[str, Any], key: str, low: float, high: float,
            default: float | None = None) -> float:
    """request[key] as a number in [low, high], or `default` when it is absent."""
    value = request.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not (
            low <= value <= high):
        raise ExcitationError(f"\"{key}\" must be a number in {low:g}..{high:g}"
                              + ("" if default is None else " or left out"))
    return float(value)
