"""Counts ↔ SI units, and the CiA 402 controlword sequencing the supervisor relies on."""

from __future__ import annotations

import math

import pytest

from rtctl.config import PlantParams, SensorParams
from rtctl.driver_setup import driver_units
from rtctl_drivers import cia402


def test_units_round_trip_with_sign_and_zero():
    u = driver_units(SensorParams(cart_sign=-1, cart_zero_counts=100, stick_sign=-1,
                                  stick_zero_counts=5), PlantParams())
    assert u.cart_m(100 - 5000) == pytest.approx(0.01)  # 5000 counts = half a turn = 1 cm
    assert u.stick_rad(5 + 2500) == pytest.approx(-math.pi / 2)
    assert u.stick_rad((5 - 10) & 0xFFFFFFFF) == pytest.approx(10 * 2 * math.pi / 10000)
    assert u.torque_per_mille(1.0) == 500 and u.torque_Nm(500) == 1.0
    assert u.torque_per_mille(1e6) == 32767 and u.torque_per_mille(-1e6) == -32767


@pytest.mark.parametrize(("sw", "state"), [
    (0x0250, "SWITCH ON DISABLED"), (0x0231, "READY TO SWITCH ON"), (0x0233, "SWITCHED ON"),
    (0x1237, "OPERATION ENABLED"), (0x0217, "QUICK STOP ACTIVE"), (0x0218, "FAULT"),
    (0x021F, "FAULT REACTION ACTIVE"), (0x0000, "NOT READY TO SWITCH ON"),
])
def test_power_state_from_statusword(sw, state):
    assert cia402.power_state(sw) == state


@pytest.mark.parametrize("state", list(cia402.STATUS_BITS))
def test_the_master_reads_each_state_the_simulated_drive_sends(state):
    # One table: what the drive sends (its bits 0-6, plus remote, internal limit and target
    # followed as the simulator adds them) reads back as that state.
    for extra in (0x0000, 0x0200, 0x1A00):
        assert cia402.power_state(cia402.STATUS_BITS[state] | extra) == state


def test_the_drive_reads_each_controlword_the_master_sends():
    toward = {cia402.DISABLED: "shutdown", cia402.QUICK_STOP: "quick stop",
              cia402.DISABLE_NOW: "disable voltage"}
    for target, command in toward.items():
        assert cia402.command_of(cia402.controlword_toward(0x1237, target)) == command
    enable = [cia402.command_of(cia402.controlword_toward(cia402.STATUS_BITS[s], cia402.ENABLED))
              for s in (cia402.PowerState.SWITCH_ON_DISABLED, cia402.PowerState.READY,
                        cia402.PowerState.SWITCHED_ON)]
    assert enable == ["shutdown", "switch on", "enable operation"]
    assert cia402.command_of(cia402.controlword_toward(0x0218, cia402.FAULT_RESET)) == \
        "fault reset"


def test_enable_sequence_and_reactions():
    seq = [cia402.controlword_toward(sw, cia402.ENABLED) for sw in (0x0250, 0x0231, 0x0233,
                                                                      0x1237)]
    assert seq == [0x06, 0x07, 0x0F, 0x0F]
    assert cia402.controlword_toward(0x1237, cia402.QUICK_STOP) == 0x02
    assert cia402.controlword_toward(0x1237, cia402.DISABLE_NOW) == 0x00
    assert cia402.controlword_toward(0x0218, cia402.FAULT_RESET) == 0x80
    assert cia402.controlword_toward(0x1237, cia402.DISABLED) == 0x06
