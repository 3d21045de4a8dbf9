"""The HIL suite runs only where SocketCAN vcan0 exists (tools/vcan-vm makes one), and
says where it ran: kernel, how the VM ran, the slowdown."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from .hilrig import SLOWDOWN


def where() -> str:
    return (f"kernel {os.uname().release}, {os.environ.get('RTCTL_HIL_ACCEL', 'host')}, "
            f"slowdown {SLOWDOWN:g} (wall s per plant s)")


def pytest_report_header(config: pytest.Config) -> str | None:
    if config.getoption("markexpr").strip() != "hil":
        return None  # the default run deselects this suite
    vcan = "present" if Path("/sys/class/net/vcan0").exists() else "ABSENT"
    return f"rtctl HIL: vcan0 {vcan}; {where()}"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    here = Path(__file__).parent
    missing = [what for what, ok in (("vcan0", Path("/sys/class/net/vcan0").exists()),
                                     ("candump (can-utils)", shutil.which("candump")))
               if not ok]
    if not missing:
        return
    if os.environ.get("CI"):  # CI asked for this suite: not running it is a failure
        raise pytest.UsageError("HIL suite: no " + " and no ".join(missing) + " here")
    for item in items:
        if Path(item.fspath).is_relative_to(here):
            item.add_marker(pytest.mark.skip(reason="no " + " and no ".join(missing)
                                             + " here: run it through tools/vcan-vm"))


def pytest_terminal_summary(terminalreporter, exitstatus: int, config: pytest.Config) -> None:
    def hil(key: str) -> int:
        return sum(1 for r in terminalreporter.stats.get(key, [])
                   if getattr(r, "nodeid", "").startswith("tests/hil/") and r.when != "teardown")

    ran, skipped = hil("passed") + hil("failed") + hil("error"), hil("skipped")
    if ran or skipped:
        terminalreporter.write_line(f"rtctl HIL: {ran} test(s) ran, {skipped} skipped; "
                                    f"{where()}")
