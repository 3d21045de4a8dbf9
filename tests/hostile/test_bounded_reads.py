"""Every path a config or a command names is read through `rtctl/files.py`: a regular
file only, within a size cap, opened without ever waiting on a FIFO. /dev/zero (through a
symlink), a FIFO and an oversize file each give one line naming the key and the path, and
exit 3, well within the subprocess's timeout."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rtctl.config import (
    MAX_CONFIG_BYTES,
    MAX_EDS_BYTES,
    MAX_PLATFORM_PROFILE_BYTES,
    MAX_ZENOH_CONFIG_BYTES,
)
from rtctl.errors import ExitStatus
from rtctl.telemetry.recorder import MAX_RECORDING_BYTES

from ..conftest import ROOT

TIMEOUT_S = 30  # a Python start and the imports on a loaded 2-core host; a hang is forever


def rtctl(*args: str, cwd: Path) -> tuple[subprocess.CompletedProcess, float]:
    start = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "rtctl", *args], capture_output=True, text=True,
                       cwd=cwd, timeout=TIMEOUT_S, stdin=subprocess.DEVNULL,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    return r, time.monotonic() - start


def make(path: Path, kind: str, limit: int) -> str:
    """`path` as /dev/zero (a symlink to it), a FIFO, or a sparse file one byte over
    `limit`; what the refusal says of it."""
    if kind == "dev-zero":
        path.symlink_to("/dev/zero")
        return "not a regular file: a character device"
    if kind == "fifo":
        os.mkfifo(path)
        return "not a regular file: a FIFO"
    with open(path, "wb") as f:
        f.truncate(limit + 1)
    return f"{limit + 1} bytes, over the limit of {limit} bytes for"


KINDS = ["dev-zero", "fifo", "oversize"]
# (what the refusal starts with, the file's name, the config's line naming it, the cap)
KEYS = {
    "drive-eds": ("[drive] eds = 'drive.eds': cannot use PATH as an EDS/DCF", "drive.eds",
                  '[drive]\neds = "drive.eds"', MAX_EDS_BYTES),
    "encoder-eds": ("[encoder] eds = 'enc.dcf': cannot use PATH as an EDS/DCF", "enc.dcf",
                    '[encoder]\neds = "enc.dcf"', MAX_EDS_BYTES),
    "zenoh-config": ("[telemetry] zenoh_config = 'z.json5': cannot use PATH as a Zenoh config "
                     "(JSON5)", "z.json5", '[telemetry]\nzenoh_config = "z.json5"',
                     MAX_ZENOH_CONFIG_BYTES),
    "platform-profile": ("[sim] platform_profile = 'PATH': cannot use PATH as a platform "
                         "profile (CSV)", "motion.csv", '[sim]\nplatform_profile = "PATH"',
                         MAX_PLATFORM_PROFILE_BYTES),
}


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("key", sorted(KEYS))
def test_a_file_a_config_names_is_bounded(tmp_path, key, kind):
    """Reproduces issue 27: `[drive] eds` naming a symlink to /dev/zero grew to GBs while
    the config loaded, and a FIFO blocked it for ever; the Zenoh config and the platform
    profile were read as blindly later (by the telemetry process, by the simulator). Now
    the config is refused as it loads, naming the key and the path."""
    says_key, name, line, limit = KEYS[key]
    target = tmp_path / name
    says = make(target, kind, limit)
    line, says_key = line.replace("PATH", str(target)), says_key.replace("PATH", str(target))
    config = tmp_path / "rig.toml"
    config.write_text(f'[rig]\nname = "sim"\n{line}\n')
    r, took = rtctl("commission", "show", "--config", str(config), "--state-dir",
                    str(tmp_path / "state"), cwd=tmp_path)
    assert r.returncode == ExitStatus.BAD_INPUT, (r.returncode, r.stdout, r.stderr)
    assert f"{says_key}: {says}" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.splitlines()) == 1, r.stderr
    assert took < TIMEOUT_S


@pytest.mark.parametrize("kind", KINDS)
def test_the_config_file_itself_is_bounded(tmp_path, kind):
    """Reproduces issue 27: `--config` naming /dev/zero or a FIFO was read with
    Path.read_text(): without end, or blocked for ever."""
    config = tmp_path / "rig.toml"
    says = make(config, kind, MAX_CONFIG_BYTES)
    r, _ = rtctl("commission", "show", "--config", str(config), "--state-dir",
                 str(tmp_path / "state"), cwd=tmp_path)
    assert r.returncode == ExitStatus.BAD_INPUT, (r.returncode, r.stdout, r.stderr)
    assert f"rtctl: {config}: {says}" in r.stderr, r.stderr


@pytest.mark.parametrize("command", [["record", "info"], ["plot"]])
def test_a_recording_over_its_cap_is_refused_before_it_is_read(tmp_path, command):
    """A sparse file one byte over the recordings' cap: refused by its size from fstat,
    before a byte is read (the FIFO and /dev/zero: test_recording_inputs.py)."""
    path = tmp_path / "huge.mcap"
    says = make(path, "oversize", MAX_RECORDING_BYTES)
    r, _ = rtctl(*command, str(path), cwd=tmp_path)
    assert r.returncode == ExitStatus.BAD_INPUT, (r.returncode, r.stdout, r.stderr)
    assert f"rtctl: {path}: {says} a recording" in r.stderr, r.stderr


@pytest.mark.parametrize("kind", KINDS)
def test_a_fault_scenario_is_bounded(tmp_path, kind):
    """`rtctl sim --scenario` read the file blindly: a FIFO blocked the simulator before it
    joined the bus. Now it is one line naming the scenario, exit 3."""
    scenario = tmp_path / "faults.toml"
    says = make(scenario, kind, MAX_CONFIG_BYTES)
    r, took = rtctl("sim", "--interface", "rtctl_local", "--channel", f"bounded-{os.getpid()}",
                    "--scenario", str(scenario), cwd=tmp_path)
    assert r.returncode == ExitStatus.BAD_INPUT, r.stderr
    assert f"{scenario}: scenario: {says}" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and took < TIMEOUT_S
