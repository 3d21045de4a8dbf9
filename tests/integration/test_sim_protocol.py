"""The simulated devices against the canopen library as an independent master (real time)."""

from __future__ import annotations

import dataclasses
import itertools
import statistics
import struct
import time

import can
import pytest

from .conftest import drain, drive_node, encoder_node, frames

DRIVE_OBJECTS = [  # every object the daemon reads or writes on the drive
    (0x1000, 0, 0x00020192), (0x1001, 0, 0), (0x1005, 0, 0x80), (0x1006, 0, 1000),
    (0x1014, 0, 0x81), (0x1016, 1, 0), (0x1017, 0, 0), (0x1018, 2, 0x402),
    (0x1400, 1, 0x201), (0x1400, 2, 1), (0x1400, 5, 20), (0x1600, 0, 2),
    (0x1600, 1, 0x60400010), (0x1600, 2, 0x60710010), (0x1800, 1, 0x181), (0x1800, 2, 1),
    (0x1A00, 0, 3), (0x1A00, 1, 0x60410010), (0x1A00, 2, 0x60640020),
    (0x1A00, 3, 0x60770010), (0x6007, 0, 3), (0x603F, 0, 0), (0x605A, 0, 2),
    (0x6060, 0, 0), (0x6061, 0, 0), (0x6072, 0, 4000), (0x6076, 0, 2000), (0x6077, 0, 0),
    (0x608F, 1, 10000), (0x6502, 0, 0x200),
]
ENCODER_OBJECTS = [
    (0x1000, 0, 0x00010196), (0x1018, 2, 0x406), (0x1800, 1, 0x182), (0x1800, 2, 1),
    (0x1A00, 0, 1), (0x1A00, 1, 0x60040020), (0x6001, 0, 10000), (0x6003, 0, 0),
]


def test_sdo_reads_of_every_object_the_daemon_uses(sim_factory, master):
    sim_factory()
    drive, enc = drive_node(master), encoder_node(master)
    for node, table in ((drive, DRIVE_OBJECTS), (enc, ENCODER_OBJECTS)):
        for index, sub, expected in table:
            obj = node.sdo[index] if sub == 0 and not hasattr(node.sdo[index], "__getitem__") \
                else node.sdo[index][sub]
            assert obj.raw == expected, f"node {node.id} 0x{index:04X}:{sub}"
    # Live values: the cart at the paper's x0 = -0.117 m is -0.117 / 0.02 * 10000 counts.
    assert drive.sdo[0x6064].raw == pytest.approx(-58500, abs=50)
    assert drive.sdo[0x6041].raw & 0x4F == 0x40  # SWITCH ON DISABLED


def test_sdo_refuses_other_modes_and_unknown_objects(sim_factory, master):
    sim_factory()
    drive = drive_node(master)
    drive.sdo[0x6060].raw = 10
    assert drive.sdo[0x6061].raw == 10
    with pytest.raises(Exception, match="0x06090030"):
        drive.sdo[0x6060].raw = 8
    with pytest.raises(Exception, match="0x06020000"):
        drive.sdo.upload(0x2FFF, 0)
    with pytest.raises(Exception, match="0x06010002"):  # read-only
        drive.sdo.download(0x6041, 0, b"\x00\x00")


def test_boot_up_and_nmt_transitions(sim_factory, master, raw_bus):
    sim = sim_factory()
    drive = drive_node(master)
    drive.sdo[0x1017].raw = 20  # heartbeat 20 ms
    drive.sdo[0x6072].raw = 1234  # an application object
    hb = [m.data[0] for m in frames(raw_bus, 0.1) if m.arbitration_id == 0x701]
    assert hb[0] == 0x00 and set(hb[1:]) == {0x7F}  # boot-up, then PRE-OPERATIONAL
    drive.nmt.state = "OPERATIONAL"
    time.sleep(0.1)
    assert sim.drive.state == 0x05
    drive.nmt.state = "STOPPED"
    time.sleep(0.1)
    assert sim.drive.state == 0x04
    drain(raw_bus)
    hb = [m.data[0] for m in frames(raw_bus, 0.1) if m.arbitration_id == 0x701]
    assert hb and set(hb) == {0x04}
    # Reset communication: comm objects back to defaults (no heartbeat), application kept.
    # A STOPPED heartbeat can still leave between the command and the drive taking it; after
    # the boot-up, nothing (the heartbeat is off again).
    t_reset = time.time()
    raw_bus.send(can.Message(arbitration_id=0, data=[0x82, 1], is_extended_id=False))
    boot = [m for m in frames(raw_bus, 0.2) if m.timestamp >= t_reset]
    hb = [bytes(m.data) for m in boot if m.arbitration_id == 0x701]
    assert b"\x00" in hb, f"no boot-up after reset communication: {hb}"
    first = hb.index(b"\x00")
    assert set(hb[:first]) <= {b"\x04"} and hb[first:] == [b"\x00"], hb
    assert drive.sdo[0x1017].raw == 0 and drive.sdo[0x6072].raw == 1234
    # Reset node: everything back to the EDS defaults, and a boot-up again.
    t_reset = time.time()
    raw_bus.send(can.Message(arbitration_id=0, data=[0x81, 0], is_extended_id=False))
    boot = [m for m in frames(raw_bus, 0.2) if m.timestamp >= t_reset]
    assert [m.arbitration_id for m in boot if bytes(m.data) == b"\x00"] == [0x701, 0x702]
    assert drive.sdo[0x6072].raw == 4000
    assert sim.drive.state == sim.encoder.state == 0x7F


def test_heartbeat_period(sim_factory, master, raw_bus):
    sim_factory()
    drive_node(master).sdo[0x1017].raw = 50
    stamps = [m.timestamp for m in frames(raw_bus, 1.2) if m.arbitration_id == 0x701]
    gaps = [b - a for a, b in itertools.pairwise(stamps)]
    assert len(gaps) >= 15
    assert statistics.median(gaps) == pytest.approx(0.050, abs=0.005)


def _operational_with_sync(master, period: float = 0.005):
    drive = drive_node(master)
    drive.nmt.state = "OPERATIONAL"
    drive.setup_402_state_machine(read_pdos=True)
    drive.sdo[0x6060].raw = 10
    master.sync.start(period)
    drive.rpdo[1].start(period)
    return drive


def test_basenode402_drives_the_power_state_machine(sim_factory, master):
    sim = sim_factory()
    drive = _operational_with_sync(master)
    try:
        drive.state = "OPERATION ENABLED"
        assert sim.drive.power == "OPERATION ENABLED"
        assert drive.statusword & 0x6F == 0x27 and drive.statusword & 0x1200 == 0x1200
        drive.state = "SWITCHED ON"
        drive.state = "SWITCH ON DISABLED"
        assert sim.drive.power == "SWITCH ON DISABLED"
    finally:
        master.sync.stop()
        drive.rpdo[1].stop()


def test_pdo_contents_and_timing_relative_to_sync(cfg, sim_factory, master, raw_bus, observer):
    # A still platform and an upright, resting stick: an equilibrium, so the readings are
    # exact whenever they are taken.
    still = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, platform_scale=0.0))
    sim_factory(cfg=still, x0=(0.05, 0.0, 0.0, 0.0))
    drive_node(master).nmt.state = "OPERATIONAL"
    encoder_node(master).nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    for _ in range(20):
        raw_bus.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        time.sleep(0.005)
    end = time.monotonic() + 5
    while len(pdos := [m for m in observer() if m.arbitration_id in (0x181, 0x182)]) < 40:
        assert time.monotonic() < end, f"{len(pdos)} of 40 TPDOs within 5 s of 20 SYNCs"
        time.sleep(0.01)
    time.sleep(0.05)  # any TPDO beyond one per SYNC
    seen = [m for m in observer() if m.arbitration_id in (0x80, 0x181, 0x182)]
    t181 = [m for m in seen if m.arbitration_id == 0x181]
    t182 = [m for m in seen if m.arbitration_id == 0x182]
    assert len(t181) == len(t182) == 20  # one TPDO per SYNC each, transmission type 1
    # Each SYNC is followed by both TPDOs before the next SYNC: the sample is of that SYNC.
    order = [m.arbitration_id for m in seen]
    assert order == [0x80, 0x181, 0x182] * 20
    lag = [b.timestamp - a.timestamp for a, b in zip(seen[::3], seen[2::3], strict=True)]
    # The median: this host stops the process for up to 96 ms now and then, and a stop
    # between a SYNC and its TPDOs is the host's, not the simulator's (well under 1 ms here).
    assert statistics.median(lag) < 0.002, f"SYNC to second TPDO: {lag} s"
    sw, pos, torque = struct.unpack("<HiH", t181[-1].data)
    assert sw & 0x4F == 0x40 and torque == 0
    assert pos == 25000  # 0.05 m / 0.02 m/rev * 10000 counts/rev
    assert struct.unpack("<i", t182[-1].data) == (0,)


@pytest.mark.parametrize(("quiet", "emcy_code", "within_s"), [
    ("everything", 0x8700, 0.020),  # a crashed daemon: no SYNC, RPDO or heartbeat
    ("heartbeat", 0x8130, 0.100),
    ("rpdo", 0x8250, 0.020),
    ("sync", 0x8700, 0.020),
])
def test_drive_stops_the_torque_when_the_master_goes_quiet(sim_factory, master, raw_bus,
                                                           observer, quiet, emcy_code,
                                                           within_s):
    sim = sim_factory()
    drive = drive_node(master)
    drive.sdo[0x1016][1].raw = (127 << 16) | 100  # watch node 127 with 100 ms
    drive.sdo[0x6060].raw = 10
    drive.nmt.state = "OPERATIONAL"

    def cycle(cw: int, sync: bool = True, rpdo: bool = True, heartbeat: bool = True) -> None:
        if sync:
            raw_bus.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        if rpdo:
            raw_bus.send(can.Message(arbitration_id=0x201, data=struct.pack("<Hh", cw, 100),
                                     is_extended_id=False))
        if heartbeat:
            raw_bus.send(can.Message(arbitration_id=0x77F, data=[5], is_extended_id=False))
        time.sleep(0.002)

    for cw in (0x06, 0x07, 0x0F, 0x0F, 0x0F):
        for _ in range(5):
            cycle(cw)
    assert sim.drive.power == "OPERATION ENABLED"
    assert sim.drive.torque_Nm() == pytest.approx(0.2)  # 100 per mille of 2 N*m
    t_quiet = time.monotonic()
    keep = {"sync": quiet not in ("everything", "sync"),
            "rpdo": quiet not in ("everything", "rpdo"),
            "heartbeat": quiet not in ("everything", "heartbeat")}
    while sim.drive.torque_Nm() != 0.0 and time.monotonic() - t_quiet < 2.0:
        cycle(0x0F, **keep)
    stopped_after = time.monotonic() - t_quiet
    assert sim.drive.torque_Nm() == 0.0
    assert sim.drive.power in ("QUICK STOP ACTIVE", "SWITCH ON DISABLED")  # 0x6007 = 3
    # Its own deadline (counted from the last frame, up to one 2 ms cycle before t_quiet),
    # plus scheduling noise.
    assert within_s - 0.005 <= stopped_after < within_s + 0.4
    for _ in range(5):
        cycle(0x0F, **keep)
    time.sleep(0.05)
    emcy = [bytes(m.data) for m in observer() if m.arbitration_id == 0x81]
    assert emcy and int.from_bytes(emcy[0][:2], "little") == emcy_code
    sw = [struct.unpack("<HiH", m.data)[0] for m in observer() if m.arbitration_id == 0x181]
    if keep["sync"]:
        assert sw[-1] & 0x4F == 0x40  # the TPDO says SWITCH ON DISABLED, torque actual 0
