"""The daemon balancing the simulated rig: the paper's scenario, both gains, in lockstep."""

from __future__ import annotations

import numpy as np
import pytest

from rtctl.vocabulary import Mode

from ..conftest import PAPER_GAINS


@pytest.fixture(scope="module")
def our_gains(tmp_path_factory):
    pytest.importorskip("rtctl.design.synth")
    from rtctl.apps.cli import main
    path = tmp_path_factory.mktemp("gains") / "K.json"
    assert main(["gains", "synth", "-o", str(path)]) == 0
    return path


def entered_and_stayed(truth: np.ndarray, P: np.ndarray, level: float) -> float | None:
    x = truth[:, 1:5]
    v = np.einsum("ij,jk,ik->i", x, P, x)
    outside = np.nonzero(v > level)[0]
    if len(outside) and outside[-1] == len(v) - 1:
        return None
    return float(truth[outside[-1] + 1, 0]) if len(outside) else float(truth[0, 0])


@pytest.mark.parametrize("which", ["paper", "ours"])
def test_balances_30_s_from_the_paper_x0(rig_factory, which, request):
    gains = PAPER_GAINS if which == "paper" else request.getfixturevalue("our_gains")
    rig = rig_factory(gains=gains)
    assert rig.request("arm")["ok"]
    records = rig.run(30_000)
    truth = rig.truth()
    released = truth[truth[:, 0] > 0]
    assert not rig.sim.crashed and not rig.sim.fallen, rig.sim.events
    assert np.max(np.abs(released[:, 1])) < 0.15
    assert (records["mode"][-20_000:] == Mode.RUNNING).all()
    P = np.array(rig.loop.gains.P).reshape(4, 4)
    t_in = entered_and_stayed(released, P, rig.loop.gains.tau_inv)
    assert t_in is not None and t_in < 25.0  # entered x'Px <= tau_inv and stayed
    assert released[-1, 0] > 29.9


def test_capture_window_holds_armed_outside_the_certified_set(rig_factory):
    # The cart just outside {x'Px <= 1} on a still platform: an upright, resting stick.
    rig = rig_factory(x0=(-0.125, 0.0, 0.0, 0.0), sim={"platform_scale": 0.0})
    P = np.array(rig.loop.gains.P).reshape(4, 4)
    x0 = np.array([-0.125, 0, 0, 0])
    assert x0 @ P @ x0 > 1.0
    assert rig.request("arm")["ok"]
    records = rig.run(300)
    armed = records[records["mode"] == Mode.ARMED]
    assert len(armed) > 250 and (records["mode"] != Mode.RUNNING).all()
    assert (armed["torque_cmd_Nm"] == 0.0).all()
    assert (armed["xPx"] > 1.0).all()
    # The drive is enabled while armed (0x0F), the power stage on, torque zero.
    assert (armed["controlword"][-100:] == 0x0F).all()


def test_capture_engages_inside_the_set(rig_factory):
    rig = rig_factory()
    assert rig.request("arm")["ok"]
    records = rig.run(50)
    modes = list(records["mode"])
    first_running = modes.index(Mode.RUNNING)
    assert records["xPx"][first_running] <= 1.0
    assert all(m == Mode.ARMED for m in modes[1:first_running])
