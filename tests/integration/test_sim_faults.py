"""Each injected fault, seen as the frames it puts on (or keeps off) the bus, in lockstep.

Open loop (K = 0, drive enabled at zero torque), so that a run with a fault and one without
follow the same physics and can be compared frame by frame.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest

from rtctl.sim.faults import parse_step

from .minimal_master import MinimalMaster

ENC, DRV = 0x182, 0x181


def run(cfg, channel, sim_factory, faults: list[str], cycles: int, budget_s: float = 0.05,
        cw=None):
    sim = sim_factory(lockstep=True, scenario=[parse_step(f) for f in faults])
    master = MinimalMaster(cfg, channel, np.zeros(4), budget_s=budget_s)
    master.start()
    try:
        states = [master.cycle(k, cw(k) if cw else None) for k in range(cycles)]
    finally:
        master.close()
        sim.stop()
    return sim, master.frames, np.array(states)


def ids(cycle_frames) -> list[int]:
    return [m.arbitration_id for m in cycle_frames]


def enc_counts(cycle_frames) -> int | None:
    for m in cycle_frames:
        if m.arbitration_id == ENC:
            (v,) = struct.unpack("<I", m.data)
            return v - (1 << 32) if v >= 1 << 31 else v
    return None


@pytest.mark.parametrize(("count", "missing"), [(1, [10]), (3, [10, 11, 12]),
                                                (-1, list(range(10, 20)))])
def test_drop_encoder_tpdos(cfg, channel, sim_factory, count, missing):
    _, frames, _ = run(cfg, channel, sim_factory, [f"drop@0.0095:count={count}"], 20)
    lost = [k for k, f in enumerate(frames) if ENC not in ids(f)]
    assert lost == missing
    assert all(DRV in ids(f) for f in frames)  # the drive's TPDO is untouched


def test_drop_drive_tpdo(cfg, channel, sim_factory):
    _, frames, _ = run(cfg, channel, sim_factory, ["drop@0.0095:node=drive,count=2"], 15)
    assert [k for k, f in enumerate(frames) if DRV not in ids(f)] == [10, 11]


def test_freeze_encoder_value(cfg, channel, sim_factory):
    _, frames, _ = run(cfg, channel, sim_factory, ["freeze@0.1995:duration_s=0.1"], 400)
    values = [enc_counts(f) for f in frames]
    assert len(set(values[200:300])) == 1  # frozen for 0.1 s
    assert values[310] != values[250]  # the free stick keeps falling and it shows again


def test_jump_in_encoder_value(cfg, channel, sim_factory):
    _, ref, _ = run(cfg, channel, sim_factory, [], 40)
    _, frames, _ = run(cfg, channel, sim_factory, ["jump@0.0195:counts=500"], 40)
    diff = [enc_counts(a) - enc_counts(b) for a, b in zip(frames, ref, strict=True)]
    assert diff[:20] == [0] * 20 and diff[20:] == [500] * 20


def test_delayed_encoder_frames_arrive_a_cycle_late(cfg, channel, sim_factory):
    _, ref, _ = run(cfg, channel, sim_factory, [], 60)
    _, frames, _ = run(cfg, channel, sim_factory, ["delay@0.0195:delay_ms=0.5,duration_s=0.02"],
                       60)
    late = [enc_counts(f) for f in frames]
    on_time = [enc_counts(f) for f in ref]
    assert late[19] == on_time[19]
    assert late[20] is None  # held back past its cycle...
    assert late[21:40] == on_time[20:39]  # ...and each arrives one cycle late


def test_drive_fault_emcy_statusword_and_reset(cfg, channel, sim_factory):
    def cw(k: int) -> int:
        return 0x80 if k == 60 else (0x06, 0x07, 0x0F)[min(k, 2)]

    _, frames, _ = run(cfg, channel, sim_factory, ["drive_fault@0.0195:code=0x2310,"
                                                      "duration_s=0.02"], 80, cw=cw)
    emcy = [bytes(m.data) for f in frames for m in f if m.arbitration_id == 0x81]
    assert emcy[0][:3] == bytes([0x10, 0x23, 0x01])  # code 0x2310, error register bit 0
    sw = [struct.unpack("<HiH", m.data)[0] for f in frames for m in f if m.arbitration_id == DRV]
    assert sw[15] & 0x4F != 0x08 and sw[25] & 0x4F == 0x08  # FAULT after the injection
    assert sw[70] & 0x4F == 0x40  # fault reset at cycle 60, once the cause was gone
    assert emcy[-1][:2] == b"\x00\x00"  # EMCY "error reset"


def test_drive_fault_reset_refused_while_the_cause_persists(cfg, channel, sim_factory):
    def cw(k: int) -> int:
        return 0x80 if k == 40 else 0x00

    sim, _, _ = run(cfg, channel, sim_factory, ["drive_fault@0.0195:duration_s=1.0"], 60, cw=cw)
    assert sim.drive.power == "FAULT"
    assert sim.drive.get(0x603F) == 0x2310


def test_drive_silent(cfg, channel, sim_factory):
    sim, frames, _ = run(cfg, channel, sim_factory, ["drive_silent@0.0195:duration_s=0.02"], 60)
    sim.drive.set_silent(False)
    assert all(DRV not in ids(f) for f in frames[20:40])
    assert all(DRV in ids(f) for f in frames[:20] + frames[41:])
    assert all(ENC in ids(f) for f in frames)


def test_bus_silence(cfg, channel, sim_factory):
    _, frames, _ = run(cfg, channel, sim_factory, ["bus_silence@0.0195:duration_s=0.01"], 40)
    assert all(f == [] for f in frames[20:30])
    assert all(DRV in ids(f) and ENC in ids(f) for f in frames[:20] + frames[31:])


def test_platform_beyond_design_bounds_changes_the_readings(cfg, channel, sim_factory):
    _, _, s_ref = run(cfg, channel, sim_factory, [], 300)
    _, frames, s = run(cfg, channel, sim_factory, ["platform_scale@0.0:scale=50"], 300)
    assert frames[0] and not np.allclose(s[-1, :3], s_ref[-1, :3])


def test_parameter_change_changes_the_readings(cfg, channel, sim_factory):
    _, ref, _ = run(cfg, channel, sim_factory, [], 300)
    _, frames, _ = run(cfg, channel, sim_factory,
                       ["parameter@0.0995:name=stick_half_length_m,value=0.4"], 300)
    a = [enc_counts(f) for f in frames]
    b = [enc_counts(f) for f in ref]
    assert a[:100] == b[:100] and a[299] != b[299]
