"""A non-editable install ships what it runs (issue 28): the wheel, in a fresh venv, away
from the checkout, runs `rtctl demo` on the configs it carries as package data."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from ..conftest import ROOT

pytestmark = pytest.mark.slow


def test_the_wheel_in_a_fresh_venv_runs_the_demo_outside_the_checkout(tmp_path):
    wheels = tmp_path / "wheels"
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w",
                        str(wheels), "."], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    (wheel,) = wheels.glob("rtctl-*.whl")
    venv = tmp_path / "venv"
    # The machine's site-packages give the dependencies, and may hold an rtctl already (an
    # editable one): --ignore-installed puts the wheel's in the venv all the same.
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)],
                   check=True, timeout=120)
    r = subprocess.run([str(venv / "bin/python"), "-m", "pip", "install", "--quiet", "--no-deps",
                        "--ignore-installed", str(wheel)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    away = tmp_path / "elsewhere"
    away.mkdir()
    # Without PYTHONPATH, a checkout on it would stand in for the install.
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    where = subprocess.run([str(venv / "bin/python"), "-c", "import rtctl; print(rtctl.__file__)"],
                           cwd=away, env=env, capture_output=True, text=True, timeout=60)
    assert where.stdout.startswith(str(venv)), where.stdout + where.stderr
    r = subprocess.run([str(venv / "bin/rtctl"), "demo", "--quiet", "--seconds", "5"], cwd=away,
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "BALANCED" in r.stdout
