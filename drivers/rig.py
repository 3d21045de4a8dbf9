"""The rig as the loop sees it, in the way ros2_control's hardware interface is one: `sync`
starts a cycle, `read` gives each device's newest reply decoded, in SI units, with the plant
time of the SYNC it answers (`rtctl_drivers.sync_pairing`), and `write` sends the drive's RPDO
and, when due, the master's heartbeat. One CAN socket (the loop's, kernel-filtered to the
two TPDOs), frames built once: only their bytes change, nothing is allocated per cycle.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import can

from rtctl_drivers import cia402, cia406
from rtctl_drivers.canopen_ids import (
    STATE_OPERATIONAL,
    SYNC_ID,
    heartbeat_data,
    heartbeat_id,
    rpdo1_id,
    tpdo1_id,
)
from rtctl_drivers.sync_pairing import NONE, ReplyCount, SyncLog
from rtctl_drivers.units import Units

# In lockstep the replies come as fast as the simulator makes them: a generous wait.
LOCKSTEP_READ_TIMEOUT_S = 0.5


@dataclass(frozen=True)
class CycleTiming:
    """How a cycle on the rig keeps time, the control loop's and commissioning's alike:
    periods of plant time, each `slowdown` times as long on the wall (a slowed VM); the
    TPDOs awaited `read_budget_fraction` of the wall period after SYNC (in lockstep, as long
    as the simulator takes); the master's heartbeat every `heartbeat_ms`."""

    rate_hz: float
    heartbeat_ms: int
    read_budget_fraction: float = 0.6
    slowdown: float = 1.0
    lockstep: bool = False

    # Derived once: the cycle reads them every period.
    @cached_property
    def period_s(self) -> float:  # plant time
        return 1.0 / self.rate_hz

    @cached_property
    def wall_period_s(self) -> float:
        return self.period_s * self.slowdown

    @cached_property
    def read_budget_s(self) -> float:
        return (LOCKSTEP_READ_TIMEOUT_S if self.lockstep
                else self.read_budget_fraction * self.wall_period_s)

    @cached_property
    def heartbeat_every(self) -> int:  # cycles
        return max(1, round(self.heartbeat_ms / 1000 / self.period_s))

    def heartbeat_due(self, k: int) -> bool:
        return k % self.heartbeat_every == 0


@dataclass(frozen=True)
class RigIds:
    """The node ids on the bus: the drive (CiA 402), the encoder (CiA 406), the master."""

    drive: int
    encoder: int
    master: int


class Reading:
    """The newest reply of each device, filled in place by `CanRig.read`; `got_drive` and
    `got_encoder` say whether this cycle brought one (otherwise the fields hold the last)."""

    __slots__ = (
        "cart_due_t",
        "cart_m",
        "cart_t",
        "discarded",
        "drive_crossed",
        "encoder_crossed",
        "got_drive",
        "got_encoder",
        "statusword",
        "stick_due_t",
        "stick_rad",
        "stick_t",
        "t_last",
        "torque_actual_Nm",
    )

    def __init__(self) -> None:
        self.got_drive = self.got_encoder = False
        self.statusword = 0
        self.cart_m = self.stick_rad = self.torque_actual_Nm = 0.0
        self.cart_t = self.stick_t = 0.0  # plant time (s) of the SYNC each reply answers
        self.cart_due_t = self.stick_due_t = 0.0  # and of its slot on the schedule
        # This cycle's: a reply used after its SYNC's cycle; replies never used.
        self.drive_crossed = self.encoder_crossed = False
        self.discarded = 0
        self.t_last = 0.0  # CLOCK_MONOTONIC when the last reply came in


class CanRig:
    """The drive and the encoder behind one CAN socket, for the loop's thread alone.

    `max_lag`: how many SYNCs a reply may be late before it is called lost (the supervisor's
    stale limit). `bcm`: the kernel's broadcast manager sends SYNC (the socket then carries
    it too), and `plant_now` gives the plant time (s) at which one came.
    """

    def __init__(self, bus: can.BusABC, ids: RigIds, units: Units, max_lag: int,
                 plant_now: Callable[[], float], bcm: bool = False,
                 pdos: cia402.DrivePdos = cia402.PROJECT_PDOS) -> None:
        self.bus = bus
        self.pdos = pdos  # the drive's PDO layout, as its configuration found it
        self._tpdo_size, self._unpack_tpdo = pdos.tpdo.size, pdos.tpdo.unpack_from
        self._pack_rpdo, self._torque_first = pdos.rpdo.pack_into, pdos.rpdo_torque_first
        self._sw_at, self._pos_at, self._torque_at = pdos.tpdo_fields
        self.bcm = bcm
        self.units = units
        self.plant_now = plant_now
        self.syncs = SyncLog(max(32, 2 * max_lag))
        self._drive_count = ReplyCount(self.syncs, max_lag)
        self._encoder_count = ReplyCount(self.syncs, max_lag)
        self._drive_cob, self._encoder_cob = tpdo1_id(ids.drive), tpdo1_id(ids.encoder)
        self._sync = can.Message(arbitration_id=SYNC_ID, data=b"", is_extended_id=False)
        self._rpdo = can.Message(arbitration_id=rpdo1_id(ids.drive),
                                 data=bytearray(pdos.rpdo.size), is_extended_id=False)
        self._heartbeat = can.Message(arbitration_id=heartbeat_id(ids.master),
                                      data=heartbeat_data(STATE_OPERATIONAL),
                                      is_extended_id=False)
        self.reading = Reading()
        self.sync_pending = False  # broadcast manager: the next SYNC came during a read

    # -- SYNC ------------------------------------------------------------------------------
    def sync(self, plant_s: float, due_s: float) -> None:
        """Send the cycle's SYNC, logged at `plant_s` in the slot due at `due_s` (plant s).
        Frames carry wall-clock stamps (python-can: time.time(); SocketCAN: the kernel's
        receive time), and replies are paired with SYNCs by them."""
        self.syncs.sent(time.time(), plant_s, due_s)
        self.bus.send(self._sync)

    def wait_for_sync(self, limit_s: float) -> None:
        """Broadcast manager: receive until its SYNC comes or CLOCK_MONOTONIC `limit_s`."""
        if self.sync_pending:
            self.sync_pending = False
            return
        while (left := limit_s - time.monotonic()) > 0:
            msg = self.bus.recv(timeout=left)
            if msg is not None and msg.arbitration_id == SYNC_ID:
                self.syncs.sent(msg.timestamp, self.plant_now())
                return

    # -- read ------------------------------------------------------------------------------
    def read(self, t_sync: float, budget_s: float, lockstep: bool) -> Reading:
        """Receive the TPDOs until both devices answered the newest SYNC, or for `budget_s`
        after `t_sync` (CLOCK_MONOTONIC); each device's newest reply is decoded. In lockstep
        the simulator has answered already (on the host-local bus, before the SYNC's `send`
        returned): what is not in is lost."""
        n = self.syncs.newest
        drive = encoder = NONE  # the SYNC each device's newest reply in hand answers
        drive_data = encoder_data = b""
        discarded = 0
        r = self.reading
        r.t_last = t_sync
        limit_s = t_sync + budget_s
        bus = self.bus
        # A simulator that answers in the SYNC's own `send` (rtctl_local): what is not in
        # now never comes, so a lost reply costs no wait.
        settled = lockstep and getattr(bus, "peers_handle_in_sender", False)
        while drive < n or encoder < n:
            left = 0.0 if settled else limit_s - time.monotonic()
            if left <= 0 and not settled:
                break
            msg = bus.recv(timeout=left)
            if msg is None:
                break
            cob = msg.arbitration_id
            if cob == self._drive_cob and len(msg.data) == self._tpdo_size:
                j = self._drive_count.answers(msg.timestamp)
                discarded += j == NONE or drive != NONE
                if j != NONE:
                    drive, drive_data = j, msg.data
            elif cob == self._encoder_cob and len(msg.data) == cia406.TPDO.size:
                j = self._encoder_count.answers(msg.timestamp)
                discarded += j == NONE or encoder != NONE
                if j != NONE:
                    encoder, encoder_data = j, msg.data
            elif cob == SYNC_ID and self.bcm:
                self.syncs.sent(msg.timestamp, self.plant_now())  # the next cycle's: due now
                self.sync_pending = True
                continue
            else:
                continue
            r.t_last = time.monotonic()
        if lockstep:
            if drive < n:
                self._drive_count.lost(n)
            if encoder < n:
                self._encoder_count.lost(n)
        r.discarded = discarded
        r.got_drive, r.got_encoder = drive != NONE, encoder != NONE
        r.drive_crossed = r.got_drive and drive < n
        r.encoder_crossed = r.got_encoder and encoder < n
        if r.got_drive:
            tpdo = self._unpack_tpdo(drive_data)
            sw, pos, torque = tpdo[self._sw_at], tpdo[self._pos_at], tpdo[self._torque_at]
            r.statusword, r.cart_t = sw, self.syncs.plant_time(drive)
            r.cart_due_t = self.syncs.due_time(drive)
            r.cart_m, r.torque_actual_Nm = self.units.cart_m(pos), self.units.torque_Nm(torque)
        if r.got_encoder:
            r.stick_t, r.stick_due_t = self.syncs.plant_time(encoder), self.syncs.due_time(encoder)
            r.stick_rad = self.units.stick_rad(cia406.TPDO.unpack_from(encoder_data)[0])
        return r

    # -- write -----------------------------------------------------------------------------
    def write(self, controlword: int, torque_Nm: float, heartbeat: bool) -> None:
        """The drive's RPDO (applied at the next SYNC); the master's heartbeat if due."""
        torque = self.units.torque_per_mille(torque_Nm)
        if self._torque_first:
            self._pack_rpdo(self._rpdo.data, 0, torque, controlword)
        else:
            self._pack_rpdo(self._rpdo.data, 0, controlword, torque)
        self.bus.send(self._rpdo)
        if heartbeat:
            self.bus.send(self._heartbeat)
