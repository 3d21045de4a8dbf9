"""Closed loop in lockstep: the paper's K* against the simulated rig for 30 s of plant time."""

from __future__ import annotations

import time

import numpy as np

from .minimal_master import MinimalMaster


def test_paper_K_star_keeps_the_cart_on_the_track_for_30_s(cfg, channel, sim_factory,
                                                           paper_gain, record_property):
    sim = sim_factory(lockstep=True)
    master = MinimalMaster(cfg, channel, paper_gain.K)
    master.start()
    t0 = time.perf_counter()
    try:
        states = np.array([master.cycle(k) for k in range(30_000)])
    finally:
        master.close()
    wall = time.perf_counter() - t0
    record_property("wall_s_for_30_s_plant", round(wall, 2))
    assert abs(sim.now() - 29.999) < 1e-6  # the last SYNC's: 29 999 periods after the first
    assert not sim.crashed and not sim.fallen, sim.events
    assert np.max(np.abs(states[:, 0])) < 0.15  # from x0 = -0.117 m
    assert np.max(np.abs(states[:, 2])) < 0.05
    # Steady state: the last 10 s stay near the origin, the platform still moving.
    assert np.max(np.abs(states[-10_000:, 0])) < 0.05
    # Quantization chatter measured here: ~1.2 N*m RMS with plain finite differences.
    assert 0.8 < np.sqrt(np.mean(states[-10_000:, 4] ** 2)) < 1.6


def test_lockstep_is_deterministic(cfg, channel, sim_factory, paper_gain):
    runs = []
    for _ in range(2):
        sim = sim_factory(lockstep=True)
        master = MinimalMaster(cfg, channel, paper_gain.K)
        master.start()
        runs.append([master.cycle(k) for k in range(500)])
        master.close()
        sim.stop()
    assert runs[0] == runs[1]
