"""The simulator's clock in real time: plant seconds from the wall clock, slowed `slowdown`
times, that stand still while neither the simulator nor the master could run.

A simulator cannot compute its plant while the host holds its process off the CPUs (a VM's
stolen time, SIGSTOP, another thread keeping the GIL). Catching up afterwards would be a
jump no plant makes: the held torque integrated over the whole stall at once, an
open-loop transient that the loop, stalled with it, could never have answered. As other
real-time simulators run below their real-time factor when they fall behind, this clock
stops for such a stall instead. A stall of the master alone, in a process or thread of its
own that leaves the simulator running, is not one: the plant moves on through it. Nor is
a stall of the simulator alone: the SYNCs the master sent meanwhile, stamped on the bus,
show that it ran, and a plant standing still under a running master is a slipping
coupling to its observer (MODEL_MISMATCH).
"""

from __future__ import annotations

import threading
import time

STALL_READS = 4  # a gap of this many of the clock thread's wake periods is a stall


class PlantClock:
    """now() in plant seconds. Every thread of the simulator reads it (its clock thread at
    least every `wake_s` of wall time), so a gap between two readings of more than
    `STALL_READS` wake periods is time the whole simulator lost; the plant moves through
    the first `stall_s` of it, as through any shorter delay, and then stands still, but
    for what frames stamped inside the gap, none more than `stall_s` after the one before
    (`at_stamp`), show the master ran through."""

    def __init__(self, slowdown: float, wake_s: float) -> None:
        self.slowdown = slowdown
        self.stall_s = STALL_READS * wake_s
        self._t0 = time.monotonic()
        self._wall0 = time.time()  # python-can stamps frames with time.time()
        self._last_read = self._t0
        self._lock = threading.Lock()
        self.lost_s = 0.0  # wall seconds the plant stood still
        self.stalls = 0
        # The last stall (monotonic s): quiet from `_stall_from` (a reading, or the newest
        # frame stamped inside it) to `_stall_to`; `_stall_lost` of it in lost_s.
        self._stall_from = self._stall_to = self._t0
        self._stall_lost = 0.0

    def now(self) -> float:
        with self._lock:
            t = time.monotonic()
            gap = t - self._last_read
            if gap > self.stall_s:
                self._stall_from, self._stall_to = self._last_read, t
                self._stall_lost = gap - self.stall_s
                self.lost_s += self._stall_lost
                self.stalls += 1
            self._last_read = t
            return (t - self._t0 - self.lost_s) / self.slowdown

    def at_stamp(self, timestamp: float) -> float:
        """The plant time of a frame stamped `timestamp` (time.time(), s) by python-can. A
        frame sent inside the last stall, within `stall_s` of its start (or of the frame
        before), proves the master ran until then, and the plant with it: the stall is
        counted from the stamp on. A frame stamped later in it came after a gap the master
        was quiet through too (the whole process stopped, resumed before this clock was
        read again): the stall stands."""
        with self._lock:
            t = timestamp - self._wall0 + self._t0
            if t >= self._stall_to:
                return (t - self._t0 - self.lost_s) / self.slowdown
            if self._stall_from < t <= self._stall_from + self.stall_s:
                kept = max(0.0, self._stall_to - t - self.stall_s)
                self.lost_s -= self._stall_lost - kept
                self._stall_from, self._stall_lost = t, kept
            # What the stall lost lies after the stamp: the plant stands from stall_s into it.
            t = min(t, self._stall_from + self.stall_s)
            return (t - self._t0 - self.lost_s + self._stall_lost) / self.slowdown
