"""A family of simulated rigs: `[sim]` tables drawn from the ranges a lab's rigs of this
design span, for testing what must hold on any of them (identification first of all).

A draw is seeded, so a rig that fails is one `--seed` away from being seen again.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from rtctl.config import configs_dir

# What varies from rig to rig, and over what (uniform): the truth against [plant]'s values.
RANGES: dict[str, tuple[float, float]] = {
    "cart_mass_scale": (0.8, 1.25),
    "stick_mass_scale": (0.8, 1.25),
    "stick_half_length_scale": (0.85, 1.15),
    "deadzone_scale": (1.0, 3.0),
    "coulomb_friction_Nm": (0.0, 0.02),  # at the motor
    "viscous_friction_N_per_mps": (0.0, 10.0),
    "encoder_noise_counts": (0.0, 2.0),
}
BASE = configs_dir() / "sim-identify.toml"  # the other tables: a still platform, no commissioning


@dataclass(frozen=True)
class Rig:
    seed: int
    sim: dict[str, float]

    def describe(self) -> str:
        s = self.sim
        return (f"seed {self.seed}: cart x{s['cart_mass_scale']:.3f}, stick "
                f"x{s['stick_mass_scale']:.3f}, half-length x{s['stick_half_length_scale']:.3f},"
                f" deadzone x{s['deadzone_scale']:.2f}, Coulomb "
                f"{s['coulomb_friction_Nm']:.4f} N*m, viscous "
                f"{s['viscous_friction_N_per_mps']:.2f} N/(m/s), noise "
                f"{s['encoder_noise_counts']:.2f} counts")

    def write_config(self, path: Path) -> Path:
        """BASE with this rig's [sim] values in it (its seed drives the encoders' noise)."""
        doc: dict[str, Any] = tomllib.loads(BASE.read_text())
        doc["rig"]["name"] = f"family-{self.seed}"
        doc["sim"].update(self.sim, seed=self.seed)
        telemetry = doc.get("telemetry", {})
        if "zenoh_config" in telemetry:  # relative to BASE, which is elsewhere
            telemetry["zenoh_config"] = str(BASE.parent / telemetry["zenoh_config"])
        path.write_text(f"# {self.describe()}\n" + tomli_w.dumps(doc))
        return path


def draw(seed: int) -> Rig:
    rng = np.random.default_rng(seed)
    return Rig(seed, {name: float(rng.uniform(lo, hi)) for name, (lo, hi) in RANGES.items()})
