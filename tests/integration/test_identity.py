"""Start-up refuses a device that is not the one the config describes: its identity
(0x1018), naming both, and a drive whose position scaling (0x608F, 0x6091, 0x6092) is not
the config's, saying what each object holds."""

from __future__ import annotations

import can

from rtctl.runtime.daemon import Daemon
from rtctl.sim.simulator import Simulator
from rtctl_drivers.device import DeviceError

from ..conftest import PAPER_GAINS
from .rig import sim_config


def start(channel, tmp_path, drive_od=(), **tables) -> str:
    """The daemon's start against the simulated rig, whose drive holds `drive_od`
    ((index, sub, value), as its factory settings); what it refused, or "" if it ran."""
    cfg = sim_config(channel, **tables)
    sim = Simulator(cfg, can.Bus(interface="rtctl_local", channel=channel), lockstep=True)
    for index, sub, value in drive_od:
        sim.drive.od_node.object_dictionary[index][sub].default = value
    sim.start()
    daemon = Daemon(cfg, config_path=None, gains_file=PAPER_GAINS, lockstep=True,
                    state_dir=tmp_path / "state", control_socket=tmp_path / "c.sock",
                    realtime=False)
    try:
        daemon.start()
        return ""
    except DeviceError as exc:
        return str(exc)
    finally:
        daemon.close()
        sim.stop()


def test_the_simulated_rig_has_the_identity_the_shipped_config_expects(channel, tmp_path):
    assert start(channel, tmp_path) == ""


def test_a_drive_of_another_vendor_is_refused_naming_both_identities(channel, tmp_path):
    said = start(channel, tmp_path, drive={"vendor_id": 0x000000AB})
    assert said.startswith("drive (node 1) 0x1018:00 identity: the device says vendor id "
                           "0x00000000, product code 0x00000402, revision 0x00010000;"), said
    assert ("[drive] vendor_id, product_code, revision expect vendor id 0x000000AB, product "
            "code 0x00000402, revision 0x00010000") in said


def test_an_encoder_of_another_product_is_refused_and_any_revision_can_be_allowed(
        channel, tmp_path):
    said = start(channel, tmp_path, encoder={"product_code": 0x407, "revision": -1})
    assert "stick encoder (node 2) 0x1018:00 identity" in said
    assert "expect vendor id 0x00000000, product code 0x00000407: is this" in said  # no revision
    assert start(channel + "-b", tmp_path, encoder={"revision": -1}) == ""


def test_a_missing_eds_is_one_clear_error(channel, tmp_path):
    said = start(channel, tmp_path, drive={"eds": str(tmp_path / "none.eds")})
    assert said.startswith(f"drive (node 1): cannot use its EDS/DCF {tmp_path}/none.eds: "), said


def test_a_drive_whose_feed_constant_is_not_the_configs_is_refused_saying_what_it_holds(
        channel, tmp_path):
    said = start(channel, tmp_path, drive_od=[(0x6092, 1, 5000)])
    assert said.startswith("drive (node 1) position scaling: the drive holds 0x608F position "
                           "encoder resolution 10000/1 increments per motor revolution; 0x6091 "
                           "gear ratio 1/1 motor revolutions per shaft revolution; 0x6092 feed "
                           "constant 5000/1 position units per shaft revolution."), said
    assert "[sensors] cart_counts_per_rev = 10000 means 0x6064 counts encoder increments" in said


def test_an_equivalent_factor_group_is_taken(channel, tmp_path):
    assert start(channel, tmp_path, drive_od=[(0x6092, 1, 20000), (0x6092, 2, 2),
                                              (0x6091, 1, 3), (0x6091, 2, 3),
                                              (0x608F, 1, 20000), (0x608F, 2, 2)]) == ""
