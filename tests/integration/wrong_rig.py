"""configs/sim-wrong.toml: a simulated rig wrong the way a real one is (the stick encoder
counting the other way, both zeros off, Coulomb friction of 0.05 N*m, a drive whose 0x6064
counts its own feed constant), and `rtctl commission` run on it."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import pytest

from rtctl.apps.cli import main
from rtctl.config import load_config

from ..conftest import ROOT

WRONG_CONFIG = ROOT / "configs" / "sim-wrong.toml"
WRONG = {k: getattr(load_config(WRONG_CONFIG).sim, k) for k in (
    "stick_sign_flipped", "stick_zero_offset_counts", "cart_zero_offset_m",
    "coulomb_friction_Nm", "feed_constant_counts_per_rev")}


def commission_the_wrong_rig(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """`rtctl commission` run on the wrong rig: its state dir and what it printed."""
    state = tmp_path_factory.mktemp("commission") / "state"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        status = main(["commission", "--config", str(WRONG_CONFIG), "--state-dir", str(state),
                       "--embedded-sim"])
    print(out.getvalue())
    assert status == 0, out.getvalue()
    return state, out.getvalue()
