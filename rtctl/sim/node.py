"""A simulated CANopen device: NMT, heartbeat, SDO server and PDOs, built from its EDS.

canopen's `LocalNode` gives the object dictionary and the SDO server; NMT is done here,
because its `NmtSlave` neither restores the object dictionary nor sends a boot-up message
on reset node / reset communication, and its heartbeat runs on the wall clock where the
simulator's lockstep mode needs simulated time. PDO frames are packed from the mapping
objects (0x1600/0x1A00) as the device holds them, so a master that remaps sees the change.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Callable

import canopen
from canopen.sdo import SdoAbortedError

from rtctl_drivers import objects
from rtctl_drivers.canopen_ids import (
    COB_ID_MASK,
    NMT_PRE_OPERATIONAL,
    NMT_RESET_COMMUNICATION,
    NMT_RESET_NODE,
    NMT_START,
    NMT_STOP,
    PDO_INVALID,
    STATE_INITIALISING,
    STATE_OPERATIONAL,
    STATE_PRE_OPERATIONAL,
    STATE_STOPPED,
    emcy_id,
    heartbeat_id,
)
from rtctl_drivers.device import EDS_DIR  # the same EDS files both sides of the bus use

log = logging.getLogger("rtctl.sim")


STATE_NAMES = {STATE_INITIALISING: "INITIALISING", STATE_STOPPED: "STOPPED",
               STATE_OPERATIONAL: "OPERATIONAL", STATE_PRE_OPERATIONAL: "PRE-OPERATIONAL"}

EMCY_HEARTBEAT = 0x8130  # life guard / heartbeat error
EMCY_RPDO_TIMEOUT = 0x8250
EMCY_SYNC_LOST = 0x8700  # sync controller
EMCY_LIMIT_SWITCH = 0xFF10  # manufacturer-specific: a limit switch of 0x60FD closed


class SimNode:
    """One device on the bus; the simulator calls `on_sync` and `tick` with its own clock."""

    def __init__(self, network: canopen.Network, node_id: int, eds: str, master_id: int,
                 clock: Callable[[], float], label: str) -> None:
        self.network = network
        self.id = node_id
        self.master_id = master_id
        self.clock = clock
        self.label = label
        self.od_node = canopen.LocalNode(node_id, str(EDS_DIR / eds))
        network.add_node(self.od_node)
        # NMT and the heartbeat are ours (see the module docstring): canopen's NmtSlave
        # would start a second, wall-clock heartbeat of its own on every write to 0x1017.
        network.unsubscribe(0, self.od_node.nmt.on_command)
        self.od_node._write_callbacks.remove(self.od_node.nmt.on_write)
        network.subscribe(0, self._on_nmt)
        network.subscribe(heartbeat_id(master_id), self._on_master_heartbeat)
        self.od_node.add_read_callback(self._on_sdo_read)
        self.od_node.add_write_callback(self._on_sdo_write)
        self.state = STATE_INITIALISING
        self.silent = False  # transmits nothing (fault injection)
        self.heartbeat_silent = False  # transmits everything but its heartbeat
        self.deaf = False  # receives nothing (fault injection: bus silence)
        self._next_heartbeat = 0.0
        self._master_seen: float | None = None
        self._heartbeat_lost = False
        self._sync_count = 0
        # Decoded values and PDO maps, kept in step with every write: the SYNC path reads
        # a dozen objects per cycle and decoding them each time cost most of its budget.
        self._values: dict[tuple[int, int], int] = {}
        self._vars: dict[tuple[int, int], object] = {}
        self._maps: dict[int, list[tuple[int, int]]] = {}
        self._layouts: dict[int, tuple[struct.Struct, list[tuple[int, int]]]] = {}
        self._live = self.live_objects()

    # -- object dictionary ---------------------------------------------------------------
    def live_objects(self) -> dict[int, Callable[[int], int]]:
        """The objects the device computes (statusword, positions) by index, each called
        with the subindex; every other object reads what is stored."""
        return {}

    def get(self, index: int, sub: int = 0) -> int:
        """Read an object as the device itself does (no SDO, so no NMT-state check)."""
        live = self._live.get(index)
        if live is not None:
            return live(sub)
        key = (index, sub)
        value = self._values.get(key)
        if value is None:
            var = self._var(index, sub)
            raw = self.od_node.data_store.get(index, {}).get(sub)
            if raw is not None:
                value = var.decode_raw(raw)
            else:
                value = var.value if var.value is not None else (var.default or 0)
            self._values[key] = value
        return value

    def set(self, index: int, sub: int, value: int) -> None:
        """Write an object as the device itself does (no SDO, no access check)."""
        var = self._var(index, sub)
        self.od_node.data_store.setdefault(index, {})[sub] = var.encode_raw(value)
        self._written(index, sub, value)

    def _written(self, index: int, sub: int, value: int) -> None:
        self._values[(index, sub)] = value
        if index in objects.PDO_PARAMETERS:
            self._maps.clear()
            self._layouts.clear()

    def _var(self, index: int, sub: int):
        key = (index, sub)
        var = self._vars.get(key)
        if var is None:
            obj = self.od_node.object_dictionary[index]
            var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]
            self._vars[key] = var
        return var

    def _on_sdo_read(self, index: int, subindex: int, od) -> int | None:
        if self.state == STATE_STOPPED:
            raise SdoAbortedError(0x08000022)  # SDO is not served in STOPPED
        live = self._live.get(index)
        return None if live is None else live(subindex)

    def _on_sdo_write(self, index: int, subindex: int, od, data: bytes) -> None:
        if self.state == STATE_STOPPED:
            raise SdoAbortedError(0x08000022)  # not in this device state
        value = od.decode_raw(data)
        self.on_sdo_write(index, subindex, value)
        self._written(index, subindex, value)  # canopen stores the bytes right after this

    def on_sdo_write(self, index: int, sub: int, value: int) -> None:
        """Device-specific checks and effects of an SDO write; raise SdoAbortedError to refuse."""

    # -- NMT -------------------------------------------------------------------------------
    def boot(self, reset_application: bool = True) -> None:
        """Power-on / reset: defaults back into the object dictionary, boot-up, PRE-OP."""
        store = self.od_node.data_store
        self._values.clear()
        self._maps.clear()
        self._layouts.clear()
        if reset_application:
            store.clear()
        else:  # reset communication: only the communication profile area 0x1000–0x1FFF
            for index in [i for i in store if i in objects.COMMUNICATION_AREA]:
                del store[index]
        self.state = STATE_INITIALISING
        self._sync_count = 0
        self.on_reset(reset_application)
        self.send(heartbeat_id(self.id), bytes([STATE_INITIALISING]))  # boot-up
        self._set_state(STATE_PRE_OPERATIONAL)
        self._next_heartbeat = self.clock()
        self._master_seen = None
        self._heartbeat_lost = False

    def on_reset(self, application: bool) -> None:
        """Device-specific state to reset with the object dictionary."""

    def _set_state(self, state: int) -> None:
        if state != self.state:
            log.info("%s node %d NMT %s -> %s", self.label, self.id,
                     STATE_NAMES.get(self.state, self.state), STATE_NAMES[state])
        self.state = state

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.deaf or len(data) < 2 or data[1] not in (0, self.id):
            return
        cmd = data[0]
        if cmd == NMT_START:
            self._set_state(STATE_OPERATIONAL)
        elif cmd == NMT_STOP:
            self._set_state(STATE_STOPPED)
        elif cmd == NMT_PRE_OPERATIONAL:
            self._set_state(STATE_PRE_OPERATIONAL)
        elif cmd in (NMT_RESET_NODE, NMT_RESET_COMMUNICATION):
            self.boot(reset_application=cmd == NMT_RESET_NODE)

    # -- heartbeat -------------------------------------------------------------------------
    def _on_master_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if not self.deaf:
            self._master_seen = self.clock()
            self._heartbeat_lost = False

    def heartbeat_timeout_s(self) -> float | None:
        """From 0x1016:01 when it watches the master (node id in bits 16–23), else None."""
        if objects.CONSUMER_HEARTBEAT not in self.od_node.object_dictionary:
            return None
        entry = self.get(objects.CONSUMER_HEARTBEAT, 1)
        ms = entry & 0xFFFF
        if ms == 0 or (entry >> 16) & 0xFF != self.master_id:
            return None
        return ms / 1000.0

    def tick(self) -> None:
        """Time-driven duties: produce the heartbeat, watch the master's."""
        now = self.clock()
        period_ms = self.get(objects.PRODUCER_HEARTBEAT)
        if (period_ms and now >= self._next_heartbeat and self.state != STATE_INITIALISING
                and not self.heartbeat_silent):
            self.send(heartbeat_id(self.id), bytes([self.state]))
            self._next_heartbeat = max(self._next_heartbeat + period_ms / 1000.0, now)
        timeout = self.heartbeat_timeout_s()
        if (timeout is not None and self._master_seen is not None and not self._heartbeat_lost
                and now - self._master_seen > timeout):
            self._heartbeat_lost = True
            log.warning("%s node %d: master heartbeat lost (%.0f ms)", self.label, self.id,
                        1000 * (now - self._master_seen))
            self.on_connection_lost("heartbeat", EMCY_HEARTBEAT)

    def on_connection_lost(self, what: str, emcy_code: int) -> None:
        """The master went quiet (heartbeat, RPDO or SYNC): the device's own protection."""

    # -- PDOs and EMCY ---------------------------------------------------------------------
    def on_sync(self) -> bytes | None:
        """SYNC: the TPDO1 payload when one is due (transmission type n: every n-th SYNC)."""
        if self.state != STATE_OPERATIONAL:
            return None
        self._sync_count += 1
        kind = self.get(objects.TPDO1_COMMUNICATION, 2)
        if not 1 <= kind <= 240 or self._sync_count % kind:
            return None
        return self.pack_pdo(objects.TPDO1_MAPPING)

    def tpdo_cob_id(self) -> int | None:
        """TPDO1's COB-ID from 0x1800:01; None while its bit 31 (invalid) is set."""
        cob = self.get(objects.TPDO1_COMMUNICATION, 1)
        return None if cob & PDO_INVALID else cob & COB_ID_MASK

    def mapped(self, map_index: int) -> list[tuple[int, int]]:
        """(index, subindex) of each object a PDO maps, from its mapping parameter."""
        entries = self._maps.get(map_index)
        if entries is None:
            count = self.get(map_index, 0)
            entries = [((e >> 16) & 0xFFFF, (e >> 8) & 0xFF)
                       for e in (self.get(map_index, i) for i in range(1, count + 1))]
            self._maps[map_index] = entries
        return entries

    def _layout(self, map_index: int) -> tuple[struct.Struct, list[tuple[int, int]]]:
        """The PDO's frame as one struct over its mapped objects, kept with the maps."""
        layout = self._layouts.get(map_index)
        if layout is None:
            entries = self.mapped(map_index)
            codes = [self._var(i, s).STRUCT_TYPES.get(self._var(i, s).data_type)
                     for i, s in entries]
            if not all(isinstance(c, struct.Struct) for c in codes):
                raise ValueError(f"{self.label} node {self.id}: PDO 0x{map_index:04X} maps an "
                                 "object that is not a plain number")
            layout = struct.Struct("<" + "".join(c.format.lstrip("<") for c in codes)), entries
            self._layouts[map_index] = layout
        return layout

    def pack_pdo(self, map_index: int) -> bytes:
        frame, entries = self._layout(map_index)
        get = self.get
        return frame.pack(*[get(index, sub) for index, sub in entries])

    def unpack_pdo(self, map_index: int, data: bytes) -> dict[int, int]:
        frame, entries = self._layout(map_index)
        return {index: value for (index, _), value in zip(entries, frame.unpack_from(data),
                                                          strict=True)}

    def send_emcy(self, code: int, register: int) -> None:
        self.set(objects.ERROR_REGISTER, 0, register)
        self.send(emcy_id(self.id), code.to_bytes(2, "little") + bytes([register]) + bytes(5))

    def send(self, cob_id: int, data: bytes) -> None:
        if not self.silent:
            self.network.send_message(cob_id, data)

    def set_silent(self, silent: bool) -> None:
        """No frames out at all, SDO answers included."""
        if silent == self.silent:
            return
        self.silent = silent
        sdo = self.od_node.sdo
        if silent:
            self.network.unsubscribe(sdo.rx_cobid, sdo.on_request)
        else:
            self.network.subscribe(sdo.rx_cobid, sdo.on_request)
