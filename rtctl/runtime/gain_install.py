"""The daemon's gains: the ones it starts with, verified here before the loop exists; then
each install or rollback verified in a separate process at the daemon's own rate (so a
50 ms numpy job never holds the GIL against the loop), swapped at a cycle boundary, and
only then stored."""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rtctl.config import RigConfig, set_in_file
from rtctl.design import gains as gainfile
from rtctl.design.certify import Certificate
from rtctl.design.gains import GainFile
from rtctl.design.plant import Polytope
from rtctl.design.timing import supervisor_limits
from rtctl.design.workflow import check_shape, estimator_for, format_judgement, verify_for_rig
from rtctl.errors import ExitStatus, RtctlError
from rtctl.processes import ordinary
from rtctl.runtime.commands import CommandName
from rtctl.runtime.gain_store import GainStore, StoredGain
from rtctl.runtime.loop import ControlLoop
from rtctl.runtime.supervisor import TIMING_KEYS, TimingLimits, TimingLimitsError, timing_limits
from rtctl.runtime.update import ActiveGains

VERIFY_TIMEOUT_S = 120.0
BLAS_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
SWAP_RESERVE_S = 0.5  # of an install's deadline, kept for the swap after the verification

Event = Callable[..., None]  # the daemon's event log: (text, level=, fields=)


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


def certificate(gain: GainFile) -> Certificate:
    if gain.cert is None:
        raise GainsRefusedError(f"gains {gain.id} carry no certificate: run `rtctl gains "
                                "verify` on the bare K and install the file it certifies")
    return gain.cert


class GainInstaller:
    def __init__(self, cfg: RigConfig, model: Polytope, store: GainStore,
                 config_path: Path | None, event: Event) -> None:
        self.cfg, self.model, self.store = cfg, model, store
        self.rate = cfg.control.rate_hz
        self.config_path = config_path
        self.event = event
        self.verifier: subprocess.Popen[str] | None = None  # while one runs

    def initial(self, gains_file: Path | None) -> tuple[StoredGain, TimingLimits]:
        """The gains to start with, verified, and the timing interlocks they run with."""
        current = self.store.current()
        if gains_file is not None:
            gain = gainfile.load(gains_file)
            holds = self._verify_in_process(gain)
            certificate(gain)
            limits = self._timing_limits(gain, holds)  # refused before the store changes
            if current is not None and current.gain.sha256 == gain.sha256:
                return current, limits
            return self.store.activate(self.store.add(gain)), limits
        if current is None:
            raise RtctlError(f"no gains installed in {self.store.root}: install some first "
                             "with `rtctl gains install --offline K.json`, or pass --gains")
        holds = self._verify_in_process(current.gain)
        return current, self._timing_limits(current.gain, holds)

    def active(self, stored: StoredGain, limits: TimingLimits) -> ActiveGains:
        g = stored.gain
        cert = certificate(g)
        return ActiveGains.of(g.K, cert.P, cert.tau_inv, stored.version, g.id,
                              estimator_for(g, self.cfg), limits)

    def install(self, loop: ControlLoop, gain: GainFile, deadline: float,
                room_Nm: Callable[[ActiveGains], float], version: int | None = None
                ) -> dict[str, Any]:
        """Verify in a subprocess at the daemon's rate, swap at a cycle boundary, then store:
        a new file (`version` None) made current, or the store rolled back to `version`.
        room_Nm: what a gain leaves for an excitation, which a running one is held to."""
        check_shape(self.model, gain.K, gain.name or "gain")
        certificate(gain)
        verdict = self._verify_subprocess(gain, deadline - SWAP_RESERVE_S)
        if not verdict["passed"]:
            failed = "; ".join(verdict["failed"])
            self.event(f"gains {gain.id} refused: {failed}", level=logging.WARNING)
            return {"ok": False, "error": f"refused at {self.rate:g} Hz: {failed}",
                    "report": verdict["report"]}
        try:
            limits = self._timing_limits(gain, bool(verdict.get("timing_holds")))
        except TimingLimitsError as exc:
            self.event(f"gains {gain.id} refused: {exc}", level=logging.WARNING)
            return {"ok": False, "error": f"refused: {exc}; nothing changed",
                    "report": verdict["report"]}
        added = version is None
        if version is None:
            version = self.store.add(gain)  # a file only: `current` and history unchanged
        active = self.active(self.store.load(version), limits)
        room = room_Nm(active)  # the excitation's room at the swap itself
        left = deadline - time.monotonic()
        reply = ({"ok": False, "error": f"the request's deadline passed {-left:.3f} s ago "
                                        "during the verification; not swapped"} if left <= 0
                 else loop.request(CommandName.SWAP_GAINS, timeout=left, gains=active,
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
            self.event(f"excitation stopped: {stopped}", level=logging.WARNING)
        self.event(f"gains swapped: {reply['message']}; timing interlocks: stale_cycles "
                   f"{limits.stale_cycles}, overrun_streak {limits.overrun_streak} "
                   f"({limits.source}); model-mismatch interlock: {mismatch_line(loop)}")
        return {**reply, "version": version, "report": verdict["report"]}

    def stop(self) -> None:
        """An install in progress ends refused; its thread returns soon."""
        if (verifier := self.verifier) is not None:
            verifier.kill()

    def _timing_limits(self, gain: GainFile, timing_holds: bool) -> TimingLimits:
        """The timing interlocks with these gains: their timing certificate's (where it
        holds here, as the verification found), within what the config sets."""
        certified = supervisor_limits(gain.timing) if timing_holds and gain.timing else None
        given = [k for k in TIMING_KEYS if set_in_file(self.cfg, "supervisor", k)]
        return timing_limits(self.cfg.supervisor, given, certified, gain.id)

    def _verify_in_process(self, gain: GainFile) -> bool:
        """Start-up only (no loop yet): the same checks the install subprocess runs; whether
        the gains' timing certificate holds."""
        j = verify_for_rig(self.cfg, self.model, gain, self.rate, with_margin=False,
                           min_rate=False)
        if not j.report.passed:
            raise GainsRefusedError(f"gains {gain.id} refused at {self.rate:g} Hz: "
                                    + "; ".join(c.name for c in j.report.failed())
                                    + "\n" + format_judgement(j))
        return j.timing_holds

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
            self.verifier = proc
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
                self.verifier = None
        try:
            verdict = json.loads(out)
        except json.JSONDecodeError:
            raise GainsRefusedError(f"verification failed to run (exit {proc.returncode}): "
                                    f"{err.strip()[-500:]}") from None
        verdict["seconds"] = time.monotonic() - t0
        return verdict
