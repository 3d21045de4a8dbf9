"""Counts ↔ SI units for the rig's two encoders and the drive's torque, in one place.

Zero offsets and signs come from `[sensors]` in rig.toml. The cart position is the
drive's 0x6064 (ballscrew counts); the stick angle is the CiA 406 encoder's 0x6004.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rtctl.config import PlantParams, SensorParams

I16_MAX = 32767


@dataclass(frozen=True)
class Units:
    cart_m_per_count: float
    cart_sign: int
    cart_zero_counts: int
    stick_rad_per_count: float
    stick_sign: int
    stick_zero_counts: int
    rated_torque_Nm: float

    @classmethod
    def from_config(cls, sensors: SensorParams, plant: PlantParams) -> Units:
        return cls(
            cart_m_per_count=plant.ballscrew_pitch_m_per_rev / sensors.cart_counts_per_rev,
            cart_sign=sensors.cart_sign,
            cart_zero_counts=sensors.cart_zero_counts,
            stick_rad_per_count=2 * math.pi / sensors.stick_counts_per_rev,
            stick_sign=sensors.stick_sign,
            stick_zero_counts=sensors.stick_zero_counts,
            rated_torque_Nm=sensors.rated_torque_mNm / 1000.0,
        )

    def cart_m(self, counts: int) -> float:
        """0x6064 (i32) → x_c in m."""
        return self.cart_sign * (counts - self.cart_zero_counts) * self.cart_m_per_count

    def stick_rad(self, counts: int) -> float:
        """0x6004 (u32, wraps) → θ in rad, taken as the nearest angle to upright."""
        c = (counts - self.stick_zero_counts) & 0xFFFFFFFF
        if c >= 1 << 31:
            c -= 1 << 32
        return self.stick_sign * c * self.stick_rad_per_count

    def torque_per_mille(self, tau_Nm: float) -> int:
        """τ in N·m → 0x6071 (i16, per mille of the rated torque 0x6076), saturating."""
        pm = round(tau_Nm * 1000.0 / self.rated_torque_Nm)
        return I16_MAX if pm > I16_MAX else -I16_MAX if pm < -I16_MAX else pm

    def torque_Nm(self, per_mille: int) -> float:
        return per_mille * self.rated_torque_Nm / 1000.0
