"""Lockstep's schedule (rtctl.lockstep): each SYNC's plant time with the master's stalls and
late cycles, as the loop and the simulator both read it."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import given
from hypothesis import strategies as st

from rtctl.lockstep import LateCycle, LockstepSchedule, MasterStall

T = 1e-3


def times(schedule: LockstepSchedule, cycles: int) -> list[tuple[int, float, float]]:
    """(periods missed before, SYNC's plant time in periods, its slot's) for each cycle."""
    out = []
    for k in range(cycles):
        missed = schedule.begin_cycle(k)
        out.append((missed, schedule.sync_periods, schedule.cycle_s(k) / T))
    return out


def test_without_faults_each_sync_is_one_period_after_the_last():
    assert [t[1] for t in times(LockstepSchedule(T), 5)] == [0.0, 1.0, 2.0, 3.0, 4.0]


def test_a_stall_falls_on_the_sync_nearest_its_time_and_moves_every_later_one():
    got = times(LockstepSchedule(T, [MasterStall(0.0021, 3)]), 5)
    assert [t[0] for t in got] == [0, 0, 3, 0, 0]
    assert [t[1] for t in got] == [0.0, 1.0, 5.0, 6.0, 7.0]
    assert [t[2] for t in got] == pytest.approx([0.0, 1.0, 5.0, 6.0, 7.0])


def test_a_late_cycle_is_late_once_and_its_slot_stays_on_schedule():
    got = times(LockstepSchedule(T, [LateCycle(0.002, 0.6)]), 4)
    assert [t[1] for t in got] == pytest.approx([0.0, 1.0, 2.6, 3.0])
    assert [t[2] for t in got] == pytest.approx([0.0, 1.0, 2.0, 3.0])


@given(st.lists(st.tuples(st.floats(0.0, 0.05), st.integers(1, 20)), max_size=8),
       st.lists(st.tuples(st.floats(0.0, 0.05), st.floats(0.01, 0.99)), max_size=8))
def test_sync_times_never_go_back_and_every_fault_is_used_once(stalls, lates):
    faults = [MasterStall(a, n) for a, n in stalls] + [LateCycle(a, f) for a, f in lates]
    schedule = LockstepSchedule(T, faults)
    got = times(schedule, 300)  # 0.3 s: past every fault's time, stalls included
    syncs = [t[1] for t in got]
    assert all(b > a for a, b in itertools.pairwise(syncs))
    assert sum(t[0] for t in got) == sum(n for _, n in stalls)
    slots = [t[2] for t in got]
    assert all(0 <= s - sl < 1 for s, sl in zip(syncs, slots, strict=True)), "late < 1 period"


@pytest.mark.parametrize("bad", [lambda: MasterStall(1.0, 0), lambda: LateCycle(1.0, 0.0),
                                 lambda: LateCycle(1.0, 1.0)])
def test_faults_outside_their_range_are_refused(bad):
    with pytest.raises(ValueError):
        bad()
