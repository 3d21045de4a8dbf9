"""CiA 301's predefined connection set and NMT codes: the COB-ID of each service of a node
and the bytes of NMT frames, in one place for the master's loop, daemon and drivers, and
for the simulated devices.

Only the functions' results appear on the bus: the loop computes its COB-IDs once, at
construction, and compares plain ints on its hot path.
"""

from __future__ import annotations

NMT_ID = 0x000  # NMT commands: [command specifier, node id (0: all nodes)]
SYNC_ID = 0x080  # SYNC: no data
COB_ID_MASK = 0x7FF  # an 11-bit (standard) identifier
PDO_INVALID = 0x80000000  # bit 31 of a PDO's COB-ID (sub 1): the PDO is off


def emcy_id(node_id: int) -> int:
    return 0x080 + node_id


def tpdo1_id(node_id: int) -> int:
    return 0x180 + node_id


def rpdo1_id(node_id: int) -> int:
    return 0x200 + node_id


def sdo_tx_id(node_id: int) -> int:
    """SDO server → client: the device's SDO replies."""
    return 0x580 + node_id


def heartbeat_id(node_id: int) -> int:
    return 0x700 + node_id


# NMT command specifiers: an NMT frame's first byte.
NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL = 0x01, 0x02, 0x80
NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 0x81, 0x82
# NMT states: a heartbeat's byte (0x00 is the boot-up message).
STATE_INITIALISING, STATE_STOPPED, STATE_OPERATIONAL, STATE_PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F


def nmt_command(command: int, node_id: int = 0) -> bytes:
    """The data of an NMT frame (COB-ID `NMT_ID`); node 0 addresses every node."""
    return bytes([command, node_id])


def heartbeat_data(state: int) -> bytes:
    """The one data byte of a heartbeat: the sender's NMT state."""
    return bytes([state])
