"""The paper's scenario in lockstep with K* and the observer (`rtctl demo`'s default), under
encoder noise: issue 15's figures, against the paper's finite differences."""

from __future__ import annotations

import pytest

from rtctl.apps.demo import DEMO_GAINS, PAPER_GAINS, balance


@pytest.fixture(scope="module")
def finite_differences():
    return balance(20.0, PAPER_GAINS, record=False, silent=True)


def test_without_noise_the_observer_cuts_the_chatter_and_keeps_the_transient(
        finite_differences):
    s = balance(20.0, DEMO_GAINS, record=False, silent=True)
    assert s.balanced and s.seconds > 19.9, s.faults
    assert s.torque_rms_Nm <= 0.3  # measured 0.053; finite differences 1.181
    assert finite_differences.torque_rms_Nm > 1.0
    assert s.max_abs_xc_m <= finite_differences.max_abs_xc_m  # 0.118522 vs 0.118527 m
    assert s.entered_ultimate_bound_s is not None and s.entered_ultimate_bound_s <= 3.0
    # x̂ enters when the true state does, give or take the estimate's own noise.
    assert s.estimate_entered_ultimate_bound_s is not None
    assert s.estimate_entered_ultimate_bound_s <= 3.0


def test_with_2_counts_of_noise_the_observer_balances_for_20_s():
    s = balance(20.0, DEMO_GAINS, encoder_noise_counts=2.0, record=False, silent=True)
    assert s.balanced and s.seconds > 19.9, s.faults
    assert s.entered_ultimate_bound_s is not None and s.entered_ultimate_bound_s <= 5.0
    assert not s.crashed


def test_with_4_counts_of_noise_it_holds_or_stops_on_an_interlock_before_an_end_stop():
    s = balance(20.0, DEMO_GAINS, encoder_noise_counts=4.0, record=False, silent=True)
    assert not s.crashed and not s.fallen
    assert s.balanced or s.faults, "neither balanced nor stopped by an interlock"


def test_with_2_counts_of_noise_finite_differences_trip_an_interlock_not_an_end_stop():
    """What the observer is for: the paper's estimator under the same noise."""
    s = balance(5.0, PAPER_GAINS, encoder_noise_counts=2.0, record=False, silent=True)
    assert s.faults and not s.crashed
