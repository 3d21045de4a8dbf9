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

from rtctl.config import PlantParams, configs_dir
from rtctl.design.identify import Identification
from rtctl.design.plant import force_per_torque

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


# The family's promise for a recovered draw: every interval within ±10 % of its estimate, or
# (a friction next to none) worth less force than 1 % of the paper's deadzone's at the cart,
# at the excitation's cart speed for the viscous one.
WIDEST = 0.1
NEGLIGIBLE_SHARE = 0.01


def too_wide(ident: Identification, cart_speed_mps: float) -> list[str]:
    """The estimates of `ident` wider than the family's promise, each with its width;
    `cart_speed_mps`: the excitation's (what a viscous friction's interval is worth at)."""
    paper = PlantParams()
    negligible_N = NEGLIGIBLE_SHARE * paper.deadzone_Nm * force_per_torque(paper)
    out = []
    for name, e in ident.estimates.items():
        half = (e.high - e.low) / 2
        if e.held or half <= WIDEST * abs(e.value):
            continue
        force_N = {"coulomb_friction_N": half,
                   "viscous_friction_N_per_mps": half * cart_speed_mps}.get(name)
        if force_N is None or force_N > negligible_N:
            out.append(f"{name} +/-{half:.3g} {e.unit} ({half / abs(e.value):.0%})"
                       if e.value else f"{name} +/-{half:.3g} {e.unit}")
    return out
