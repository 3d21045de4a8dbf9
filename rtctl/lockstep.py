"""Lockstep's clock: the plant time of each SYNC, and the master's timing faults on it.

On the clock, the loop and a simulator in the same process read one wall clock. In
lockstep there is none: each SYNC is one period after the last, unless the master's timing
says otherwise. A `LockstepSchedule` shared by the loop that sends the SYNCs and the
simulator that answers them (`Simulator(schedule=...)`) replays exactly what a master on a
busy host does:
- `MasterStall`: its process is held off the CPU and k SYNC periods pass unsent; the plant
  runs on meanwhile with the drive's last torque held, and the devices' timers run;
- `LateCycle`: a cycle wakes late and its SYNC goes out a fraction of a period late (the
  sample is taken later; the next SYNC is on schedule again).
Lost and late replies are the devices' part: the simulator's `drop` and `delay` faults.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass


@dataclass(frozen=True)
class MasterStall:
    """From the SYNC due at `at_s` (plant s), `periods` SYNC periods pass unsent."""

    at_s: float
    periods: int

    def __post_init__(self) -> None:
        if self.periods < 1:
            raise ValueError(f"a master stall misses at least 1 period, not {self.periods}")


@dataclass(frozen=True)
class LateCycle:
    """The SYNC due at `at_s` (plant s) goes out `fraction` of a period late (0 < f < 1)."""

    at_s: float
    fraction: float

    def __post_init__(self) -> None:
        if not 0.0 < self.fraction < 1.0:
            raise ValueError(f"a late cycle is late by a fraction of a period in (0, 1), not "
                             f"{self.fraction}")


TimingFault = MasterStall | LateCycle


class LockstepSchedule:
    """Each lockstep SYNC's plant time, in periods: cycle k's is k plus the periods lost to
    stalls before it, plus its own lateness. `begin_cycle` is the loop's, `sync_periods`
    what the simulator reads when the SYNC comes."""

    def __init__(self, period_s: float, faults: Iterable[TimingFault] = ()) -> None:
        self.period_s = period_s
        self._faults = sorted(faults, key=lambda f: f.at_s)
        self._lost = 0  # whole periods lost to the master's stalls so far
        self.sync_periods = 0.0  # the newest SYNC's plant time / period

    def begin_cycle(self, k: int) -> int:
        """Cycle k's SYNC: its plant time into `sync_periods`; the periods missed before it."""
        missed, late = 0, 0.0
        faults = self._faults
        # Half a period of slack: a fault at t is due at the SYNC nearest t.
        while faults and faults[0].at_s <= (k + self._lost + missed + 0.5) * self.period_s:
            fault = faults.pop(0)
            if isinstance(fault, MasterStall):
                missed += fault.periods
            else:
                late = fault.fraction
        self._lost += missed
        self.sync_periods = k + self._lost + late
        return missed

    def sync_s(self) -> float:
        """The newest SYNC's plant time, s."""
        return self.sync_periods * self.period_s

    def cycle_s(self, k: int) -> float:
        """Plant time, s, at the start of cycle k on schedule (the stalls so far counted)."""
        return (k + self._lost) * self.period_s
