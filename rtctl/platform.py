"""The platform's motion: the profile a rig runs, as positions (the 3D scene) and as
accelerations (the simulated plant's disturbance).

One profile serves both, so the platform Foxglove draws moves as the simulated plant is
shaken. Time is plant time from the start of the run; nothing here reads a clock.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rtctl.config import MAX_PLATFORM_PROFILE_BYTES, ConfigError, PlatformMotion
from rtctl.files import read_bounded


class PlatformProfile:
    """Platform translation x_p(t), z_p(t) and its accelerations (m, m/s²)."""

    def accel(self, t_s: float) -> tuple[float, float]:
        raise NotImplementedError

    def position(self, t_s: float) -> tuple[float, float]:
        raise NotImplementedError


@dataclass
class Sinusoid(PlatformProfile):
    """The paper's motion: x_p = a sin(2πt/T), z_p = z0 + a sin(2πt/T), the motion (not
    the offset z0) times `scale`."""

    motion: PlatformMotion
    scale: float = 1.0

    def accel(self, t_s: float) -> tuple[float, float]:
        m = self.motion
        wx, wz = 2 * math.pi / m.x_period_s, 2 * math.pi / m.z_period_s
        return (-self.scale * m.x_amplitude_m * wx * wx * math.sin(wx * t_s),
                -self.scale * m.z_amplitude_m * wz * wz * math.sin(wz * t_s))

    def position(self, t_s: float) -> tuple[float, float]:
        m = self.motion
        return (self.scale * m.x_amplitude_m * math.sin(2 * math.pi * t_s / m.x_period_s),
                m.z_offset_m + self.scale * m.z_amplitude_m
                * math.sin(2 * math.pi * t_s / m.z_period_s))


class CsvProfile(PlatformProfile):
    """Any recorded motion: rows of t_s, x_p_m, z_p_m, differentiated twice; `scale`
    scales the motion about the first row's pose."""

    def __init__(self, path: str | Path, scale: float = 1.0) -> None:
        raw = read_bounded(path, MAX_PLATFORM_PROFILE_BYTES, "a platform profile",
                           lambda why: ConfigError(f"{path}: platform profile: {why}"))
        try:
            rows = [r for r in csv.reader(io.StringIO(raw.decode(), newline=""))
                    if r and not r[0].lstrip().startswith("#")]
            if rows and not _is_float(rows[0][0]):
                rows = rows[1:]  # header
            data = np.array([[float(v) for v in r[:3]] for r in rows])
        except (ValueError, IndexError) as exc:  # UnicodeDecodeError among them
            raise ConfigError(f"{path}: platform profile must be CSV rows t_s,x_p_m,z_p_m: "
                              f"{exc}") from None
        if data.ndim != 2 or len(data) < 3 or np.any(np.diff(data[:, 0]) <= 0):
            raise ConfigError(f"{path}: platform profile needs >= 3 rows with increasing t_s")
        self.t = data[:, 0]
        self.x = data[0, 1] + scale * (data[:, 1] - data[0, 1])
        self.z = data[0, 2] + scale * (data[:, 2] - data[0, 2])
        self.xdd = scale * np.gradient(np.gradient(data[:, 1], self.t), self.t)
        self.zdd = scale * np.gradient(np.gradient(data[:, 2], self.t), self.t)

    def accel(self, t_s: float) -> tuple[float, float]:
        return float(np.interp(t_s, self.t, self.xdd)), float(np.interp(t_s, self.t, self.zdd))

    def position(self, t_s: float) -> tuple[float, float]:
        return float(np.interp(t_s, self.t, self.x)), float(np.interp(t_s, self.t, self.z))


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def platform_profile(name: str, motion: PlatformMotion, scale: float) -> PlatformProfile:
    """`[sim] platform_profile`: "sinusoid" ([platform]'s motion) or a CSV file's path."""
    return Sinusoid(motion, scale) if name == "sinusoid" else CsvProfile(name, scale)
