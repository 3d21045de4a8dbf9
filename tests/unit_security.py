"""The units' exposure as `systemd-analyze security --offline` scores it (0 safest, 10 the
least), and the most each unit may have."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

MOST = {"rtctl.service": 3.0, "rtctl-router.service": 4.0, "rtctl-sim.service": 4.0}


def exposure(unit: Path) -> float:
    r = subprocess.run(["systemd-analyze", "security", "--offline=yes", str(unit)],
                       capture_output=True, text=True, timeout=60)
    level = re.search(r"Overall exposure level for \S+: (\d+\.\d)", r.stdout)
    assert level, f"systemd-analyze security {unit}: {r.returncode}\n{r.stdout}\n{r.stderr}"
    return float(level[1])


def too_exposed(units: Path) -> dict[str, float]:
    """The units of directory `units` scored above their MOST, with their scores."""
    scores = {name: exposure(units / name) for name in MOST}
    return {name: s for name, s in scores.items() if s > MOST[name]}
