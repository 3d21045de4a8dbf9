"""Drives as CANopen users describe them. One whose PDO maps cannot be written (its EDS
says read-only, as many drives ship) is used with its own maps: any order of the objects
the loop needs balances the paper's scenario, the drive's maps untouched; maps that lack
one are refused at start-up, naming it, before the drive is enabled. A DCF's
ParameterValues are written at start-up, under rtctl's own settings."""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import logging
import random

import can
import canopen
import pytest

from rtctl.apps.demo import DEMO_GAINS, balance
from rtctl.config import load_config
from rtctl.driver_setup import device_eds, drive_setup
from rtctl.sim.simulator import Simulator
from rtctl_drivers.cia402 import Cia402Drive, DeviceError

from .fixed_drive import fixed_drive_config

pytestmark = pytest.mark.slow
TPDO_OBJECTS = (0x60410010, 0x60640020, 0x60770010)  # statusword, position, torque actual
RPDO_OBJECTS = (0x60400010, 0x60710010)  # controlword, target torque
# Every fixed map of those objects: the orders of each PDO's entries.
MAPS = [(list(t), list(r)) for t in itertools.permutations(TPDO_OBJECTS)
        for r in itertools.permutations(RPDO_OBJECTS)]
# The default suite: the order furthest from the project's, and three drawn (seeded).
DRAWN = [MAPS[-1], *random.Random(28).sample(MAPS[1:-1], 3)]


@pytest.mark.parametrize(("tpdo", "rpdo"), DRAWN, ids=lambda m: "-".join(
    f"{e >> 16:04x}" for e in m))
def test_a_drive_with_fixed_maps_in_another_order_balances_on_them(tmp_path, monkeypatch,
                                                                    caplog, tpdo, rpdo):
    config = fixed_drive_config(tmp_path, tpdo, rpdo)
    monkeypatch.chdir(tmp_path)
    with caplog.at_level(logging.INFO, logger="rtctl"):
        summary = balance(5.0, DEMO_GAINS, config=config, record=False, silent=True)
    used = [r.getMessage() for r in caplog.records if r.getMessage().startswith("drive PDOs")]
    assert used == [f"drive PDOs: the drive's own (its maps are fixed), used as they are: "
                    f"TPDO1 [{' '.join(f'0x{e >> 16:04X}' for e in tpdo)}], "
                    f"RPDO1 [{' '.join(f'0x{e >> 16:04X}' for e in rpdo)}]"], used
    assert summary.balanced, summary.lines(0.0)
    assert summary.max_abs_xc_m < 0.13 and not summary.faults


@contextlib.contextmanager
def simulated_rig(cfg):
    """`cfg`'s simulated rig on a fresh host-local channel, and a master's canopen network on
    it: (cfg on that channel, simulator, network)."""
    channel = f"rtctl-drive-description-{id(cfg)}"
    cfg = dataclasses.replace(cfg, bus=dataclasses.replace(cfg.bus, interface="rtctl_local",
                                                           channel=channel))
    sim = Simulator(cfg, can.Bus(interface="rtctl_local", channel=channel), lockstep=True).start()
    net = canopen.Network(can.Bus(interface="rtctl_local", channel=channel))
    net.connect()
    try:
        yield cfg, sim, net
    finally:
        net.disconnect()
        sim.stop()


@pytest.mark.parametrize(("tpdo", "rpdo", "named"), [
    ([0x60410010, 0x60640020, 0x60610008], list(RPDO_OBJECTS), "lacks 0x6077 torque actual"),
    ([0x60640020, 0x60770010], list(RPDO_OBJECTS), "lacks 0x6041 statusword"),
    (list(TPDO_OBJECTS), [0x60400010, 0x60600008], "maps 0x6040:00 (16 bits), 0x6060:00"),
    (list(TPDO_OBJECTS), [0x60710010], "the loop writes exactly 0x6040 controlword"),
], ids=["no torque actual", "no statusword", "a mode byte to fill", "no controlword"])
def test_fixed_maps_without_what_the_loop_needs_are_refused_naming_it(tmp_path, tpdo, rpdo,
                                                                      named):
    cfg = load_config(fixed_drive_config(tmp_path, tpdo, rpdo))
    with simulated_rig(cfg) as (cfg, sim, net):
        drive = Cia402Drive(net, cfg.bus.drive_node_id, eds=device_eds(cfg, cfg.drive, ""))
        with pytest.raises(DeviceError) as exc:
            drive.configure(drive_setup(cfg))
        assert named in str(exc.value) and "fixed by the drive" in str(exc.value)
        assert sim.drive.mapped(0x1A00) == [(e >> 16, (e >> 8) & 0xFF) for e in tpdo]
        assert sim.drive.power.name == "SWITCH_ON_DISABLED"  # never enabled


def test_a_dcf_s_parameter_values_are_written_at_start_up_and_rtctl_s_own_settings_win(
        tmp_path):
    """The master reads a DCF (the drive's EDS with ParameterValues, as a vendor tool or a
    lab writes it); the simulated drive is the plain EDS's, so what it holds afterwards was
    written by the master."""
    from rtctl.sim.service import SIM_CONFIG
    from rtctl_drivers.device import EDS_DIR

    text = (EDS_DIR / "cia402_drive.eds").read_text()
    for section, value in (("6092sub1", 8192), ("1017", 250)):  # feed constant; heartbeat
        text = text.replace(f"[{section}]\n", f"[{section}]\nParameterValue={value}\n", 1)
    dcf = tmp_path / "drive.dcf"
    dcf.write_text(text)
    with simulated_rig(load_config(SIM_CONFIG)) as (cfg, sim, net):
        before = sim.drive.get(0x6092, 1)
        drive = Cia402Drive(net, cfg.bus.drive_node_id, eds=str(dcf))
        drive.configure(drive_setup(cfg))
        assert sorted(drive.dcf) == [(0x1017, 0, 250), (0x6092, 1, 8192)]
        assert before != 8192 and sim.drive.get(0x6092, 1) == 8192
        assert sim.drive.get(0x1017) == cfg.bus.heartbeat_ms != 250  # rtctl's contract
        assert "0x6092 feed constant 8192/1" in drive.scaling().describe()
