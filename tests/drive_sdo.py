"""Ask the simulated drive on vcan0 itself, by SDO, how it stands: an observer of the rig
that is not the daemon (the HIL and the systemd tests)."""

from __future__ import annotations

import struct

import can
import canopen

DRIVE_NODE = 1


def drive_word() -> dict[str, int]:
    """The drive's statusword (0x6041) and torque actual (0x6077, per mille)."""
    net = canopen.Network(can.Bus(interface="socketcan", channel="vcan0"))
    net.connect()
    try:
        node = canopen.RemoteNode(DRIVE_NODE, canopen.ObjectDictionary())
        net.add_node(node)
        node.sdo.RESPONSE_TIMEOUT = 10.0
        (sw,) = struct.unpack("<H", node.sdo.upload(0x6041, 0))
        (torque,) = struct.unpack("<h", node.sdo.upload(0x6077, 0))
        return {"statusword": sw, "torque_per_mille": torque}
    finally:
        net.disconnect()
