"""The daemon's own moves and stops (piezod.trajectory.move_profile, stop_profile): from any
state a trajectory can leave the setpoint in, they keep the trajectory limits and the
position limits, or refuse; they never hand back a profile that breaks them."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from piezod.trajectory import Limits, TrajectoryError, move_profile, stop_profile, validate

RATE = 1000.0
LIM = Limits()

states = st.tuples(st.floats(LIM.x_min, LIM.x_max), st.floats(-LIM.v_max / 20, LIM.v_max / 20),
                   st.floats(-LIM.a_max / 100, LIM.a_max / 100))


def kept(prof, s0):
    x, v, a = prof
    validate(x, v, a, LIM, RATE, positions=False)
    assert x.min() >= min(LIM.x_min, s0[0]) - 1e-15 and x.max() <= max(LIM.x_max, s0[0]) + 1e-15
    assert len(x) <= 200 * RATE                   # a bounded duration, not 86 times the first


@settings(max_examples=150, deadline=None, derandomize=True)
@given(s0=states, target=st.floats(LIM.x_min, LIM.x_max))
def test_a_move_from_any_moving_state_keeps_the_limits_or_is_refused(s0, target):
    try:
        prof = move_profile(s0, target, LIM, RATE)
    except TrajectoryError:
        return
    kept(prof, s0)
    assert abs(prof[0][-1] - target) < 1e-15 and abs(prof[1][-1]) < 1e-12


@settings(max_examples=150, deadline=None, derandomize=True)
@given(s0=states)
def test_a_stop_from_any_moving_state_keeps_the_limits_or_is_refused(s0):
    try:
        prof = stop_profile(s0, LIM, RATE)
    except TrajectoryError:
        return
    kept(prof, s0)
    assert abs(prof[1][-1]) < 1e-12


def test_a_start_accelerating_beyond_the_move_limits_is_not_stretched_out_of_range():
    # seen in a soak: the setpoint of an uploaded sine at 15.2 um, 9.6 um/s, 7.4e-5 m/s^2
    # (the move limits allow 1e-4 m/s^2); the old search stretched the move to 65 s and its
    # quintic left the position range, which only the loop's envelope stopped
    s0 = (15.2e-6, 9.6e-6, 2e-4)
    x, v, a = move_profile(s0, 20e-6, LIM, RATE)
    kept((x, v, a), s0)
    assert len(x) < 5 * RATE
    x, v, a = stop_profile(s0, LIM, RATE)
    kept((x, v, a), s0)
    assert len(x) < 5 * RATE


def test_most_moving_states_get_a_move():
    rng = np.random.default_rng(0)
    refused = 0
    for _ in range(300):
        s0 = (rng.uniform(LIM.x_min, LIM.x_max), rng.uniform(-5e-5, 5e-5), rng.uniform(-1e-3, 1e-3))
        try:
            move_profile(s0, rng.uniform(LIM.x_min, LIM.x_max), LIM, RATE)
        except TrajectoryError:
            refused += 1
    assert refused <= 15          # only starts near a limit and heading out of it
