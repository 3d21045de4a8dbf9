"""`rtctl demo`: the simulated rig and the daemon on one host-local python-can bus.

No set-up: the paper's scenario (x0, the platform's sinusoids, the deadzone, 10000-count
encoders) against the daemon with the paper's K*, armed at once, a live status line, and
a summary from the simulator's true state. Exit status 0 only for a run that balanced
without a fault, a fall or an end-stop hit.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import tempfile
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rtctl.config import configs_dir, load_config
from rtctl.errors import ExitStatus
from rtctl.lockstep import LockstepSchedule, TimingFault
from rtctl.ring import RingReader
from rtctl.runtime.commands import CommandName
from rtctl.runtime.daemon import Daemon
from rtctl.runtime.loop import ControlLoop, stats_line
from rtctl.runtime.service import GIL_SWITCH_INTERVAL_S
from rtctl.sim.service import SIM_CONFIG
from rtctl.sim.simulator import Simulator, on_local_bus
from rtctl.telemetry.report import entered_at
from rtctl.vocabulary import Mode

PAPER_GAINS = configs_dir() / "gains" / "paper.json"  # K*, the paper's finite differences
DEMO_GAINS = configs_dir() / "gains" / "paper-observer.json"  # K*, with the observer


@dataclass
class Summary:
    seconds: float
    max_abs_xc_m: float
    max_abs_theta_rad: float
    entered_ultimate_bound_s: float | None  # the simulator's true state
    estimate_entered_ultimate_bound_s: float | None  # the loop's x̂, as `rtctl plot` shows
    torque_rms_Nm: float
    faults: list[str]
    crashed: bool
    fallen: bool
    final_mode: str
    loop: dict
    tau_inv: float = 0.0  # the gains' ultimate bound
    recording: str = ""  # the MCAP file, if recorded
    excitation: dict | None = None  # the loop's excitation status at the end, if one ran

    @property
    def balanced(self) -> bool:
        return not (self.faults or self.crashed or self.fallen) and self.max_abs_theta_rad < 0.35

    def lines(self, tau_inv: float) -> list[str]:
        def when(t: float | None) -> str:
            return "never" if t is None else f"{t:.2f} s"

        lp = self.loop
        out = [
            f"plant time {self.seconds:.1f} s, final mode {self.final_mode}",
            f"max |x_c| {self.max_abs_xc_m:.4f} m (track +/-0.15 m), max |theta| "
            f"{self.max_abs_theta_rad:.4f} rad",
            f"entered the ultimate bound x'Px <= tau_inv = {tau_inv:.3g} and stayed: true state "
            f"{when(self.entered_ultimate_bound_s)}, estimate x^ (as rtctl plot shows it) "
            f"{when(self.estimate_entered_ultimate_bound_s)}",
            f"torque RMS {self.torque_rms_Nm:.3f} N*m",
            f"loop: {lp['cycles']} cycles, {lp['late']} late, TPDOs missing "
            f"{lp['drive_tpdo_missing']}/{lp['encoder_tpdo_missing']} (drive/encoder), replies "
            f"crossed into the next cycle {lp['replies_crossed']}, discarded "
            f"{lp['replies_discarded']}",
        ]
        if self.excitation:
            e = self.excitation
            out.append(f"excitation: {e['what']}, {e['done_cycles']} of "
                       f"{e['cycles']} cycles, {e['ended'] or 'still running'}")
        for name in ("wake_error_us", "sync_to_tpdo_us", "compute_us", "send_us"):
            p = lp.get(name) or {}
            if p:
                out.append(f"  {name:16s} p50 {p['p50']:8.1f}  p99 {p['p99']:8.1f}  "
                           f"p99.9 {p['p99.9']:8.1f}  max {p['max']:8.1f}")
        out.append("faults: " + ("; ".join(self.faults) if self.faults else "none")
                   + (", CRASHED into an end stop" if self.crashed else "")
                   + (", the stick FELL" if self.fallen else ""))
        return out


def summarize(sim: Simulator, loop: ControlLoop, daemon_events: list[str],
              records: np.ndarray) -> Summary:
    """From the simulator's truth, and the loop's `records` (the ring's, RUNNING ones)."""
    truth = sim.truth[:sim.truth_count]
    released = truth[truth[:, 0] > 0] if len(truth) else truth
    x = released[:, 1:5] if len(released) else np.zeros((0, 4))
    P = np.array(loop.gains.P).reshape(4, 4)
    xPx = np.einsum("ij,jk,ik->i", x, P, x) if len(x) else np.zeros(0)
    tau_inv = loop.gains.tau_inv
    t_released = released[:, 0] if len(released) else np.zeros(0)
    # The loop's records on its own clock (k*T in lockstep), from its first RUNNING cycle;
    # on the plant's clock as the truth is: both start at the release.
    t_est = (records["t_s"] - records["t_s"][0]) / loop.slowdown if len(records) else t_released
    torque = released[:, 5] if len(released) else np.zeros(1)
    return Summary(
        seconds=float(released[-1, 0]) if len(released) else 0.0,
        max_abs_xc_m=float(np.max(np.abs(x[:, 0]))) if len(x) else 0.0,
        max_abs_theta_rad=float(np.max(np.abs(x[:, 2]))) if len(x) else 0.0,
        entered_ultimate_bound_s=entered_at(t_released, xPx, tau_inv),
        estimate_entered_ultimate_bound_s=entered_at(t_est, records["xPx"], tau_inv)
        if len(records) else None,
        torque_rms_Nm=float(np.sqrt(np.mean(torque**2))),
        faults=[e for e in daemon_events if "-> FAULT" in e],
        crashed=sim.crashed, fallen=sim.fallen, final_mode=loop.sup.mode.name,
        loop=loop.stats.summary(), tau_inv=tau_inv,
    )


def run_demo(seconds: float, gains: Path | None, realtime: bool, quiet: bool = False,
             encoder_noise_counts: float = 0.0, timing: Iterable[TimingFault] = ()) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    logging.getLogger("canopen").setLevel(logging.ERROR)
    summary = balance(seconds, gains, lockstep=not realtime, quiet=quiet,
                      encoder_noise_counts=encoder_noise_counts, timing=timing)
    ok = summary.balanced and summary.seconds >= 0.95 * seconds
    return ExitStatus.OK if ok else ExitStatus.FAILED


def balance(seconds: float, gains: Path | None, lockstep: bool = True, quiet: bool = False,
            encoder_noise_counts: float | None = None, record: bool = True,
            silent: bool = False, config: Path = SIM_CONFIG, record_dir: Path | None = None,
            excite: dict | None = None, sim_changes: dict | None = None,
            timing: Iterable[TimingFault] = (), design_config: Path | None = None) -> Summary:
    """One run of the paper's scenario on the embedded simulator: a live status line unless
    `quiet`, a summary unless `silent`; recorded to `record_dir` (./recordings) if `record`;
    `excite`: an excitation request (the control socket's "excite") from the first cycle;
    `sim_changes`: [sim] keys other than the config's (`encoder_noise_counts` one of them,
    None: the config's); `timing`: the master's stalls and late cycles, replayed in
    lockstep; `design_config`: a config whose [plant], [plant_intervals] and [control] the
    daemon takes instead of `config`'s (an identified one: the simulator's truth stays)."""
    cfg, bus = on_local_bus(load_config(config), "rtctl-demo")
    changes = dict(sim_changes or {})
    if encoder_noise_counts is not None:
        changes["encoder_noise_counts"] = encoder_noise_counts
    cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, **changes))
    rate = cfg.control.rate_hz
    cycles = round(seconds * rate)
    # Real time: the simulator's own thread only keeps the devices' timers (10 ms); the
    # physics advances to each SYNC, so it does not compete with the loop for the GIL.
    schedule = LockstepSchedule(1.0 / rate, timing) if lockstep else None
    sim = Simulator(cfg, bus, lockstep=lockstep, schedule=schedule,
                    tick_s=0.01, truth_capacity=cycles + 2000)
    work = Path(tempfile.mkdtemp(prefix="rtctl-demo-"))
    # The recording outlives the demo: in the current directory's recordings/.
    cfg = dataclasses.replace(cfg, telemetry=dataclasses.replace(
        cfg.telemetry, record_dir=str(record_dir or Path.cwd() / "recordings"), record=record))
    if design_config is not None:
        design = load_config(design_config)
        cfg = dataclasses.replace(cfg, plant=design.plant, plant_intervals=design.plant_intervals,
                                  control=design.control)
    daemon = Daemon(cfg, config_path=config, gains_file=gains or DEMO_GAINS,
                    lockstep=lockstep, state_dir=work / "state",
                    control_socket=work / "control.sock", realtime=True,
                    telemetry_log_level="WARNING", schedule=schedule)
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)  # as `rtctl run` at full speed
    stop = threading.Event()
    say = (lambda *a, **k: None) if silent else print
    sim.start()
    try:
        daemon.start()
        loop = daemon.loop
        assert loop is not None
        records = RingReader(daemon.ring)
        sigma = cfg.sim.encoder_noise_counts
        noise = f", encoder noise {sigma:g} counts" if sigma else ""
        say(f"rtctl demo: {seconds:g} s of the paper's scenario{noise}, gains {loop.gains.id} "
            f"({loop.gains.estimator.describe()}), {rate:g} Hz "
            f"{'lockstep' if lockstep else 'real time'}; control socket {daemon.socket_path}")
        # Armed at the first cycle, not whenever this thread gets there: in lockstep the
        # release, and so the whole run, is then the same every time.
        arm = loop.submit(CommandName.ARM, timeout=10)
        if excite is not None:
            loop.submit(CommandName.START_EXCITATION, timeout=10,
                        excitation=daemon.excitations.of(excite, daemon.loop.gains))
        # The process is the demo's alone: on the clock every thread goes SCHED_FIFO (as under
        # `rtctl run`), so no thread holding the GIL waits behind another process.
        # In lockstep the controlled stop comes at the same cycle every run, so does the
        # recording's end (identification reads it).
        runner = threading.Thread(target=daemon.run, daemon=True, args=(
            stop, cycles + 400, True, cycles if lockstep else None))
        runner.start()
        say("arm: " + arm.wait(10).get("message", "refused"))
        tty = sys.stdout.isatty()
        next_print = time.monotonic()
        while runner.is_alive() and loop.k < cycles:
            time.sleep(0.05)
            if not (quiet or silent) and time.monotonic() >= next_print:
                line = stats_line(loop)
                print("\r" + line if tty else line, end="" if tty else "\n", flush=True)
                next_print += 0.5 if tty else 2.0
            if loop.sup.mode == Mode.FAULT or sim.fallen or sim.crashed:
                break
        stop.set()
        runner.join(timeout=10)
        if tty and not (quiet or silent):
            print()
        got = records.read()
        summary = summarize(sim, loop, daemon.events, got[got["mode"] == int(Mode.RUNNING)])
        if loop.update.excitation is not None:
            summary.excitation = loop.update.excitation.status()
        say("\n".join(summary.lines(loop.gains.tau_inv)))
        say(f"realtime: {daemon.rt.summary()}")
        if daemon.telemetry is not None and daemon.telemetry.recording:
            summary.recording = str(daemon.telemetry.recording)
            say(f"recording: {summary.recording} (rtctl plot / rtctl record info)")
        ok = summary.balanced and summary.seconds >= 0.95 * seconds
        say("BALANCED" if ok else "NOT BALANCED")
        return summary
    finally:
        stop.set()
        daemon.close()
        sim.stop()
