"""A minimal state-feedback master on a raw python-can bus, for testing the simulator alone.

It is deliberately not the daemon: NMT start, mode 10 by SDO through canopen, then per
cycle SYNC → both TPDOs → finite differences → u = Kx → RPDO, in lockstep.
"""

from __future__ import annotations

import math
import struct

import can
import canopen
import numpy as np

from rtctl.config import RigConfig

CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE = 0x06, 0x07, 0x0F


class MinimalMaster:
    def __init__(self, cfg: RigConfig, channel: str, K, budget_s: float = 2.0) -> None:
        self.cfg = cfg
        self.K = np.asarray(K, float).ravel()
        self.period = 1.0 / cfg.control.rate_hz
        self.budget_s = budget_s
        self.bus = can.Bus(interface="rtctl_local", channel=channel)
        self.net = canopen.Network(can.Bus(interface="rtctl_local", channel=channel))
        self.net.NOTIFIER_CYCLE = 0.05
        self.net.connect()
        self.drive = canopen.RemoteNode(cfg.bus.drive_node_id, canopen.ObjectDictionary())
        self.net.add_node(self.drive)
        self.prev: tuple[float, float] | None = None
        self.frames: list[list[can.Message]] = []  # what each cycle received

    def start(self) -> None:
        self.drive.sdo.download(0x6060, 0, struct.pack("<b", 10))
        self.bus.send(can.Message(arbitration_id=0, data=[0x01, 0], is_extended_id=False))
        self.net.disconnect()

    def cycle(self, k: int, cw: int | None = None) -> tuple[float, ...]:
        """One cycle; returns (x_c, xdot_c, theta, thetadot, u) from this cycle's TPDOs."""
        b, sn = self.cfg.bus, self.cfg.sensors
        tpdo_drive, tpdo_enc = 0x180 + b.drive_node_id, 0x180 + b.encoder_node_id
        self.bus.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        got: dict[int, bytes] = {}
        seen: list[can.Message] = []
        while len(got) < 2:
            msg = self.bus.recv(timeout=self.budget_s)
            if msg is None:
                break
            seen.append(msg)
            if msg.arbitration_id in (tpdo_drive, tpdo_enc):
                got[msg.arbitration_id] = bytes(msg.data)
        self.frames.append(seen)
        if len(got) < 2 and self.budget_s >= 1.0:
            raise TimeoutError(f"cycle {k}: TPDOs missing, got {sorted(got)}")
        prev = self.prev or (0.0, 0.0)
        xc = th = math.nan
        if tpdo_drive in got:
            _, pos, _ = struct.unpack("<HiH", got[tpdo_drive])
            xc = pos / sn.cart_counts_per_rev * self.cfg.plant.ballscrew_pitch_m_per_rev
        if tpdo_enc in got:
            (enc,) = struct.unpack("<I", got[tpdo_enc])
            enc = enc - (1 << 32) if enc >= 1 << 31 else enc
            th = enc / sn.stick_counts_per_rev * 2 * math.pi
        if self.prev is None:
            prev = (xc, th)
        x = (xc, (xc - prev[0]) / self.period, th, (th - prev[1]) / self.period)
        self.prev = (xc, th)
        u = float(self.K @ np.array(x)) if k >= 3 and not any(map(math.isnan, x)) else 0.0
        if cw is None:
            cw = (CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE)[min(k, 2)]
        pm = max(-32768, min(32767, round(u * 1e6 / sn.rated_torque_mNm)))
        self.bus.send(can.Message(arbitration_id=0x200 + b.drive_node_id,
                                  data=struct.pack("<Hh", cw, pm), is_extended_id=False))
        return (*x, u)

    def close(self) -> None:
        self.bus.shutdown()
