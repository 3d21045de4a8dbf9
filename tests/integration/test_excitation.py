"""`rtctl identify --excite`'s excitation, a cart reference and a PRBS torque: bounded by the
running gains, added while balancing, ended by the supervisor's mode, by leaving the
certified set and by a gain swap (lockstep)."""

import numpy as np
import pytest

from rtctl.runtime.commands import CommandName
from rtctl.runtime.excitation import ExcitationError
from rtctl.vocabulary import Mode

from ..conftest import PAPER_GAINS

RATE = 1000
UPRIGHT = (0.0, 0.0, 0.0, 0.0)  # no release transient: x'Px stays well inside the set


def excitation(rig, request: dict):
    """What the daemon makes of an "excite" request with its running gains."""
    return rig.daemon.excitations.of(request, rig.daemon.loop.gains)


def start(rig, **request) -> dict:
    return rig.request(CommandName.START_EXCITATION, excitation=excitation(rig, request))


PRBS_ONLY = {"cart_speed_mps": 0.0}


def test_the_allowance_is_the_sampled_margin_left_above_the_band_and_more_is_refused(
        rig_factory):
    rig = rig_factory(sim={"platform_scale": 0.0})
    limit = rig.daemon.excitations.allowance_Nm(rig.daemon.loop.gains)
    # The paper's K*: its sampled loop keeps |x_c| within the soft limit for ~4.7 times the
    # design's band of 0.0228 N*m, which leaves ~3.7 bands for the excitation.
    assert 0.05 < limit < 0.12, limit
    with pytest.raises(ExcitationError, match=r"more than gains paper-K-star@\w+ allow: \+/-0\.1"):
        excitation(rig, {"seconds": 5.0, "amplitude_Nm": limit * 1.01, **PRBS_ONLY})
    prbs = excitation(rig, {"seconds": 5.0, **PRBS_ONLY})
    assert prbs.amplitude_Nm == pytest.approx(0.8 * limit) and prbs.cart_speed_mps == 0.0
    assert excitation(rig, {"seconds": 5.0}).bit_cycles == 100  # 0.1 s at 1 kHz
    assert excitation(rig, {"seconds": 5.0, "bit_s": 0.25}).bit_cycles == 250
    assert rig.loop.update.excitation is None


def test_the_default_reference_shares_the_room_with_the_prbs_and_too_large_is_refused(
        rig_factory):
    from rtctl.runtime.excitation import CART_AMPLITUDE_M, CART_SPEED_MPS, REFERENCE_SHARE

    rig = rig_factory(sim={"platform_scale": 0.0})
    ex = rig.daemon.excitations
    limit = ex.allowance_Nm(rig.daemon.loop.gains)
    e = excitation(rig, {"seconds": 20.0})
    # Scaled down together (K* leaves room for less than the default), the PRBS beside it
    # at 0.8 of what is left: about half the PRBS-only allowance.
    assert 0 < e.cart_speed_mps <= CART_SPEED_MPS and 0 < e.cart_amplitude_m <= CART_AMPLITUDE_M
    assert e.cart_amplitude_m / e.cart_speed_mps == pytest.approx(
        CART_AMPLITUDE_M / CART_SPEED_MPS)
    assert e.amplitude_Nm == pytest.approx(0.8 * e.limit_Nm)
    assert (1 - REFERENCE_SHARE) * limit * 0.9 < e.limit_Nm < limit, (e.limit_Nm, limit)
    # Asked for, it is refused when it does not fit, with what the loop would do.
    with pytest.raises(ExcitationError, match=r"cart reference of \+/-0\.12 m at 0\.1 m/s is "
                                              r"more than gains paper-K-star@\w+ allow"):
        excitation(rig, {"seconds": 20.0, "cart_amplitude_m": 0.12, "cart_speed_mps": 0.1})
    with pytest.raises(ExcitationError, match=r'"cart_amplitude_m" 0\.01 m is too little for '
                                              r'"cart_speed_mps" 0\.08 m/s'):
        excitation(rig, {"seconds": 20.0, "cart_amplitude_m": 0.01, "cart_speed_mps": 0.08})
    with pytest.raises(ExcitationError, match="beside the cart reference"):
        excitation(rig, {"seconds": 20.0, "amplitude_Nm": limit})
    assert rig.loop.update.excitation is None


@pytest.mark.parametrize("request_, key", [
    ({"seconds": "60"}, "seconds"), ({"seconds": 0.5}, "seconds"), ({}, "seconds"),
    ({"seconds": 5, "amplitude_Nm": -0.01}, "amplitude_Nm"),
    ({"seconds": 5, "amplitude_Nm": True}, "amplitude_Nm"),
    ({"seconds": 5, "delay_s": 1e9}, "delay_s"), ({"seconds": 5, "seed": -1}, "seed"),
    ({"seconds": 5, "seed": 1.5}, "seed"), ({"seconds": float("nan")}, "seconds"),
    ({"seconds": 5, "bit_s": 0.0}, "bit_s"), ({"seconds": 5, "bit_s": "0.3"}, "bit_s"),
    ({"seconds": 5, "cart_speed_mps": -0.1}, "cart_speed_mps"),
    ({"seconds": 5, "cart_speed_mps": "fast"}, "cart_speed_mps"),
    ({"seconds": 5, "cart_amplitude_m": float("inf")}, "cart_amplitude_m"),
    ({"seconds": 5, "cart_amplitude_m": False}, "cart_amplitude_m"),
])
def test_a_bad_excitation_request_names_its_key_and_starts_nothing(rig_factory, request_, key):
    rig = rig_factory()
    with pytest.raises(ExcitationError, match=f'"{key}"'):
        excitation(rig, request_)
    assert rig.loop.update.excitation is None


def test_the_prbs_is_added_to_u_while_running_and_ends_by_itself(rig_factory):
    rig = rig_factory(sim={"platform_scale": 0.0}, x0=UPRIGHT)
    assert rig.request("arm")["ok"]
    reply = start(rig, seconds=2.0, delay_s=0.5, seed=3, **PRBS_ONLY)
    assert reply["ok"], reply
    rec = rig.run(3500)
    running = rec[rec["mode"] == int(Mode.RUNNING)]
    e = running["excitation_Nm"]
    amplitude = rig.loop.update.excitation.amplitude_Nm
    on = np.nonzero(e)[0]
    # 0.5 s in, for 2 s; the first RUNNING record's update began ARMED, so one later.
    assert on[0] == 501 and len(on) == 2000, (on[0], len(on))
    assert np.allclose(np.abs(e[on]), amplitude)
    assert {np.sign(v) for v in e[on]} == {-1.0, 1.0}
    # Each level held 100 ms: the PRBS changes only on those boundaries.
    changes = np.nonzero(np.diff(e[on]))[0] + 1
    assert np.all(changes % 100 == 0), changes
    K = np.array(rig.loop.gains.K)
    x = np.column_stack([running[k] for k in ("x_c_m", "xdot_c_mps", "theta_rad",
                                               "thetadot_radps")])
    assert np.allclose(running["u_Nm"], x @ K + e)
    status = rig.loop.status()["excitation"]
    assert status["ended"] == "done: 2000 cycles" and status["done_cycles"] == 2000
    assert rig.loop.sup.mode == Mode.RUNNING, rig.daemon.events
    assert abs(rig.truth()[:, 1]).max() < 0.13  # inside the soft track limit throughout


@pytest.mark.parametrize("seed", [3, 11, 26])
def test_on_drawn_rigs_the_reference_moves_the_cart_past_friction_within_the_track(
        rig_factory, seed):
    """Rigs drawn from the identification family (deadzone up to 3x, Coulomb friction up to
    0.02 N*m): the loop follows the reference, so the cart moves faster than 0.04 m/s most
    of the time, and u = K x^ + PRBS - K [x_r, v_r, 0, 0] exactly."""
    from rtctl.runtime.excitation import cart_reference
    from rtctl.sim.family import draw

    # The observer's x^, as the round trip identifies with.
    rig = rig_factory(gains=PAPER_GAINS.parent / "paper-observer.json",
                      sim={**draw(seed).sim, "platform_scale": 0.0, "seed": seed}, x0=UPRIGHT)
    assert rig.request("arm")["ok"]
    assert start(rig, seconds=12.0, seed=seed, delay_s=0.5)["ok"]
    rec = rig.run(13_000)
    e = rig.loop.update.excitation
    assert e.ended == "done: 12000 cycles" and rig.loop.sup.mode == Mode.RUNNING, (
        e.status(), rig.daemon.events)
    running = rec[rec["mode"] == int(Mode.RUNNING)]
    on = np.nonzero(running["excitation_Nm"])[0]
    assert len(on) == 12_000, len(on)
    K = np.array(rig.loop.gains.K)
    x_r, v_r = cart_reference(e.cart_amplitude_m, e.cart_speed_mps, e.cycles, RATE)
    prbs = running["excitation_Nm"][on] + K[0] * x_r + K[1] * v_r
    assert np.allclose(np.abs(prbs), e.amplitude_Nm, atol=1e-9)
    x = np.column_stack([running[k] for k in ("x_c_m", "xdot_c_mps", "theta_rad",
                                               "thetadot_radps")])
    assert np.allclose(running["u_Nm"], x @ K + running["excitation_Nm"])
    truth = rig.truth()
    moving = np.mean(np.abs(truth[-12_000:, 2]) > 0.04)
    assert moving > 0.6, f"seed {seed}: the cart faster than 0.04 m/s for {moving:.0%} of the time"
    assert np.abs(truth[:, 1]).max() < rig.cfg.supervisor.soft_track_m


def test_stop_ends_the_excitation_and_a_second_one_is_refused_while_one_runs(rig_factory):
    rig = rig_factory(sim={"platform_scale": 0.0}, x0=UPRIGHT)
    assert rig.request("arm")["ok"]
    assert start(rig, seconds=5.0)["ok"]
    refused = start(rig, seconds=5.0)
    assert not refused["ok"] and "already running" in refused["error"]
    rig.run(1000)
    assert rig.request("stop")["ok"]
    rec = rig.run(200)
    assert rig.loop.update.excitation.ended == "the loop left RUNNING"
    assert np.all(rec["excitation_Nm"][-150:] == 0.0)
    assert not start(rig, seconds=5.0)["ok"]  # IDLE: arm first


def test_leaving_the_certified_set_for_a_streak_of_cycles_ends_the_excitation():
    from rtctl.runtime.excitation import OUTSIDE_CYCLES, Excitation

    e = Excitation(0.05, cycles=1000, delay_cycles=2)
    assert e.torque(False, 0.1) == 0.0 and not e.ended  # ARMED: waits for RUNNING
    assert e.torque(True, 1.5) == 0.0 and not e.ended  # the delay: the release settles
    assert e.torque(True, 0.1) == 0.0
    assert abs(e.torque(True, 0.1)) == 0.05
    # A noisy x^ crossing the set's edge a sample at a time does not end it...
    for _ in range(3):
        assert abs(e.torque(True, 1.2)) == 0.05 and not e.ended
        assert abs(e.torque(True, 0.9)) == 0.05
    # ... OUTSIDE_CYCLES in a row do, at once and for good.
    for _ in range(OUTSIDE_CYCLES - 1):
        assert abs(e.torque(True, 1.5)) == 0.05 and not e.ended
    assert e.torque(True, 1.5) == 0.0
    assert e.ended == f"x^ left the certified set (x'Px = 1.500 > 1 for {OUTSIDE_CYCLES} cycles)"
    assert e.torque(True, 0.1) == 0.0  # and stays ended


def test_the_control_socket_request_starts_one_or_refuses_with_the_allowance(rig_factory):
    import time

    rig = rig_factory(sim={"platform_scale": 0.0}, x0=UPRIGHT)
    assert rig.request("arm")["ok"]
    # Until stopped, not for a number of cycles: lockstep may run 4000 before the two
    # requests below are handled (it did once, at about 10 kHz).
    runner = rig.run_async()
    deadline = time.monotonic() + 60
    too_much = rig.daemon.requests.handle({"cmd": "excite", "seconds": 1.0, "amplitude_Nm": 1.0,
                                  "deadline_s": deadline})
    assert not too_much["ok"] and "nothing started" in too_much["error"], too_much
    assert too_much["allowance_Nm"] > 0 and rig.loop.update.excitation is None
    reply = rig.daemon.requests.handle({"cmd": "excite", "seconds": 1.0, "deadline_s": deadline})
    assert reply["ok"], reply
    assert "PRBS on a cart reference of" in reply["message"], reply
    assert "for 1000 cycles" in reply["message"], reply
    while time.monotonic() < deadline and not rig.loop.update.excitation.status()["ended"]:
        time.sleep(0.05)
    rig.stop.set()
    runner.join(timeout=120)
    assert rig.loop.status()["excitation"]["ended"] == "done: 1000 cycles", (
        "not done within 60 s of wall time", rig.loop.status()["excitation"])
    assert any(e.startswith("excitation: ") for e in rig.daemon.events)
