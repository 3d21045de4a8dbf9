"""How rtctl starts its child processes (the telemetry process, an install's verifier):
below runtime and telemetry alike, so neither imports the other for it."""

from __future__ import annotations

import shutil


def ordinary(argv: list[str]) -> list[str]:
    """argv to run SCHED_OTHER: a child started from a SCHED_FIFO thread inherits FIFO."""
    return ["chrt", "--other", "0", *argv] if shutil.which("chrt") else argv
