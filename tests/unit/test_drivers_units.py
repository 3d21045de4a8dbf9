"""Counts ↔ SI units, and the CiA 402 controlword sequencing the supervisor relies on."""

from __future__ import annotations

import math

import pytest

from drivers import cia402
from rtctl.config import PlantParams, SensorParams, driver_units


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


def test_enable_sequence_and_reactions():
    seq = [cia402.controlword_toward(sw, cia402.ENABLED) for sw in (0x0250, 0x0231, 0x0233,
                                                                      0x1237)]
    assert seq == [0x06, 0x07, 0x0F, 0x0F]
    assert cia402.controlword_toward(0x1237, cia402.QUICK_STOP) == 0x02
    assert cia402.controlword_toward(0x1237, cia402.DISABLE_NOW) == 0x00
    assert cia402.controlword_toward(0x0218, cia402.FAULT_RESET) == 0x80
    assert cia402.controlword_toward(0x1237, cia402.DISABLED) == 0x06
