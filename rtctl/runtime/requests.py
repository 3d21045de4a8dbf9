"""The daemon's side of the control socket: each request, from the control server's own
thread, carried out by its "deadline_s" (CLOCK_MONOTONIC) or not at all. The loop's
commands go to the loop; gain installs run one at a time, never in the way of `status`,
`stop` or `arm`."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from rtctl.design import gains as gainfile
from rtctl.runtime.commands import LOOP_COMMANDS, CommandName
from rtctl.runtime.excitation import ExcitationError

if TYPE_CHECKING:  # the daemon builds this with itself
    from rtctl.runtime.daemon import Daemon

Reply = dict[str, Any]


class Requests:
    def __init__(self, daemon: Daemon) -> None:
        self.d = daemon
        self._install_lock = threading.Lock()
        self._table: dict[str, Callable[[dict[str, Any], float], Reply]] = {
            CommandName.EXCITE: self._excite,
            CommandName.GAINS_LIST: self._gains_list,
            CommandName.GAINS_INSTALL: self._one_install_at_a_time(self._install),
            CommandName.GAINS_ROLLBACK: self._one_install_at_a_time(self._rollback),
        }

    def handle(self, request: dict[str, Any]) -> Reply:
        cmd, deadline = request["cmd"], request["deadline_s"]
        if cmd in LOOP_COMMANDS:
            return self._loop_command(request, cmd, deadline)
        if (handler := self._table.get(cmd)) is None:  # the control server lets none through
            return {"ok": False, "error": f"unknown command {cmd!r}; nothing changed"}
        return handler(request, deadline)

    def _loop_command(self, request: dict[str, Any], cmd: str, deadline: float) -> Reply:
        loop = self.d.loop
        assert loop is not None
        left = deadline - time.monotonic()
        if left <= 0:
            return {"ok": False, "error": f"{cmd}: its deadline passed {-left:.3f} s ago, "
                                          "before the loop could take it; not carried out"}
        reply = loop.request(cmd, timeout=left)
        if cmd == CommandName.STATUS and reply.get("ok"):
            # In this thread, not the loop's: percentiles of arrays the loop keeps writing
            # (a few entries may be one cycle newer; statistics do not mind). Only when
            # asked: ~6 ms of numpy here, ~100 ms in a slowed TCG guest, for a client that
            # polls the mode once a second.
            reply["loop"] = loop.stats.summary(request.get("percentiles", False))
            reply["realtime"] = self.d.rt.summary()
            reply["commissioning"] = self.d.commissioning_status
        return reply

    def _excite(self, request: dict[str, Any], deadline: float) -> Reply:
        """A cart reference and a PRBS torque while balancing (`Excitations.of`); the
        reply's allowance_Nm is the PRBS's, beside the reference when there is one."""
        loop, excitations = self.d.loop, self.d.excitations
        assert loop is not None
        try:
            e = excitations.of(request, loop.gains)
        except ExcitationError as exc:
            return {"ok": False, "error": f"excite: {exc}; nothing started",
                    "allowance_Nm": excitations.last[1]}
        left = deadline - time.monotonic()
        if left <= 0:
            return {"ok": False, "error": "excite: the request's deadline passed while the "
                                          "allowance was computed; nothing started"}
        reply = loop.request(CommandName.START_EXCITATION, timeout=left, excitation=e)
        if reply.get("ok"):
            reply["allowance_Nm"] = e.limit_Nm
            if (telemetry := self.d.telemetry) is not None and telemetry.recording:
                reply["recording"] = str(telemetry.recording)
            self.d.event(f"excitation: {reply['message']} (PRBS allowed "
                         f"+/-{e.limit_Nm:.4f} N*m)")
        return reply

    def _gains_list(self, request: dict[str, Any], deadline: float) -> Reply:
        store = self.d.store
        cur = store.current()
        return {"ok": True, "current": cur.version if cur else None,
                "versions": [{"version": v, "file": store.path_of(v).name}
                             for v in store.versions()]}

    def _one_install_at_a_time(self, install: Callable[[dict[str, Any], float], Reply]
                               ) -> Callable[[dict[str, Any], float], Reply]:
        def run(request: dict[str, Any], deadline: float) -> Reply:
            if not self._install_lock.acquire(blocking=False):
                return {"ok": False, "error": f"{request['cmd']}: an install is in progress; "
                                              "nothing changed, try again once it has finished"}
            try:
                return install(request, deadline)
            finally:
                self._install_lock.release()
        return run

    def _install(self, request: dict[str, Any], deadline: float) -> Reply:
        text = request.get("file")
        if not isinstance(text, str):
            return {"ok": False, "error": "gains_install needs \"file\": the K.json text"}
        name = request.get("name", "K.json")
        gain = gainfile.parse(text, name if isinstance(name, str) else "K.json")
        return self._swap_in(gain, deadline)

    def _rollback(self, request: dict[str, Any], deadline: float) -> Reply:
        version = self.d.store.previous()
        return self._swap_in(self.d.store.load(version).gain, deadline, version)

    def _swap_in(self, gain: gainfile.GainFile, deadline: float, version: int | None = None
                 ) -> Reply:
        assert self.d.loop is not None
        return self.d.installer.install(self.d.loop, gain, deadline,
                                        self.d.excitations.allowance_Nm, version)
