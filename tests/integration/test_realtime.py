"""The loop on the clock (not lockstep): 20 s balancing at 1 kHz, and the overrun interlock.

Simulator and daemon share one interpreter here (the HIL suite separates them), so a SYNC
the loop sent on time can wait in the simulated drive's queue while the other threads hold
the GIL: the drive's SYNC/RPDO deadline is 100 ms here, not the rig's 20 ms (the 20 ms
reaction is tested in lockstep and on vcan). Where this machine's own timing broke down
during the run (over 2 % of cycles late, or one stall longer than that deadline: a stalled
VM) and the supervisor stopped it, the balance test says so and skips rather than blaming
the controller.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from rtctl.safety import Cause, Mode
from rtctl.telemetry.ring import FLAG_LATE

# A late cycle here (the loop missed its deadline on this shared interpreter) can make a
# simulated device's reply lose its place: one sent after the next SYNC reads as that
# SYNC's. Seen, two cycles after a late one: the cart reading jumped 1 mm in one cycle,
# 1.73 m/s estimated for a cart doing ~0.1 m/s, and the soft limit's predicted stop
# tripped. That is this machine's timing, not the controller (the HIL suite runs the
# devices in a process of their own).
KICK_CYCLES = 20


def late_just_before_the_fault(rig) -> bool:
    rec = rig.collect()
    faulted = np.flatnonzero(rec["mode"] == int(Mode.FAULT))
    if not len(faulted):
        return False
    first = int(faulted[0])
    return bool(np.any(rec["flags"][max(0, first - KICK_CYCLES):first] & FLAG_LATE))


def skip_if_the_machine_broke_down(rig) -> None:
    """A FAULT for an overrun streak (the loop could not keep time: its own cost is well
    under a period here), or while over 2 % of cycles were late, or after one stall longer
    than the drive's deadline, or within KICK_CYCLES of a late cycle, says this machine
    stalled, not that the controller failed. The overrun interlock itself is tested on
    purpose below."""
    stats = rig.loop.stats.summary()
    stall_ms = stats["wake_error_us"]["max"] / 1000 / rig.loop.slowdown
    deadline_ms = rig.cfg.bus.rpdo_timeout_ms
    if rig.loop.sup.mode == Mode.FAULT and (rig.loop.sup.cause == Cause.OVERRUN
                                            or stats["late"] > 0.02 * stats["cycles"]
                                            or stall_ms > deadline_ms
                                            or late_just_before_the_fault(rig)):
        pytest.skip(f"machine timing broke down: {stats['late']} of {stats['cycles']} cycles "
                    f"late, longest stall {stall_ms:.1f} ms of plant time (the drive's own "
                    f"deadline is {deadline_ms} ms); the supervisor stopped the run "
                    f"({rig.daemon.events})")


def test_real_time_run_at_1_kHz_for_20_s_balances(rig_factory, record_property):
    rig = rig_factory(lockstep=False, supervisor={"stale_cycles": 10, "overrun_streak": 50},
                      bus={"rpdo_timeout_ms": 100})
    rig.run_async(20_400)
    assert rig.loop.request("arm", timeout=10)["ok"]
    rig._thread.join(timeout=60)
    stats = rig.loop.stats.summary()
    for name in ("wake_error_us", "sync_to_tpdo_us", "compute_us", "send_us"):
        record_property(name, {k: round(v, 1) for k, v in stats[name].items()})
    record_property("late", stats["late"])
    truth = rig.truth()
    released = truth[truth[:, 0] > 0]
    skip_if_the_machine_broke_down(rig)
    assert rig.loop.sup.cause == Cause.NONE, rig.daemon.events
    assert not rig.sim.crashed and not rig.sim.fallen
    assert released[-1, 0] > 19.5
    assert np.max(np.abs(released[:, 1])) < 0.15
    assert stats["wake_error_us"]["p50"] < 500  # generous: a sanity bound, not a benchmark


def test_a_slowed_loop_keeps_plant_time(rig_factory):
    """--slowdown 8 (as the HIL suite's VM does): SYNC every 8 ms of wall time, yet the
    estimator and gains see 1 kHz. Differences over wall time would make every velocity
    8x small."""
    rig = rig_factory(lockstep=False, loop={"slowdown": 8.0}, bus={"rpdo_timeout_ms": 100},
                      supervisor={"stale_cycles": 10, "overrun_streak": 50})
    rig.run_async(1000)
    assert rig.loop.request("arm", timeout=10)["ok"]
    rig._thread.join(timeout=60)
    rec, truth = rig.collect(), rig.truth()
    running = rec[rec["mode"] == int(Mode.RUNNING)]
    skip_if_the_machine_broke_down(rig)
    assert rig.loop.sup.cause == Cause.NONE, rig.daemon.events
    assert 7e-3 < np.median(np.diff(running["t_s"])) < 9e-3  # wall clock
    moving = truth[truth[:, 0] > 0]
    assert 0.8e-3 < np.median(np.diff(moving[:, 0])) < 1.2e-3  # plant clock
    ratio = np.sum(np.abs(running["xdot_c_mps"])) / np.sum(np.abs(moving[:, 2]))
    assert 0.8 < ratio * len(moving) / len(running) < 1.25, ratio
    assert not rig.sim.fallen


def test_a_stalled_loop_trips_the_overrun_interlock(rig_factory):
    # This machine's tolerances, as above: 3 cycles without replies on this shared
    # interpreter tripped ENCODER_STALE while ARMED once, before the stall.
    rig = rig_factory(lockstep=False, supervisor={"stale_cycles": 10},
                      bus={"rpdo_timeout_ms": 100})
    stalled_at: list[int] = []

    # The loop's own thread blocked for 50 periods, as a stuck sd_notify would block it,
    # while the simulated devices go on. (A thread hogging the GIL starved the devices
    # too, and 1 run in 8 rightly tripped ENCODER_STALE first: 3 cycles on time without
    # replies.)
    def stuck_watchdog(loop) -> None:
        if loop.sup.mode == Mode.RUNNING and not stalled_at:
            stalled_at.append(loop.k)
            time.sleep(50 * loop.wall_period)

    rig.loop.watchdog, rig.loop.watchdog_every = stuck_watchdog, 100
    rig.run_async()
    # A fault before the stall is this machine's own (a real overrun streak or misses in
    # a row, seen about 1 run in 15): reset and arm again, up to 3 tries.
    for _ in range(3):
        assert rig.loop.request("arm", timeout=10)["ok"]
        end = time.monotonic() + 10
        while rig.loop.sup.mode != Mode.FAULT and time.monotonic() < end:
            time.sleep(0.05)
        if stalled_at:
            break
        until = time.monotonic() + 10  # reset is refused while the cause lasts
        while rig.loop.sup.mode != Mode.IDLE:
            assert time.monotonic() < until, rig.daemon.events
            rig.loop.request("reset", timeout=10)
            time.sleep(0.05)
    assert stalled_at, f"no try reached RUNNING and its stall: {rig.daemon.events}"
    assert rig.loop.sup.mode == Mode.FAULT
    assert rig.loop.sup.cause == Cause.OVERRUN
    assert rig.loop.stats.skipped >= 5
