"""Hypothesis properties of the curve, the Bouc-Wen integrator and the switching function."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezod import core
from piezod.offline import pyref
from piezod.params import Hysteresis, PlantOptions

volts = st.floats(min_value=0.0, max_value=150.0, allow_nan=False)


@given(volts)
def test_curve_inverse_round_trips(pk4, u):
    c = pk4.plant.curve
    assert core.curve_inverse(c, core.curve_eval(c, u)) == pytest.approx(u, abs=1e-8)


@given(st.floats(min_value=-1e-3, max_value=1e-3, allow_nan=False))
def test_curve_inverse_outside_range_is_refused(paper, x):
    c = paper.plant.curve
    lo, hi = c(c.u_min), c(c.u_max)
    if lo <= x <= hi:
        assert c.u_min <= core.curve_inverse(c, x) <= c.u_max
    else:
        with pytest.raises(ValueError, match="outside the curve's range"):
            core.curve_inverse(c, x)
        # the clamped (non-strict) answer is the nearer end of the drive range
        assert core.curve_inverse(c, x, strict=False) == (c.u_min if x < lo else c.u_max)


passive = st.tuples(st.floats(0.05, 1.0), st.floats(0.005, 0.1), st.floats(-0.9, 1.0))


@settings(max_examples=200)
@given(passive, st.lists(st.floats(-150.0, 150.0, allow_nan=False), min_size=1, max_size=30))
def test_h_stays_within_its_bound(params, steps):
    alpha, beta, frac = params
    hy = Hysteresis(alpha=alpha, beta=beta, gamma=frac * beta, n=1.0, d=2.5667e-7)
    bound = hy.bound()
    h = 0.0
    for du in steps:
        h = core.bw_advance(hy, h, du)
        assert abs(h) <= bound * (1 + 1e-12)


@given(passive, st.floats(-1e-7, 1e-7), st.floats(0.001, 50.0), st.integers(2, 20),
       st.booleans())
def test_bw_is_rate_independent(params, h0, du, pieces, down):
    """A monotonic change taken in one step or in pieces gives the same h (eq. (2) has no time)."""
    alpha, beta, frac = params
    hy = Hysteresis(alpha=alpha, beta=beta, gamma=frac * beta, n=1.0, d=2.5667e-7)
    du = -du if down else du
    whole = core.bw_advance(hy, h0, du)
    h = h0
    for _ in range(pieces):
        h = core.bw_advance(hy, h, du / pieces)
    assert h == pytest.approx(whole, rel=1e-9, abs=1e-18)


@settings(max_examples=300)
@given(passive, st.one_of(st.just(0.0), st.floats(-2e-6, 2e-6)),
       st.floats(-0.5, 0.5, allow_nan=False))
def test_bw_tick_path_equals_bw_advance(params, h0, du):
    """The inline step the ticks take (n = 1, small steps, no crossing) gives pz_bw_advance's
    h to rounding, and hands every other step (h = 0, crossings of 0) to it."""
    alpha, beta, frac = params
    hy = Hysteresis(alpha=alpha, beta=beta, gamma=frac * beta, n=1.0, d=2.5667e-7)
    want = core.bw_advance(hy, h0, du)
    assert core.bw_tick(hy, h0, du) == pytest.approx(want, rel=1e-14, abs=1e-24)


@settings(deadline=None)
@given(st.floats(1e-9, 1e-7), st.floats(0.01, 60.0), st.booleans(), st.floats(1.5, 3.0))
def test_bw_n1_and_general_n_against_fine_integration(h0, du, down, n):
    """C's closed form (n = 1) and RK4 (n > 1) against scipy integrating eq. (2) in u."""
    from scipy.integrate import solve_ivp

    du = -du if down else du
    for nn in (1.0, n):
        scale = 1e-6 ** (nn - 1)   # keep beta |h|^(n-1) of the same order for every n
        hy = Hysteresis(alpha=0.45, beta=0.0225 / scale, gamma=0.0215 / scale, n=nn, d=2.5667e-7)
        sig = math.copysign(1.0, du)

        def f(_u, h):
            a = abs(h[0])
            return [hy.alpha * hy.d - hy.beta * sig * a ** (nn - 1) * h[0] - hy.gamma * a ** nn]

        # Eq. (2) has a kink at h = 0, and scipy's step control stepped across it: 3e-5 off
        # for n = 1 at h0 = 7.36e-8, du = -2 V (hypothesis found it).  So in two smooth
        # pieces: to the crossing (an event), then on from h = 0 (a monotonic input crosses
        # zero at most once).
        def crossing(_u, h):
            return h[0]

        crossing.terminal = True
        sol = solve_ivp(f, (0.0, du), [h0], rtol=1e-11, atol=1e-20, method="DOP853",
                        events=crossing)
        if sol.status == 1:
            sol = solve_ivp(f, (sol.t_events[0][0], du), [0.0], rtol=1e-11, atol=1e-20,
                            method="DOP853")
        # exact for n = 1; RK4 loses a little where |h|^(n-1) is not smooth (h = 0)
        rel = 1e-7 if nn == 1.0 else 1e-5
        assert core.bw_advance(hy, h0, du) == pytest.approx(sol.y[0, -1], rel=rel, abs=1e-16)
        assert pyref.bw_advance(hy, h0, du) == pytest.approx(sol.y[0, -1], rel=rel, abs=1e-16)


@given(st.floats(-1e-3, 1e-3), st.floats(1e-7, 1e-3))
def test_sat_is_continuous_and_bounded(s, delta):
    y = core.switching("sat", s, delta)
    assert -1.0 <= y <= 1.0
    eps = delta * 1e-6
    assert abs(core.switching("sat", s + eps, delta) - y) <= 1.0001e-6
    assert core.switching("sgn", s, delta) == (s > 0) - (s < 0)


@settings(max_examples=15, deadline=None)
@given(st.floats(60.0, 75.0), st.floats(0.1, 0.5))
def test_periodic_input_gives_a_closed_loop_after_the_first_cycle(pk4, amp, freq):
    """A full-range periodic voltage: cycles 2 and 3 trace the same loop (to 0.1 % of the
    38.5 um travel), while cycle 1, from the virgin state, does not."""
    rate = 1000.0
    n = int(round(rate / freq))
    t = np.arange(3 * n) / rate
    u = 75.0 + amp * np.sin(2 * np.pi * freq * t - np.pi / 2)
    pl = core.Plant(pk4.plant, PlantOptions(), rate, x0=pk4.plant.curve(75.0 - amp))
    _, x, _ = core.run_open_loop(pl, u)
    np.testing.assert_allclose(x[2 * n:3 * n], x[n:2 * n], atol=38.5e-9, rtol=0)
    assert np.max(np.abs(x[:n] - x[n:2 * n])) > 10 * 38.5e-9


# voltage steps of 5 mV to 5 V either way (the series), or anywhere in +-150 V (Newton)
small_steps = st.builds(lambda decades, sign: sign * 5.0 * 10.0 ** -decades,
                        st.floats(0.0, 3.0), st.sampled_from([-1.0, 1.0]))
steps_v = st.lists(small_steps | st.floats(-150.0, 150.0), min_size=1, max_size=40)


@settings(max_examples=150, deadline=None)
@given(volts, steps_v)
def test_the_laws_inverse_is_the_curves_inverse(pk4, u0, steps):
    """The law's inverse (a series about the last answer for small steps, Newton for large
    ones and off the range) against the plain Newton inverse: voltage steps from 5 mV to the
    whole range, targets inside and beyond the drive range."""
    import dataclasses

    from piezod.gains import default_gains

    c = pk4.model.curve
    cp = dataclasses.replace(default_gains("open"), hysteresis_compensation=False, slew=1e9)
    x0 = c(u0)
    ct = core.Controller(cp, pk4.model, 1000.0, x0, u0)
    # the open kind's first step takes its offset from the voltage it starts at: here the
    # inverse of its own position, so the offset is 0 to rounding
    assert ct.step(x0, x0, 0.0, 0.0) == pytest.approx(u0, abs=1e-9)
    u = u0
    for du in steps:
        u = min(max(u + du, -20.0), 170.0)   # targets a little beyond the range as well
        want = min(max(u, c.u_min), c.u_max)
        got = ct.step(x0, c(u), 0.0, 0.0)
        assert got == pytest.approx(want, abs=1e-9)


@pytest.mark.parametrize("seed", [1, 2])
def test_sensor_noise_is_normal_with_the_rms_asked_for(pk4, seed):
    # the plant at rest, open loop: the measurements minus the true position are the noise.
    # 2e6 samples: an error of the ziggurat's wedges that adds 0.6 % of mass (accepting every
    # wedge draw) moves the std by 0.5 % and the excess kurtosis by 0.03, which fail here
    from scipy import stats

    rms, n = 2e-9, 2_000_000
    pl = core.Plant(pk4.plant, PlantOptions(noise_rms=rms), 10000.0, x0=10e-6, seed=seed)
    x_meas, x_true, _ = core.run_open_loop(pl, np.full(n, pl.u0))
    z = (x_meas - x_true) / rms
    assert abs(z.mean()) < 5 / math.sqrt(n)              # 5 standard errors
    assert z.std() == pytest.approx(1.0, abs=4 / math.sqrt(2 * n))
    assert abs(stats.kurtosis(z)) < 6 * math.sqrt(24 / n)
    assert stats.kstest(z, "norm").pvalue > 1e-3
    # the tail beyond the ziggurat's base (R = 3.4426), drawn by its own method
    beyond = np.mean(np.abs(z) > 3.442619855899)
    assert beyond == pytest.approx(2 * stats.norm.sf(3.442619855899), rel=0.15)
    assert np.mean(z > 0) == pytest.approx(0.5, abs=5 * 0.5 / math.sqrt(n))
