"""The simulator's clock through stalls of its own process (rtctl.sim.clock.PlantClock): the
plant stands still for a gap in its readings only where no frame stamped inside the gap
shows the master ran. Real time, with a stall (200 ms) far above this host's worst delay
between two stamps 10 ms apart; the bounds come from the times this test measured."""

from __future__ import annotations

import itertools
import time

import pytest

from rtctl.sim.clock import PlantClock

pytestmark = pytest.mark.realtime

SLOWDOWN = 4.0
WAKE_S = 0.05  # the stall: 4 of these, 200 ms
GAP_S = 0.6


class Gap:
    """A stretch the clock was not read (the simulator held off), with the frames a master
    sent meanwhile: `first`..`start` holds the last reading, `end`..`after` the next."""

    def __init__(self, clock: PlantClock, stamp_every_s: float | None,
                 stamp_for_s: float = GAP_S, stamp_from_s: float = 0.0) -> None:
        self.first = time.monotonic()
        clock.now()
        self.start = time.monotonic()
        self.stamps: list[float] = []  # time.time(), as python-can stamps
        self.stamped_at: list[float] = []  # the same instants, monotonic
        while (now := time.monotonic()) - self.start < GAP_S:
            if stamp_every_s is not None and stamp_from_s <= now - self.start < stamp_for_s:
                self.stamps.append(time.time())
                self.stamped_at.append(time.monotonic())
                time.sleep(stamp_every_s)
            else:
                time.sleep(0.01)
        self.end = time.monotonic()
        clock.now()
        self.after = time.monotonic()

    def widest_s(self) -> float:
        return max(b - a for a, b in itertools.pairwise(self.stamped_at))


def test_a_gap_no_frame_was_sent_in_stands_the_plant_still_but_for_its_first_stall_s():
    clock = PlantClock(SLOWDOWN, WAKE_S)
    gap = Gap(clock, None)
    assert clock.stalls == 1
    assert gap.end - gap.start - clock.stall_s <= clock.lost_s
    assert clock.lost_s <= gap.after - gap.first - clock.stall_s


def test_frames_stamped_all_through_a_gap_keep_the_plant_moving_through_it():
    clock = PlantClock(SLOWDOWN, WAKE_S)
    gap = Gap(clock, 0.01)
    assert gap.widest_s() < clock.stall_s, (
        f"this host held the test {gap.widest_s() * 1e3:.0f} ms between two stamps 10 ms "
        "apart: no longer a gap the master ran through")
    assert clock.lost_s >= gap.end - gap.start - clock.stall_s  # the stall, as first seen
    before = clock.now()
    times = [clock.at_stamp(s) for s in gap.stamps]
    # The master ran until its last stamp, and the plant with it: nothing lost before it.
    assert clock.lost_s <= max(0.0, gap.after - gap.stamped_at[-1] - clock.stall_s)
    for (a, b), (ta, tb) in zip(itertools.pairwise(gap.stamps), itertools.pairwise(times),
                                strict=True):
        assert tb - ta == pytest.approx((b - a) / SLOWDOWN, abs=1e-9)
    assert clock.now() >= times[-1] > before


def test_a_master_that_stops_inside_the_gap_moves_the_plant_only_until_its_last_frame():
    clock = PlantClock(SLOWDOWN, WAKE_S)
    gap = Gap(clock, 0.01, stamp_for_s=0.15)
    for s in gap.stamps:
        clock.at_stamp(s)
    last = gap.stamped_at[-1]
    assert gap.end - last - clock.stall_s <= clock.lost_s <= gap.after - last - clock.stall_s


def test_frames_stamped_only_late_in_a_gap_leave_it_lost():
    """The whole process stopped: the master sends again the moment it resumes, before the
    simulator reads its clock. Those frames follow a gap the master was quiet through too."""
    clock = PlantClock(SLOWDOWN, WAKE_S)
    gap = Gap(clock, 0.01, stamp_from_s=GAP_S - 0.05)
    lost = clock.lost_s
    assert lost >= gap.end - gap.start - clock.stall_s
    stood = clock.now()
    times = [clock.at_stamp(s) for s in gap.stamps]
    assert clock.lost_s >= lost
    assert times and max(times) <= stood  # sampled from the plant standing still


def test_a_frame_stamped_before_a_stall_keeps_the_plant_time_it_was_sent_at():
    clock = PlantClock(SLOWDOWN, WAKE_S)
    sent = time.time()
    at_send = clock.now()
    Gap(clock, None)
    assert clock.lost_s > 0
    assert clock.at_stamp(sent) == pytest.approx(at_send, abs=1e-3 / SLOWDOWN)
