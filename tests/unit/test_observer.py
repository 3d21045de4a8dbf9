"""The observer: the runtime recursion equals the linear model certify checks; the stored
observer is certified at 1 kHz; a mistuned or mis-rated one is refused; files keep it."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from rtctl.design import certify, gains
from rtctl.design.estimator_model import EstimatorSpec, linear_estimator
from rtctl.design.observer import design_observer
from rtctl.design.workflow import encoder_counts, judge
from rtctl.runtime.estimator import Observer, make_estimator

from ..conftest import ROOT

OBSERVER_GAINS = ROOT / "configs" / "gains" / "paper-observer.json"
T = 1e-3


@pytest.fixture(scope="module")
def observed():
    return gains.load(OBSERVER_GAINS)


def test_runtime_observer_equals_its_linear_model(observed):
    spec = observed.estimator
    lin = linear_estimator(spec, T)
    obs = Observer(spec.observer, T)
    rng = np.random.default_rng(1)
    ys = np.cumsum(rng.normal(0, 1e-4, size=(300, 2)), axis=0)
    us = rng.normal(0, 0.5, size=300)
    # The runtime starts from [y_0, 0]; its prediction for k = 1 is the model's e_1.
    e = np.array([ys[0][0], 0.0, ys[0][1], 0.0])
    u_prev = 0.0
    for k, (y, u) in enumerate(zip(ys, us, strict=True)):
        xhat = lin.Ce @ e + lin.De @ y + lin.Ge[:, 0] * u_prev
        e = lin.Ae @ e + lin.Be @ y + lin.Fe[:, 0] * u_prev
        x = obs.update(float(y[0]), float(y[1]), k * T, k * T, u_prev)
        assert x == pytest.approx(xhat, abs=1e-12)
        u_prev = float(u)


def test_a_missing_reading_is_predicted_through(observed):
    """The prediction carries x̂ over a cycle without the encoder: no jump when it returns."""
    obs = Observer(observed.estimator.observer, T)
    for k in range(200):  # at rest
        obs.update(0.0, 0.0, k * T, k * T, 0.0)
    obs.update(0.0, None, 200 * T, 0.0, 0.0)
    held = list(obs.x)
    obs.update(0.0, 0.0, 201 * T, 201 * T, 0.0)
    assert max(abs(a - b) for a, b in zip(held, obs.x, strict=True)) < 1e-9


def test_the_stored_observer_is_certified_at_1_kHz(model, cfg, observed):
    j = judge(model, observed, 1000.0, cfg.control.torque_limit_Nm, cfg.design.check_tol,
              est=observed.estimator, counts=encoder_counts(cfg))
    assert j.report.passed, [c.name for c in j.report.failed()]
    assert j.report.estimator.kind == "observer"
    assert max(j.report.spectral_radius) < 1.0
    # The sampled loop's bound on |u| from the encoders' rounding: what the observer is for.
    fd = judge(model, observed, 1000.0, cfg.control.torque_limit_Nm, cfg.design.check_tol,
               est=certify.PAPER_ESTIMATOR, counts=encoder_counts(cfg))
    rounding_u = max(b.u_from_rounding_Nm for b in j.report.sampled)
    assert rounding_u < 0.2 * min(b.u_from_rounding_Nm for b in fd.report.sampled)


def test_an_observer_mistuned_to_be_unstable_fails_the_certificate(model, cfg, observed):
    o = observed.estimator.observer
    # The innovation fed back with the wrong sign: A (I + L C) has eigenvalues outside 1.
    wrong = dataclasses.replace(o, L=tuple(tuple(-v for v in row) for row in o.L))
    est = EstimatorSpec("observer", observer=wrong)
    j = judge(model, dataclasses.replace(observed, estimator=est), 1000.0,
              cfg.control.torque_limit_Nm, cfg.design.check_tol, with_margin=False, est=est)
    failed = [c.name for c in j.report.failed()]
    assert failed == ["discrete loop at 1000 Hz, vertex 1", "discrete loop at 1000 Hz, vertex 2"]
    assert j.report.min_stable_rate_hz is not None  # redesigned per rate, it would be fine


def test_an_observer_for_another_rate_is_refused(model, cfg, observed):
    j = judge(model, observed, 500.0, cfg.control.torque_limit_Nm, cfg.design.check_tol,
              with_margin=False, est=observed.estimator)
    assert [c.name for c in j.report.failed()] == ["observer designed for 500 Hz"]
    assert "for 1000 Hz" in j.report.failed()[0].detail
    with pytest.raises(ValueError, match="designed for 1000 Hz"):
        Observer(observed.estimator.observer, 1 / 500)


def test_the_observer_survives_a_save_and_load(tmp_path, observed, model):
    path = tmp_path / "K.json"
    gains.save(observed, path)
    again = gains.load(path)
    assert again.estimator == observed.estimator
    assert again.sha256 == observed.sha256  # the stored file is canonical already


def test_more_sensor_noise_designs_a_slower_observer(model):
    counts = (2e-6, 2 * np.pi / 1e4)
    quiet = design_observer(model, 1000.0, counts, 1000.0)
    noisy = design_observer(model, 1000.0, (4 * counts[0], 4 * counts[1]), 1000.0)
    assert noisy.L_matrix[3, 1] < quiet.L_matrix[3, 1]  # less of θ's innovation into θ̇


def at_rest_then(obs, times, theta=1e-3):
    """Readings of a stick held at theta (rad) at the given SYNC times (s); the last x̂."""
    for t in times:
        obs.update(0.0, theta, t, t, 0.0)
    return list(obs.x)


@pytest.mark.parametrize("late", [0.6, 0.4, 1.6, 3.0], ids=lambda p: f"{p} periods late")
def test_a_late_or_stalled_cycle_does_not_stop_the_corrections(observed, late):
    """One SYNC late (or a stall skipping SYNCs), then on time again: the readings keep
    correcting x̂ (a wedged observer would run open loop and drift off)."""
    obs = Observer(observed.estimator.observer, T)
    times = [k * T for k in range(100)] + [(100 + late) * T] + [
        (k + math.ceil(late)) * T for k in range(101, 600)]
    x = at_rest_then(obs, times)
    # Against the same readings on time: the model's gravity makes a held stick look like
    # it is starting to fall (0.5 mrad/s), in both alike.
    on_time = at_rest_then(Observer(observed.estimator.observer, T),
                           [k * T for k in range(600)])
    assert x == pytest.approx(on_time, abs=1e-5), (x, on_time)


def test_a_reading_of_an_older_sync_corrects_nothing(observed):
    obs = Observer(observed.estimator.observer, T)
    at_rest_then(obs, [k * T for k in range(200)])
    before = list(obs.x)
    obs.update(0.0, 0.5, 200 * T, 100 * T, 0.0)  # the stick's reply answers SYNC 100
    after_cart_only = Observer(observed.estimator.observer, T)
    at_rest_then(after_cart_only, [k * T for k in range(200)])
    after_cart_only.update(0.0, None, 200 * T, 0.0, 0.0)
    assert obs.x == pytest.approx(after_cart_only.x, abs=1e-15) and before != obs.x


@pytest.mark.parametrize(("first", "second"), [("observer", "finite_difference"),
                                               ("finite_difference", "observer"),
                                               ("observer", "observer")])
def test_a_swap_of_estimators_goes_on_from_the_state(observed, first, second):
    """A stick turning at 0.5 rad/s: after a handover the new estimator's velocity is the
    old one's, within a count over a period, from the first cycle on."""
    spec = {"observer": observed.estimator, "finite_difference": certify.PAPER_ESTIMATOR}
    q = 2 * np.pi / 1e4
    old = make_estimator(spec[first], T)
    for k in range(400):
        old.update(0.0, round(0.5 * k * T / q) * q, k * T, k * T, 0.0)
    new = make_estimator(spec[second], T)
    new.seed(*old.handover())
    for k in range(400, 410):
        x = new.update(0.0, round(0.5 * k * T / q) * q, k * T, k * T, 0.0)
        assert x[3] == pytest.approx(0.5, abs=q / T), (k, x)



@pytest.mark.parametrize("stalled", [1, 3, 8], ids=lambda s: f"{s} SYNCs skipped")
def test_through_a_master_stall_the_prediction_uses_the_torque_the_drive_held(observed,
                                                                              stalled):
    """The master skips SYNCs: the drive goes on applying the torque it latched at the last
    SYNC that went out, and the command sent before the stall takes effect only at the late
    SYNC. On a plant that is the observer's own model, read exactly, x̂ then stays exact."""
    o = observed.estimator.observer
    A, B = o.A_matrix, o.B_matrix[:, 0]
    obs = Observer(o, T)
    x, pending = np.zeros(4), 0.0
    slots = [*range(100), *range(100 + stalled, 140)]  # the SYNCs that go out
    worst = 0.0
    for k, slot in enumerate(slots):
        applied = pending  # latched at this SYNC, held until the next one goes out
        xhat = obs.update(float(x[0]), float(x[2]), slot * T, slot * T, applied)
        x_next = A @ x + B * applied  # what x̂ predicts: the plant one period on
        worst = max(worst, float(np.max(np.abs(np.array(xhat) - x_next))))
        pending = 0.3 * math.sin(0.1 * k)  # this cycle's command
        for _ in range((slots[k + 1] if k + 1 < len(slots) else slot + 1) - slot):
            x = A @ x + B * applied
    assert worst < 1e-12, f"x̂ off the plant by {worst:.3g} after {stalled} skipped SYNC(s)"


# The SYNC each cycle's readings answer (None: no reply in hand), by cycle: on time but in
# these patterns, each then on time again.
LATE_REPLIES = {
    "one reply a cycle late": {50: None, 51: 50},
    "a burst after a device's 20 silent cycles": {**dict.fromkeys(range(100, 120)), 120: 114,
                                                  121: 119},
    "late again and again": {c: (None if c % 7 == 0 else c - 1) for k in range(60, 140, 7)
                             for c in (k, k + 1)},
}


def drawn_late_replies(seed: int) -> dict[int, int | None]:
    """A seeded draw: now and then a silence of 1-20 cycles, then a reply up to 5 SYNCs
    behind the cycle's own (the backlog's), in one cycle of 200 and onwards."""
    rng = np.random.default_rng(seed)
    pattern: dict[int, int | None] = {}
    k = 20
    while k < 190:
        silent = int(rng.integers(1, 21))
        pattern.update(dict.fromkeys(range(k, k + silent)))
        k += silent
        pattern[k] = k - int(rng.integers(0, 6))
        k += int(rng.integers(2, 30))
    return pattern


LATE_REPLIES.update({f"drawn, seed {seed}": drawn_late_replies(seed) for seed in range(8)})


@pytest.mark.parametrize("pattern", LATE_REPLIES.values(), ids=LATE_REPLIES.keys())
def test_a_reply_late_past_its_cycle_keeps_the_prediction_on_the_plant(observed, pattern):
    """Replies that come a cycle or more late (a device held off, then its backlog): on a
    plant that is the observer's own model, read exactly, x̂ stays exact. Corrected with
    such a reply as if it were the cycle's own, x̂ ran a period ahead of the plant for good."""
    o = observed.estimator.observer
    A, B = o.A_matrix, o.B_matrix[:, 0]
    obs = Observer(o, T)
    x, pending, states = np.zeros(4), 0.0, []
    worst = 0.0
    for k in range(200):
        states.append(x.copy())
        applied = pending
        j = pattern.get(k, k)
        y = (None, None) if j is None else (float(states[j][0]), float(states[j][2]))
        t = (j if j is not None else k) * T
        xhat = obs.update(*y, t, t, applied)
        x = A @ x + B * applied
        worst = max(worst, float(np.max(np.abs(np.array(xhat) - x))))
        pending = 0.3 * math.sin(0.1 * k)
    assert worst < 1e-9, f"x̂ off the plant by {worst:.3g}"  # rounding: 1e-11 seen
