"""The excitation's cart reference (rtctl/runtime/excitation.py): over the range of
amplitudes and speeds a request may ask for, it starts at rest at 0, keeps within
±amplitude and ±speed, turns at 2·speed/TURN_S, and is symmetric about 0."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from rtctl.runtime.excitation import TURN_S, cart_reference

RATE = 1000.0


@settings(max_examples=60, deadline=None)
@given(speed=st.floats(0.005, 1.0), stretch=st.floats(1.0, 20.0), seconds=st.floats(1.0, 30.0))
def test_the_reference_keeps_its_bounds_and_is_symmetric(speed, stretch, seconds):
    amplitude = stretch * speed * TURN_S / 2  # the least a request may ask: stretch 1
    cycles = round(seconds * RATE)
    x, v = cart_reference(amplitude, speed, cycles, RATE)
    assert len(x) == len(v) == cycles
    assert x[0] == 0.0 and v[0] == 0.0
    assert np.max(np.abs(v)) <= speed * (1 + 1e-12)
    assert np.max(np.abs(x)) <= amplitude * (1 + 1e-9) + 1e-12
    # The speed changes at the turns' acceleration, never in a step.
    assert np.max(np.abs(np.diff(v))) * RATE <= 2 * speed / TURN_S * (1 + 1e-9)
    # x is the speed's integral.
    assert np.allclose(np.diff(x) * RATE, 0.5 * (v[1:] + v[:-1]), atol=1e-12)
    period = 2 * (TURN_S + 2 * amplitude / speed - TURN_S / 2)
    if seconds > 1.5 * period + TURN_S:  # both extremes reached
        assert abs(np.max(x) + np.min(x)) <= 1e-3 * amplitude + speed / RATE
        assert np.max(x) >= amplitude * (1 - 1e-3) - speed / RATE
