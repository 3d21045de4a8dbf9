"""The master's timing faults replayed in lockstep (rtctl.lockstep): stalls that
the plant runs through with the torque held, SYNCs that go out late; exactly, every run."""

from __future__ import annotations

import numpy as np
import pytest

from rtctl.config import load_config
from rtctl.design import gains as gains_file
from rtctl.lockstep import LateCycle, MasterStall
from rtctl.runtime.commands import CommandName
from rtctl.sim.drive import PowerState
from rtctl.sim.service import SIM_CONFIG
from rtctl.vocabulary import Cause, Mode

from ..conftest import PAPER_GAINS

OBSERVER_GAINS = PAPER_GAINS.parent / "paper-observer.json"
T = 1e-3  # configs/sim.toml's 1 kHz
NEAR_UPRIGHT = np.array([0.01, 0.0, 0.01, 0.0])


def armed(rig_factory, gains=PAPER_GAINS, timing=(), x0=None):
    rig = rig_factory(gains=gains, timing=tuple(timing), x0=x0)
    rig.loop.submit(CommandName.ARM, timeout=10)
    return rig


def late_pattern(seed: int, start_s: float = 1.0, length_s: float = 2.0
                 ) -> list[LateCycle]:
    """SYNCs late by 0.5-0.9 of a period, 4-12 ms apart: a loop on a busy host."""
    rng = np.random.default_rng(seed)
    faults, t = [], start_s
    while t < start_s + length_s:
        faults.append(LateCycle(round(t, 3), float(rng.uniform(0.5, 0.9))))
        t += rng.uniform(4e-3, 12e-3)
    return faults


def test_a_master_stall_runs_the_plant_on_with_the_torque_held(rig_factory):
    rig = armed(rig_factory, timing=[MasterStall(1.0, 3)])
    rig.run(1500)
    gaps = np.round(np.diff(rig.truth()[:, 0]) / T).astype(int)
    gaps = gaps[gaps > 0]  # the stick is held (plant time stands) until the drive is enabled
    assert sorted(set(gaps)) == [1, 4] and list(gaps).count(4) == 1, (
        "one SYNC 4 periods after the one before")
    assert rig.loop.stats.skipped == 3 and rig.loop.stats.late == 1
    assert rig.loop.sup.mode == Mode.RUNNING, rig.daemon.events
    # The loop's clock went on with the plant's: its SYNCs' plant times end where the
    # simulator's do.
    assert rig.loop.schedule.sync_s() == pytest.approx(rig.sim.now(), abs=1e-9)


@pytest.mark.parametrize("gains", [PAPER_GAINS, OBSERVER_GAINS],
                         ids=["finite differences", "observer"])
def test_the_certified_stall_holds_and_one_period_more_trips_overrun(rig_factory, gains):
    """The supervisor's overrun_streak comes from the gains' timing certificate (the sim
    config leaves it out): its longest stall runs on, one period longer is an OVERRUN. From
    near the upright: the certificate is the loop's decay, not the track (from the paper's
    x0 the cart passes 0.12 m, and an 8-period stall there trips SOFT_TRACK)."""
    k = gains_file.load(gains).timing.max_stall_periods
    rig = armed(rig_factory, gains=gains, timing=[MasterStall(1.0, k)], x0=NEAR_UPRIGHT)
    assert rig.loop.sup.overrun_streak == k + 2
    rig.run(1500)
    assert rig.loop.sup.mode == Mode.RUNNING, rig.daemon.events
    rig.close()
    rig = armed(rig_factory, gains=gains, timing=[MasterStall(1.0, k + 1)], x0=NEAR_UPRIGHT)
    rig.run(1100)
    assert rig.loop.sup.cause == Cause.OVERRUN, rig.daemon.events


@pytest.mark.parametrize("node", ["encoder", "drive"])
def test_the_certified_lost_replies_hold_and_one_more_trips_encoder_stale(rig_factory, node):
    n = gains_file.load(OBSERVER_GAINS).timing.max_lost_replies
    rig = rig_factory(gains=OBSERVER_GAINS, faults=(f"drop@1.0:node={node},count={n}",),
                      x0=NEAR_UPRIGHT)
    rig.loop.submit(CommandName.ARM, timeout=10)
    assert rig.loop.sup.stale_cycles == n + 1
    rig.run(1500)
    assert rig.loop.sup.mode == Mode.RUNNING, rig.daemon.events
    rig.close()
    rig = rig_factory(gains=OBSERVER_GAINS, faults=(f"drop@1.0:node={node},count={n + 1}",),
                      x0=NEAR_UPRIGHT)
    rig.loop.submit(CommandName.ARM, timeout=10)
    rig.run(1500)
    assert rig.loop.sup.cause == Cause.ENCODER_STALE, rig.daemon.events


def test_a_late_cycle_samples_the_plant_late_and_the_next_sync_is_on_schedule(rig_factory):
    rig = armed(rig_factory, timing=[LateCycle(1.0, 0.4)])
    rig.run(1500)
    gaps = np.diff(rig.truth()[:, 0]) / T
    gaps = gaps[gaps > 0]  # the stick is held (plant time stands) until the drive is enabled
    late = np.flatnonzero(np.abs(gaps - 1) > 1e-6)
    assert len(late) == 2 and gaps[late] == pytest.approx([1.4, 0.6]), gaps[late]
    assert rig.loop.stats.late == 0  # 0.4 of a period late is not an overrun


def test_a_stall_past_the_drive_s_deadline_is_stopped_by_the_drive_itself(rig_factory):
    """No SYNC or RPDO for rpdo_timeout_ms (20 ms): the simulated drive's own watch quick-
    stops it in the middle of the stall, before the master is back."""
    rig = armed(rig_factory, timing=[MasterStall(1.0, 40)])
    rig.run(1000)  # to the last SYNC before the stall; the next comes 41 periods later
    assert rig.sim.drive.power == PowerState.ENABLED
    rig.run(1)
    assert rig.sim.drive.power != PowerState.ENABLED, "stopped by the drive, in the stall"
    assert rig.loop.sup.mode == Mode.FAULT, rig.daemon.events


def test_the_same_timing_faults_replay_exactly(rig_factory):
    pattern = [*late_pattern(7, 0.5, 0.5), MasterStall(0.8, 3), MasterStall(1.2, 2)]
    runs = []
    for _ in range(2):
        rig = armed(rig_factory, gains=OBSERVER_GAINS, timing=pattern)
        records = rig.run(1500)
        runs.append((rig.truth().copy(), records["torque_cmd_Nm"].copy()))
        rig.close()
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("gains", [OBSERVER_GAINS, PAPER_GAINS],
                         ids=["observer", "finite differences"])
def test_each_estimator_holds_syncs_late_by_half_to_nine_tenths_of_a_period(rig_factory,
                                                                         gains, seed):
    """Seeded patterns of late SYNCs (0.5-0.9 of a period, 4-12 ms apart, for 2 s). The
    observer counted periods on the samples' own times until this test: a SYNC late by
    more than half a period and the next one on time looked like one SYNC, and x̂ ran
    away (SOFT_TRACK in every such pattern)."""
    pattern = late_pattern(seed)
    rig = armed(rig_factory, gains=gains, timing=pattern)
    records = rig.run(3500)
    running = records["mode"] == int(Mode.RUNNING)
    assert rig.loop.sup.mode == Mode.RUNNING and rig.loop.sup.cause == Cause.NONE, (
        f"{len(pattern)} late SYNCs from 1 s: {rig.daemon.events[-3:]}")
    estimate_error = np.abs(records["x_c_m"] - records["x_c_measured_m"])[running]
    assert estimate_error.max() < 5e-3, "x̂ stays with the cart it estimates"


def test_heartbeats_in_lockstep_are_taken_in_the_cycle_not_by_canopens_thread(rig_factory):
    """The devices' heartbeats reach the daemon's watch in the loop's own thread: their age
    in plant time cannot depend on when canopen's notifier thread runs. With that thread
    stopped, the loop still sees every heartbeat (once it took 300 plant ms to get the GIL
    on a busy host, and a healthy rig faulted HEARTBEAT_LOST)."""
    rig = armed(rig_factory)
    rig.daemon.devices.network.notifier.stop()
    rig.run(2000)
    assert rig.loop.sup.mode == Mode.RUNNING, rig.daemon.events
    heartbeat_s = load_config(SIM_CONFIG).bus.heartbeat_ms / 1000
    for watch in rig.loop.watches:
        assert rig.loop.now() - watch.last_heartbeat <= heartbeat_s + 1e-9
