"""The loop on the host clock (not lockstep): 20 s balancing at 1 kHz (slowed 8x), the
plant through stops of the process, and the overrun interlock.

Simulator and daemon share one interpreter here (the HIL suite separates them), so a SYNC
the loop sent on time can wait in the simulated drive's queue while the other threads hold
the GIL: the drive's SYNC/RPDO deadline is 100 ms here, not the rig's 20 ms (the 20 ms
reaction is tested in lockstep and on vcan). These tests depend on the host's timing, and
say so in their names: where the supervisor stopped a run because the host stalled (an
overrun streak, or one stall longer than the drive's deadline), the failure says that, with
the host's figures.

The balances start from the paper's stick (θ0, θ̇0) with the cart at the centre (the 8x
run, 1 s long, needs the paper's cart transient for its velocities). The paper's
x_c0 = -0.117 m is 13 mm inside the soft limit, and the stopping-distance check needs only
a velocity estimate of 0.35 m/s there to trip: with the CPUs stolen in bursts (1-10 ms,
tens a second, as this host does) the finite-difference loop's chatter reaches 0.4-0.6 m/s
(measured; one CI run faulted so). The paper's x0 is balanced in lockstep
(test_daemon_balance) and on the guest clock (tests/hil).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np

from rtctl.config import load_config
from rtctl.sim.service import SIM_CONFIG
from rtctl.vocabulary import Cause, Mode

CENTRED_X0 = (0.0, *load_config(SIM_CONFIG).sim.x0[1:])


def test_on_the_host_clock_a_1_kHz_run_slowed_8x_balances_for_20_s(rig_factory, record_property):
    # Slowed 8x: this host steals the CPUs in bursts of 1-10 ms, tens a second (cyclictest
    # averages 140-190 us there), 1.3 ms of plant time here. At 3x (3.3 ms) the
    # finite-difference loop's chatter grew with them, and 3 CI runs of 4 faulted on
    # SOFT_TRACK, from the centre too (476 late, 86 crossed). It also stops the whole
    # process, up to 96 ms seen: the plant stands still through that (`PlantClock`), the
    # loop skips 12 deadlines, under its overrun streak of 100.
    rig = rig_factory(lockstep=False, x0=CENTRED_X0, loop={"slowdown": 8.0},
                      supervisor={"stale_cycles": 10, "overrun_streak": 100,
                                  "waive_timing_certificate": True},
                      bus={"rpdo_timeout_ms": 100})
    rig.run_async(20_400)
    assert rig.loop.request("arm", timeout=10)["ok"]
    rig._thread.join(timeout=400)
    stats = rig.loop.stats.summary()
    for name in ("wake_error_us", "sync_to_tpdo_us", "compute_us", "send_us"):
        record_property(name, {k: round(v, 1) for k, v in stats[name].items()})
    record_property("late", stats["late"])
    truth = rig.truth()
    released = truth[truth[:, 0] > 0]
    assert rig.loop.sup.cause == Cause.NONE, rig.host_figures()
    assert not rig.sim.crashed and not rig.sim.fallen
    assert released[-1, 0] > 19.5
    assert np.max(np.abs(released[:, 1])) < 0.15
    assert stats["wake_error_us"]["p50"] < 500  # generous: a sanity bound, not a benchmark


def test_on_the_host_clock_the_plant_stands_still_while_this_process_is_stopped(rig_factory):
    """Four stops of this whole process (SIGSTOP, 250 ms each: 31 ms of plant time, as the
    host's worst seen is at 3x) while it balances slowed 8x: the plant runs open loop
    through 1 ms of each (the simulator's stall detection, `PlantClock`), not 31, and the loop,
    which skips 31 deadlines each time, balances on."""
    stall_s, stops = 0.25, 4
    rig = rig_factory(lockstep=False, x0=CENTRED_X0, loop={"slowdown": 8.0},
                      supervisor={"stale_cycles": 10, "overrun_streak": 100,
                                  "waive_timing_certificate": True},
                      bus={"rpdo_timeout_ms": 100})
    rig.run_async(4000)
    assert rig.loop.request("arm", timeout=10)["ok"], rig.host_figures()
    stopper = subprocess.Popen([sys.executable, "-c", STOPPER, str(os.getpid()), str(stall_s),
                                str(stops)])
    try:
        rig._thread.join(timeout=120)
    finally:
        stopper.wait(timeout=60)
    clock = rig.sim.clock
    assert stopper.returncode == 0, f"the stopping process failed ({stopper.returncode})"
    assert clock.stalls >= stops, f"{clock.stalls} stalls seen of {stops}; {rig.host_figures()}"
    # Each stop but the first stall_s of it (the plant moves through shorter delays).
    assert clock.lost_s > 0.8 * stops * (stall_s - clock.stall_s), clock.lost_s
    assert rig.loop.stats.skipped >= stops * 20, rig.host_figures()
    assert rig.loop.sup.cause == Cause.NONE, rig.host_figures()
    assert not rig.sim.crashed and not rig.sim.fallen
    assert np.max(np.abs(rig.truth()[:, 1])) < 0.15


# Stops the process `pid` `count` times for `stall_s` each, 1.5 s apart, and always lets it go.
STOPPER = """
import os, signal, sys, time
pid, stall_s, count = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
for _ in range(count):
    time.sleep(1.5)
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(stall_s)
    finally:
        os.kill(pid, signal.SIGCONT)
"""


def test_on_the_host_clock_a_slowed_loop_keeps_plant_time(rig_factory):
    """--slowdown 8 (as the HIL suite's VM does): SYNC every 8 ms of wall time, yet the
    estimator and gains see 1 kHz. Differences over wall time would make every velocity
    8x small."""
    rig = rig_factory(lockstep=False, loop={"slowdown": 8.0},
                      bus={"rpdo_timeout_ms": 100},
                      supervisor={"stale_cycles": 10, "overrun_streak": 50,
                                  "waive_timing_certificate": True})
    rig.run_async(1000)
    assert rig.loop.request("arm", timeout=10)["ok"]
    rig._thread.join(timeout=60)
    rec, truth = rig.collect(), rig.truth()
    running = rec[rec["mode"] == int(Mode.RUNNING)]
    assert rig.loop.sup.cause == Cause.NONE, rig.host_figures()
    assert 7e-3 < np.median(np.diff(running["t_s"])) < 9e-3  # wall clock
    moving = truth[truth[:, 0] > 0]
    assert 0.8e-3 < np.median(np.diff(moving[:, 0])) < 1.2e-3  # plant clock
    ratio = np.sum(np.abs(running["xdot_c_mps"])) / np.sum(np.abs(moving[:, 2]))
    assert 0.8 < ratio * len(moving) / len(running) < 1.25, ratio
    assert not rig.sim.fallen


def test_on_the_host_clock_a_stalled_loop_trips_the_overrun_interlock(rig_factory):
    # This machine's tolerances, as above: 3 cycles without replies on this shared
    # interpreter tripped ENCODER_STALE while ARMED once, before the stall. Slowed 3x, as
    # above: at 1 kHz the host once ran 20 cycles late in a row while IDLE (CI, stop 20),
    # and tripped OVERRUN before the arm. An overrun streak of 20, well under the stall's 50.
    rig = rig_factory(lockstep=False, x0=CENTRED_X0, loop={"slowdown": 3.0},
                      supervisor={"stale_cycles": 10, "overrun_streak": 20,
                                  "waive_timing_certificate": True},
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
    end = time.monotonic() + 10
    while rig.loop.k < 500:  # past the start-up's late cycles
        assert time.monotonic() < end, f"500 cycles not run in 10 s; {rig.host_figures()}"
        time.sleep(0.05)
    assert rig.loop.request("arm", timeout=10)["ok"], \
        f"the host stalled the loop into {rig.loop.sup.cause.name} before the arm; " \
        f"{rig.host_figures()}"
    end = time.monotonic() + 10
    while rig.loop.sup.mode != Mode.FAULT and time.monotonic() < end:
        time.sleep(0.05)
    assert stalled_at, f"the run faulted ({rig.loop.sup.cause.name}) before its stall; " \
                       f"{rig.host_figures()}"
    assert rig.loop.sup.mode == Mode.FAULT
    assert rig.loop.sup.cause == Cause.OVERRUN
    assert rig.loop.stats.skipped >= 5
