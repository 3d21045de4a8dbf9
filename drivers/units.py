"""Counts ↔ SI units for the rig's two encoders and the drive's torque, in one place.

The constants are the caller's (rtctl builds them from `[sensors]` and `[plant]` of
rig.toml). The cart position is the drive's 0x6064 (ballscrew counts); the stick angle is
the CiA 406 encoder's 0x6004.
"""

from __future__ import annotations

from dataclasses import dataclass

I16_MAX = 32767


@dataclass(frozen=True)
class Units:
    """The conversions' constants, built by the caller from its config: m and rad per
    count, ±1 signs, zero offsets in counts, the drive's rated torque 0x6076 in N*m."""

    cart_m_per_count: float
    cart_sign: int
    cart_zero_counts: int
    stick_rad_per_count: float
    stick_sign: int
    stick_zero_counts: int
    rated_torque_Nm: float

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
