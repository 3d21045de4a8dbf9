"""Hardware-in-the-loop on SocketCAN vcan0: `rtctl sim` as its own process, candump as an
independent observer. Runs where vcan0 exists: `tools/vcan-vm -- python3 -m pytest -m hil`."""

from __future__ import annotations

import itertools
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

ROOT = Path(__file__).resolve().parent.parent.parent
pytestmark = [
    pytest.mark.hil,
    pytest.mark.skipif(not Path("/sys/class/net/vcan0").exists(), reason="no vcan0 here"),
]


@pytest.fixture
def candump(tmp_path):
    if shutil.which("candump") is None:
        pytest.skip("candump (can-utils) not installed")
    log = tmp_path / "candump.log"
    with open(log, "w") as f:
        proc = subprocess.Popen(["candump", "-L", "vcan0"], stdout=f)
    time.sleep(0.5)
    yield log
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=10)


def frames(log: Path) -> list[tuple[float, int, bytes]]:
    """candump -L lines: (1700000000.123456) vcan0 181#3702..."""
    out = []
    for line in log.read_text().splitlines():
        stamp, _, frame = line.split()
        cob, _, data = frame.partition("#")
        out.append((float(stamp.strip("()")), int(cob, 16), bytes.fromhex(data)))
    return out


@pytest.fixture
def sim(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "rtctl.cli", "sim", "--interface",
                             "socketcan", "--channel", "vcan0"], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    bus = can.Bus(interface="socketcan", channel="vcan0")
    end = time.monotonic() + 120  # TCG: imports alone take ~10 s
    while time.monotonic() < end:
        msg = bus.recv(timeout=1.0)
        if msg is not None and msg.arbitration_id == 0x701 and bytes(msg.data) == b"\x00":
            break
    else:
        proc.kill()
        pytest.fail("no boot-up from the simulated drive: " + proc.stdout.read())
    yield proc, bus
    bus.shutdown()
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=30)


def test_sim_answers_sync_over_socketcan(sim, candump):
    _, bus = sim
    bus.send(can.Message(arbitration_id=0, data=[0x01, 0], is_extended_id=False))
    time.sleep(0.5)
    for _ in range(50):
        bus.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        time.sleep(0.02)
    time.sleep(1.0)
    seen = frames(candump)
    ids = [cob for _, cob, _ in seen]
    assert ids.count(0x80) == 50
    assert ids.count(0x181) >= 45 and ids.count(0x182) >= 45
    sw, pos, _ = struct.unpack("<Hih", next(d for _, c, d in seen if c == 0x181))
    assert sw & 0x4F == 0x40 and pos == -58500  # held at the paper's x0 = -0.117 m
    syncs = [t for t, c, _ in seen if c == 0x80]
    gaps = [b - a for a, b in itertools.pairwise(syncs)]
    print(f"SYNC period as candump saw it: median {sorted(gaps)[len(gaps) // 2] * 1e3:.2f} ms, "
          f"max {max(gaps) * 1e3:.2f} ms; kernel {os.environ.get('RTCTL_HIL_KERNEL')}, "
          f"{os.environ.get('RTCTL_HIL_ACCEL')}")


def test_drive_stops_on_its_own_when_the_master_dies(sim, candump):
    _, bus = sim
    import canopen
    net = canopen.Network(can.Bus(interface="socketcan", channel="vcan0"))
    net.connect()
    drive = canopen.RemoteNode(1, canopen.ObjectDictionary())
    net.add_node(drive)
    drive.sdo.RESPONSE_TIMEOUT = 5.0
    drive.sdo.download(0x6060, 0, struct.pack("<b", 10))
    drive.sdo.download(0x1016, 1, struct.pack("<I", (127 << 16) | 300))
    # A guest under TCG runs Python ~6x slower: a 500 ms RPDO/SYNC deadline, not 20 ms.
    drive.sdo.download(0x1400, 5, struct.pack("<H", 500))
    bus.send(can.Message(arbitration_id=0, data=[0x01, 1], is_extended_id=False))
    for cw in [0x06] * 10 + [0x07] * 10 + [0x0F] * 40:  # a master, cycling at 100 Hz
        bus.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        bus.send(can.Message(arbitration_id=0x201, data=struct.pack("<Hh", cw, 100),
                             is_extended_id=False))
        bus.send(can.Message(arbitration_id=0x77F, data=[5], is_extended_id=False))
        time.sleep(0.01)
    (torque_on,) = struct.unpack("<h", drive.sdo.upload(0x6077, 0))
    died = time.time()  # the master goes silent, as a SIGKILLed daemon does
    time.sleep(2.0)
    (torque_off,) = struct.unpack("<h", drive.sdo.upload(0x6077, 0))
    (sw,) = struct.unpack("<H", drive.sdo.upload(0x6041, 0))
    net.disconnect()
    assert torque_on == 100 and torque_off == 0
    assert sw & 0x4F == 0x40  # SWITCH ON DISABLED after the quick stop
    emcy = [(t, d) for t, c, d in frames(candump) if c == 0x81 and t > died]
    assert emcy, "no EMCY from the drive on the bus"
    assert emcy[0][0] - died < 1.5  # its 500 ms deadline, plus a slow guest
