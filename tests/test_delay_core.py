"""The C core's delays, directly: the plant's sensor and (fractional) actuator delay, and the
controller's predictor (piezod_model.c, piezod_ctrl.c)."""

import numpy as np
import pytest

from piezod import core, references
from piezod.gains import default_gains
from piezod.offline.simulate import simulate
from piezod.params import PlantOptions

RATE = 2000.0


def _open_loop(preset, u, **opts):
    pl = core.Plant(preset.plant, PlantOptions(**opts), RATE, x0=preset.plant.curve(float(u[0])))
    return core.run_open_loop(pl, u)


def _moving_voltage(n=600):
    """20 V -> 35 V along a smooth S-curve and back down a little: motion both ways."""
    k = np.arange(n)
    up = 20.0 + 15.0 * 0.5 * (1 - np.cos(np.pi * np.clip(k / 300, 0, 1)))
    return up - 5.0 * np.clip((k - 400) / 150, 0, 1)


@pytest.mark.parametrize("ticks", [1, 2, 5])
def test_an_integer_sensor_delay_measures_the_true_position_that_many_ticks_before(pk4, ticks):
    u = _moving_voltage()
    xm, xt, _ = _open_loop(pk4, u, sensor_delay=float(ticks))
    # exactly, to the bit: Hermite at a tick is that tick's value
    np.testing.assert_array_equal(xm[ticks:], xt[:-ticks])
    # before the first ticks, the rest it started at
    np.testing.assert_array_equal(xm[:ticks], np.full(ticks, xt[0]))
    assert np.ptp(xt) > 1e-6          # it did move


def test_half_a_tick_of_sensor_delay_lies_between_the_two_ticks(pk4):
    n = 400
    u = 20.0 + 10.0 * np.arange(n) / n                  # a voltage ramp: x rises every tick
    xm, xt, _ = _open_loop(pk4, u, sensor_delay=0.5)
    before, after, y = xt[:-1], xt[1:], xm[1:]
    moving = after - before > 1e-12
    assert moving.sum() > 0.9 * n
    assert np.all((y[moving] > before[moving]) & (y[moving] < after[moving]))
    # and near the middle once the motion is smooth
    steady = slice(n // 2, None)
    frac = (y - before) / (after - before)
    assert np.all(np.abs(frac[steady] - 0.5) < 0.05)


def test_a_fractional_actuator_delay_lies_between_the_whole_ticks(pk4):
    n = 200
    u = np.full(n, 20.0)
    u[10:] = 30.0
    runs = {d: _open_loop(pk4, u, actuator_delay=d)[1] for d in (0.0, 0.5, 1.0)}
    # and delay_ticks=1 is actuator_delay=1.0
    np.testing.assert_array_equal(_open_loop(pk4, u, delay_ticks=1)[1], runs[1.0])
    a, b, c = runs[0.0], runs[0.5], runs[1.0]
    assert np.all(np.diff(a[10:]) >= 0)            # the step response rises monotonically
    rising = a - c > 1e-12
    assert rising.sum() > 20
    assert np.all((b[rising] < a[rising]) & (b[rising] > c[rising]))
    # the step is commanded at tick 10: after it, the half-tick delay has moved, the whole
    # tick not (at rest the states keep to rounding, 1e-17 m, whatever the delay)
    assert b[10] == pytest.approx(a[0], abs=1e-15) and c[11] == pytest.approx(a[0], abs=1e-15)
    assert b[11] - a[0] > 1e-10
    # the same response half a tick later, to first order: the average of the two
    assert np.max(np.abs(b - 0.5 * (a + c))) < 0.1 * np.max(np.abs(a - c))


def test_a_fractional_actuator_delay_splits_the_tick_at_its_fraction(pk4):
    """1.4 ticks: one tick in the line and the switch 0.4 into the next; the same run as
    0.4 ticks one tick later."""
    u = _moving_voltage(300)
    a = _open_loop(pk4, u, actuator_delay=0.4)[1]
    b = _open_loop(pk4, u, delay_ticks=1, actuator_delay=0.4)[1]
    c = _open_loop(pk4, u, actuator_delay=1.4)[1]
    np.testing.assert_allclose(c, b, rtol=0, atol=1e-18)
    np.testing.assert_allclose(c[1:], a[:-1], rtol=0, atol=1e-18)


def _closed_loop(preset, cp, opts, ref="sine", n=3000, rate=RATE, seed=3):
    t, xd, xd1, xd2 = references.make(ref).sample(rate)
    pl = core.Plant(preset.plant, opts, rate, x0=xd[0], seed=seed)
    ct = core.Controller(cp, preset.model, rate, xd[0], pl.u0)
    return core.run_closed_loop(pl, ct, xd[:n], xd1[:n], xd2[:n])


@pytest.mark.parametrize("kind", ["open", "pi", "smcpe", "smcpe-pid"])
def test_without_delays_the_predictor_changes_nothing(pk4, kind):
    opts = PlantOptions(noise_rms=2e-9)
    on = _closed_loop(pk4, default_gains(kind).with_(predictor=True), opts)
    off = _closed_loop(pk4, default_gains(kind).with_(predictor=False), opts)
    for k in core.TRACE_SIGNALS:
        np.testing.assert_array_equal(getattr(on, k), getattr(off, k), err_msg=k)


@pytest.mark.parametrize("dt, sd", [(2, 0.0), (0, 1.8), (2, 1.8), (3, 0.5)])
def test_with_the_true_model_the_predictor_gives_the_position_when_the_voltage_acts(pk4, dt, sd):
    """The controller's model the plant itself, no noise: the position the law uses at a
    tick is the true one actuator_delay later, to rounding (the sample plus what the model
    moved since, over the same Hermite interpolation on both sides)."""
    rate, n = RATE, 2000
    t, xd, xd1, xd2 = references.make("sine").sample(rate)
    opts = PlantOptions(delay_ticks=dt, sensor_delay=sd)
    cp = default_gains("smcpe-pid").with_(sensor_delay=sd / rate, actuator_delay=dt / rate)
    pl = core.Plant(pk4.plant, opts, rate, x0=xd[0])
    ct = core.Controller(cp, pk4.plant, rate, xd[0], pl.u0)
    xt, xp, e = np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        xt[i] = pl.x
        y = pl.measure()
        ct.step(y, xd[i], xd1[i], xd2[i])
        xp[i] = ct.struct.x_pred
        e[i] = ct.struct.e
        pl.step(ct.u)
    ahead = xt[dt:] - xt[:n - dt] if dt else xt[1:] - xt[:-1]
    assert np.max(np.abs(ahead)) > 1e-9                 # the prediction is no trivial one
    np.testing.assert_allclose(xp[:n - dt], xt[dt:], rtol=0, atol=1e-15)
    # the reported error is the sample against the reference at the sample's instant
    if sd == int(sd):
        k = int(sd)
        np.testing.assert_allclose(e[k + 1:], xt[1:n - k] - xd[1:n - k], rtol=0, atol=1e-10)


def test_the_predictor_undoes_a_two_tick_delay_at_390_hz():
    opts = PlantOptions(delay_ticks=2)
    on = simulate(rate=390, noise=2e-9, options=opts).metrics
    off = simulate(rate=390, noise=2e-9, options=opts, predictor=False).metrics
    assert on["iae"] < 5e-7 and on["max_abs"] < 150e-9
    assert off["iae"] > 1e-6


def test_a_retune_to_the_same_gains_leaves_a_predicting_run_alone(pk4):
    """Bumpless retune with the predictor on before and after: retuned to its own
    parameters mid-run, the controller runs on as if nothing happened."""
    rate, n = RATE, 1500
    t, xd, xd1, xd2 = references.make("sine").sample(rate)
    opts = PlantOptions(delay_ticks=2, sensor_delay=1.5)
    cp = default_gains("smcpe-pid").with_(sensor_delay=1.5 / rate, actuator_delay=2 / rate)
    runs = {}
    for retune in (False, True):
        pl = core.Plant(pk4.plant, opts, rate, x0=xd[0])
        ct = core.Controller(cp, pk4.model, rate, xd[0], pl.u0)
        a = core.run_closed_loop(pl, ct, xd[:n], xd1[:n], xd2[:n])
        if retune:
            ct.retune(cp, a.x[-1], xd[n - 1])
        runs[retune] = core.run_closed_loop(pl, ct, xd[n:2 * n], xd1[n:2 * n], xd2[n:2 * n])
    np.testing.assert_allclose(runs[True].u, runs[False].u, rtol=0, atol=1e-9)
