"""Waiting out a new daemon's first seconds in a slow guest (the HIL and systemd tests)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any


def _loop_figures(status: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """The status's loop counters; a status without them (the daemon gone, or its answer an
    error) ends the wait with what the status said, not a KeyError."""
    s = status()
    if not s.get("ok") or "loop" not in s:
        raise AssertionError(f"waiting for a steady loop, the daemon's status was not one: {s!r}")
    return s["loop"]


def wait_for_steady_loop(status: Callable[[], dict[str, Any]], window_s: float = 5.0,
                         late_fraction: float = 0.02, first_s: float = 15.0,
                         limit_s: float = 180.0) -> None:
    """Until a window of the loop's cycles is on time and answered: a new process's first
    seconds (page faults, imports over 9p: 10-15 s of mostly late cycles under TCG) are no
    time to arm, and nor is a phase in which the simulator's replies miss the read budget
    (the loop would arm into a stall). No such window in `limit_s`: AssertionError, with the
    windows' figures."""
    end = time.monotonic() + limit_s
    time.sleep(first_s)
    before = _loop_figures(status)
    windows = []
    while time.monotonic() < end:
        time.sleep(window_s)
        now = _loop_figures(status)
        cycles = now["cycles"] - before["cycles"]
        off = sum(now[k] - before[k] for k in ("late", "drive_tpdo_missing",
                                               "encoder_tpdo_missing"))
        if cycles > 0 and off <= late_fraction * cycles:
            return
        windows.append(f"{off}/{cycles}")
        before = now
    raise AssertionError(
        f"the host never gave the loop a steady {window_s:g} s in {limit_s:g} s: late cycles "
        f"and missing replies per window's cycles {', '.join(windows[-8:])} (at most "
        f"{late_fraction:.0%} wanted)")
