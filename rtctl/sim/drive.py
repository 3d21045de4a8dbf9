"""The simulated servo drive: CiA 402 power state machine, cyclic synchronous torque.

Mode 10 only. The RPDO (controlword + target torque) received after SYNC k is applied at
SYNC k+1, as a real drive in synchronous mode does; the TPDO carries the statusword, the
ballscrew position 0x6064 and the torque actual 0x6077 sampled at SYNC. The drive protects
the rig on its own: when the master's heartbeat, the RPDOs or SYNC stop for their
configured time it executes 0x6007 (default 3: quick stop, torque to zero at once).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import canopen
from canopen.sdo import SdoAbortedError

from rtctl.sim.node import EMCY_LIMIT_SWITCH, EMCY_RPDO_TIMEOUT, EMCY_SYNC_LOST, SimNode
from rtctl_drivers import cia402, objects
from rtctl_drivers.canopen_ids import STATE_OPERATIONAL, rpdo1_id
from rtctl_drivers.cia402 import (
    CW_FAULT_RESET,
    MODE_CST,
    STATUS_BITS,
    SW_INTERNAL_LIMIT,
    SW_REMOTE,
    SW_TARGET_FOLLOWED,
    PowerState,
    command_of,
)

log = logging.getLogger("rtctl.sim")


# Abort connection option code 0x6007.
ABORT_NONE, ABORT_FAULT, ABORT_DISABLE_VOLTAGE, ABORT_QUICK_STOP = 0, 1, 2, 3
ERR_REG_GENERIC, ERR_REG_CURRENT, ERR_REG_COMMUNICATION = 0x01, 0x02, 0x10


class SimDrive(SimNode):
    def __init__(self, network: canopen.Network, node_id: int, master_id: int,
                 clock: Callable[[], float], position_counts: Callable[[], int],
                 eds: str = cia402.EDS) -> None:
        """eds: the drive the config describes ([drive] eds), its maps fixed or not."""
        super().__init__(network, node_id, eds, master_id, clock, "drive")
        self.position_counts = position_counts
        self.derated_Nm = math.inf  # the drive's own limit below 0x6072 (the `derate` fault)
        self.inputs = 0  # 0x60FD: bit 0 the negative limit switch, bit 1 the positive
        self.network.subscribe(rpdo1_id(node_id), self._on_rpdo)
        self.on_reset(True)

    def on_reset(self, application: bool) -> None:
        if application:
            self.power = PowerState.SWITCH_ON_DISABLED  # NOT READY passes at once (transition 1)
            self._last_cw = 0
            self._target_pm = 0
            self.fault_cause_active = False
            self.clamped = False
        self._pending: dict[int, int] | None = None
        self._last_rpdo: float | None = None
        self._last_sync: float | None = None
        self._lost_reported = False

    # -- what the drive does ---------------------------------------------------------------
    def rated_Nm(self) -> float:
        return self.get(objects.RATED_TORQUE) / 1000.0

    def torque_Nm(self) -> float:
        """The torque the drive applies now: target clamped to 0x6072, zero unless enabled."""
        if self.power != PowerState.ENABLED or self.get(objects.MODES_OF_OPERATION) != MODE_CST:
            self.clamped = False
            return 0.0
        limit = min(self.get(objects.MAX_TORQUE), self.derated_Nm * 1000.0 / self.rated_Nm())
        pm = max(-limit, min(limit, self._target_pm))
        self.clamped = pm != self._target_pm
        return pm * self.rated_Nm() / 1000.0

    def limit_switches(self, inputs: int) -> None:
        """The limit switches' state now (0x60FD bits); one that closes sends an EMCY,
        whatever the power stage: an end stop is never met in silence."""
        if inputs & ~self.inputs:
            self.send_emcy(EMCY_LIMIT_SWITCH, 0x01)
        self.inputs = inputs

    def statusword(self) -> int:
        sw = STATUS_BITS[self.power] | SW_REMOTE
        if self.power == PowerState.ENABLED:
            sw |= SW_TARGET_FOLLOWED
            if self.clamped:
                sw |= SW_INTERNAL_LIMIT
        return sw

    def live_objects(self) -> dict[int, Callable[[int], int]]:
        return {objects.STATUSWORD: lambda _sub: self.statusword(),
                objects.POSITION_ACTUAL: lambda _sub: self.position_counts(),
                objects.TORQUE_ACTUAL:
                    lambda _sub: round(self.torque_Nm() * 1000.0 / self.rated_Nm()),
                objects.DIGITAL_INPUTS: lambda _sub: self.inputs,
                objects.MODES_OF_OPERATION_DISPLAY:
                    lambda _sub: self.get(objects.MODES_OF_OPERATION),
                objects.TARGET_TORQUE: lambda _sub: self._target_pm}

    def _set_power(self, state: PowerState, why: str) -> None:
        if state != self.power:
            log.info("drive node %d CiA 402 %s -> %s (%s)", self.id, self.power, state, why)
            self.power = state
            if state == PowerState.ENABLED:  # a fresh enable re-arms the connection watch
                self._lost_reported = False

    def controlword(self, cw: int) -> None:
        """Apply a controlword (from the RPDO at SYNC, or at once from an SDO write)."""
        cmd = command_of(cw)
        rising_reset = bool(cw & CW_FAULT_RESET) and not self._last_cw & CW_FAULT_RESET
        self._last_cw = cw
        p = self.power
        if p == PowerState.FAULT:
            if rising_reset and not self.fault_cause_active:
                self.set(objects.ERROR_CODE, 0, 0)
                self.send_emcy(0x0000, 0)
                self._set_power(PowerState.SWITCH_ON_DISABLED, "fault reset")
            return
        if p == PowerState.FAULT_REACTION:
            return
        if cmd == "disable voltage" and p in (PowerState.READY, PowerState.SWITCHED_ON,
                                              PowerState.ENABLED, PowerState.QUICK_STOP):
            self._set_power(PowerState.SWITCH_ON_DISABLED, "disable voltage")
        elif cmd == "quick stop":
            if p == PowerState.ENABLED:
                self._set_power(PowerState.QUICK_STOP, "quick stop")
            elif p in (PowerState.READY, PowerState.SWITCHED_ON):
                self._set_power(PowerState.SWITCH_ON_DISABLED, "quick stop")
        elif cmd == "shutdown" and p in (PowerState.SWITCH_ON_DISABLED, PowerState.SWITCHED_ON,
                                         PowerState.ENABLED):
            self._set_power(PowerState.READY, "shutdown")
        elif cmd == "switch on" and p in (PowerState.READY, PowerState.ENABLED):
            self._set_power(PowerState.SWITCHED_ON,
                            "switch on" if p == PowerState.READY else "disable operation")
        elif cmd == "enable operation" and p == PowerState.SWITCHED_ON:
            self._set_power(PowerState.ENABLED, "enable operation")

    def on_sdo_write(self, index: int, sub: int, value: int) -> None:
        if index == objects.MODES_OF_OPERATION and value not in (0, MODE_CST):
            raise SdoAbortedError(0x06090030)  # value range exceeded: mode 10 only
        if index == objects.CONTROLWORD:
            self.controlword(value)
        elif index == objects.TARGET_TORQUE:
            self._target_pm = value

    # -- bus events ------------------------------------------------------------------------
    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.deaf or self.state != STATE_OPERATIONAL:
            return
        if len(data) != self._layout(objects.RPDO1_MAPPING)[0].size:
            return  # a PDO of the wrong length is not processed (CiA 301)
        self._pending = self.unpack_pdo(objects.RPDO1_MAPPING, bytes(data))
        self._last_rpdo = self.clock()

    def on_sync(self) -> bytes | None:
        """SYNC: latch the last RPDO, then the TPDO payload (None when none is due)."""
        self._last_sync = self.clock()
        if self.state != STATE_OPERATIONAL:
            return None
        if self._pending is not None:
            values, self._pending = self._pending, None
            if objects.TARGET_TORQUE in values:
                self._target_pm = values[objects.TARGET_TORQUE]
            if objects.CONTROLWORD in values:
                self.controlword(values[objects.CONTROLWORD])
        return super().on_sync()

    def tick(self) -> None:
        super().tick()
        now = self.clock()
        if (self.power == PowerState.QUICK_STOP
                and self.get(objects.QUICK_STOP_OPTION) in (0, 1, 2, 3, 4)):
            self._set_power(PowerState.SWITCH_ON_DISABLED, "quick stop complete, torque zero")
        if self.power == PowerState.FAULT_REACTION:
            self._set_power(PowerState.FAULT, "fault reaction complete, torque zero")
        deadline_ms = self.get(objects.RPDO1_COMMUNICATION, 5)
        if (deadline_ms and self.state == STATE_OPERATIONAL and not self._lost_reported
                and self.power in (PowerState.SWITCHED_ON, PowerState.ENABLED)):
            limit = deadline_ms / 1000.0
            if self._last_sync is not None and now - self._last_sync > limit:
                self.on_connection_lost("SYNC", EMCY_SYNC_LOST)
            elif self._last_rpdo is not None and now - self._last_rpdo > limit:
                self.on_connection_lost("RPDO", EMCY_RPDO_TIMEOUT)

    def on_connection_lost(self, what: str, emcy_code: int) -> None:
        self._lost_reported = True
        option = self.get(objects.ABORT_CONNECTION)
        log.warning("drive node %d: %s lost; 0x6007 = %d", self.id, what, option)
        self.send_emcy(emcy_code, ERR_REG_GENERIC | ERR_REG_COMMUNICATION)
        if option == ABORT_FAULT:
            self.fault(emcy_code, send=False)
        elif option == ABORT_DISABLE_VOLTAGE and self.power != PowerState.SWITCH_ON_DISABLED:
            self._set_power(PowerState.SWITCH_ON_DISABLED, f"{what} lost: disable voltage")
        elif option == ABORT_QUICK_STOP and self.power == PowerState.ENABLED:
            self._set_power(PowerState.QUICK_STOP, f"{what} lost: quick stop")
        elif option == ABORT_QUICK_STOP and self.power in (PowerState.READY,
                                                            PowerState.SWITCHED_ON):
            self._set_power(PowerState.SWITCH_ON_DISABLED, f"{what} lost")

    def fault(self, code: int, register: int = ERR_REG_GENERIC, send: bool = True) -> None:
        """A drive fault: FAULT REACTION ACTIVE → FAULT, 0x603F = code, EMCY."""
        self.set(objects.ERROR_CODE, 0, code)
        if send:
            self.send_emcy(code, register)
        if self.power not in (PowerState.FAULT, PowerState.FAULT_REACTION):
            self._set_power(PowerState.FAULT_REACTION, f"fault 0x{code:04X}")
