"""The HIL suite runs only where SocketCAN vcan0 exists (tools/vcan-vm makes one), and
says where it ran: kernel, how the VM ran, the slowdown."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from .hilrig import SLOWDOWN

VCAN = Path("/sys/class/net/vcan0")


def where() -> str:
    return (f"kernel {os.uname().release}, {os.environ.get('RTCTL_HIL_ACCEL', 'host')}, "
            f"slowdown {SLOWDOWN:g} (wall s per plant s)")


def pytest_report_header(config: pytest.Config) -> str | None:
    if config.getoption("markexpr").strip() != "hil":
        return None  # the default run deselects this suite
    vcan = "present" if VCAN.exists() else "ABSENT"
    return f"rtctl HIL: vcan0 {vcan}; {where()}"


@pytest.fixture(scope="session", autouse=True)  # before the module-scoped rigs start
def vcan_here() -> None:
    """Only where vcan0 and candump exist; under CI (which asked for this suite) their
    absence is a failure, not a skip."""
    missing = [what for what, ok in (("vcan0", VCAN.exists()),
                                     ("candump (can-utils)", shutil.which("candump")))
               if not ok]
    if missing:
        why = "no " + " and no ".join(missing) + " here: run it through tools/vcan-vm"
        if os.environ.get("CI"):
            pytest.fail(why)
        pytest.skip(why)


def pytest_terminal_summary(terminalreporter, exitstatus: int, config: pytest.Config) -> None:
    def hil(key: str) -> int:
        return sum(1 for r in terminalreporter.stats.get(key, [])
                   if getattr(r, "nodeid", "").startswith("tests/hil/") and r.when != "teardown")

    passed, failed, errors, skipped = (hil(k) for k in ("passed", "failed", "error", "skipped"))
    if passed or failed or errors or skipped:
        terminalreporter.write_line(
            f"rtctl HIL: {passed + failed} test(s) ran ({passed} passed, {failed} failed), "
            f"{errors} error(s), {skipped} skipped; {where()}")
