"""The service test boots nothing itself: it runs where systemd is PID 1 in a throwaway VM
(`tools/vcan-vm --systemd`), because it installs rtctl system-wide."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


@pytest.fixture(scope="session", autouse=True)
def throwaway_systemd() -> None:
    """Only in tools/vcan-vm --systemd; under CI (which asked for this test) anywhere else
    is a failure, not a skip."""
    why = None
    if os.environ.get("RTCTL_SYSTEMD_VM") != "1":
        why = "it installs rtctl system-wide: run it through tools/vcan-vm --systemd"
    elif not Path("/run/systemd/system").is_dir() or os.geteuid() != 0:
        why = "systemd is not PID 1 here, or this is not root"
    if why:
        if os.environ.get("CI"):
            pytest.fail(why)
        pytest.skip(why)


def pytest_terminal_summary(terminalreporter, exitstatus: int, config: pytest.Config) -> None:
    ran = [r for key in ("passed", "failed") for r in terminalreporter.stats.get(key, [])
           if getattr(r, "nodeid", "").startswith("tests/systemd/") and r.when == "call"]
    if ran:
        terminalreporter.write_line(
            f"rtctl systemd: {len(ran)} test(s) ran with systemd as init, kernel "
            f"{os.uname().release}, "
            f"{os.environ.get('RTCTL_HIL_ACCEL', 'host')}, slowdown "
            f"{os.environ.get('RTCTL_HIL_SLOWDOWN', '1')}")
