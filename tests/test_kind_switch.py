"""A change of controller kind at a hold is bumpless (set_controller's promise): the open
kind starts from the voltage applied and takes the offset between it and its model-inverse
feedforward to 0 at OPEN_OFFSET_RATE; the closed-loop kinds start from the voltage and
position they find.

The C controller on the simulated plant, no daemon (tests/test_apt_safety.py holds a
KPZ101 on the emulator this way: its switch to the open kind stepped the output in one
write, and test_a_ksg101_reconnect_never_holds_up_the_kpz101_writes caught it)."""

from __future__ import annotations

import numpy as np
import pytest

from piezod import core
from piezod.gains import default_gains
from piezod.params import OPEN_OFFSET_RATE, PlantOptions, load_preset

RATE = 250.0          # Hz, the HIL tests' rate (a tick's move is largest at the slowest)
HOLD = 22e-6          # m


def hold_then_switch(first, second, noise=0.0, n_hold=750, n_after=250):
    """u (V) of a ramp to HOLD and a hold under `first`, then `second` from the switch."""
    pre = load_preset("pk4fyc2")
    pl = core.Plant(pre.plant, PlantOptions(noise_rms=noise), RATE, x0=10e-6, seed=3)
    ct = core.Controller(first, pre.model, RATE, 10e-6, pl.u0)
    xd = np.minimum(10e-6 + (HOLD - 10e-6) * np.arange(n_hold) / RATE, HOLD)
    a = core.run_closed_loop(pl, ct, xd, np.zeros(n_hold), np.zeros(n_hold))
    ct.retune(second, float(a.x[-1]), HOLD)
    b = core.run_closed_loop(pl, ct, np.full(n_after, HOLD), np.zeros(n_after), np.zeros(n_after))
    return a.u, b.u, b.x_true


@pytest.mark.parametrize("mode", ["reference", "law"])
@pytest.mark.parametrize("kind", ["smcpe-pid", "smcpe", "pi"])
def test_switching_a_closed_loop_to_the_open_kind_starts_from_the_voltage(kind, mode):
    first = default_gains(kind).with_(hysteresis_mode=mode)
    second = default_gains("open").with_(hysteresis_mode=mode)
    before, after, _ = hold_then_switch(first, second)
    # noise-free at a hold: the first output is the voltage it found, to rounding (before,
    # it stepped by what the feedback had corrected), and from there it moves at most
    # OPEN_OFFSET_RATE a tick
    assert abs(after[0] - before[-1]) < 1e-9, after[0] - before[-1]
    steps = np.abs(np.diff(np.concatenate([before[-1:], after])))
    assert steps.max() <= OPEN_OFFSET_RATE / RATE + 0.01, steps.max()


def test_the_open_kind_reaches_its_feedforward_at_the_offset_rate():
    pre = load_preset("pk4fyc2")
    pl = core.Plant(pre.plant, PlantOptions(), RATE, x0=10e-6)
    ct = core.Controller(default_gains("smcpe-pid"), pre.model, RATE, 10e-6, pl.u0)
    n = 750
    xd = np.minimum(10e-6 + (HOLD - 10e-6) * np.arange(n) / RATE, HOLD)
    a = core.run_closed_loop(pl, ct, xd, np.zeros(n), np.zeros(n))
    ct.retune(default_gains("open").with_(hysteresis_compensation=False), float(a.x[-1]), HOLD)
    ff = core.curve_inverse(pre.model.curve, HOLD, strict=False)
    offset = a.u[-1] - ff
    assert abs(offset) > 0.5                  # a hold the feedback had corrected
    ticks = int(np.ceil(abs(offset) / OPEN_OFFSET_RATE * RATE))
    b = core.run_closed_loop(pl, ct, np.full(ticks + 10, HOLD), np.zeros(ticks + 10),
                             np.zeros(ticks + 10))
    # a straight line from the voltage applied to the feedforward, then the feedforward
    want = ff + np.sign(offset) * np.maximum(abs(offset) - OPEN_OFFSET_RATE / RATE
                                             * np.arange(ticks + 10), 0.0)
    assert b.u == pytest.approx(want, abs=1e-9)


@pytest.mark.parametrize("kind", ["smcpe-pid", "pi"])
def test_a_round_trip_through_the_open_kind_at_a_hold_is_bumpless(kind):
    """Closed loop, a tick of the open kind (its offset still whole), a closed kind again:
    the output moves by less than 0.05 V a tick.  The PID surface restarts on the surface
    (before, it restarted with its integral at 0 and the switching term jumped by what the
    hold's residual error gave); PI's integrator takes the voltage.  (SMCPE's PD surface has
    no state to start from: it acts on the error it finds, so it is not among these.)"""
    pre = load_preset("pk4fyc2")
    pl = core.Plant(pre.plant, PlantOptions(), RATE, x0=10e-6, seed=3)
    ct = core.Controller(default_gains("smcpe-pid"), pre.model, RATE, 10e-6, pl.u0)
    n = 750
    xd = np.minimum(10e-6 + (HOLD - 10e-6) * np.arange(n) / RATE, HOLD)
    a = core.run_closed_loop(pl, ct, xd, np.zeros(n), np.zeros(n))
    assert abs(a.x[-1] - HOLD) > 10e-9          # an error for the restart to meet
    ct.retune(default_gains("open"), float(a.x[-1]), HOLD)
    o = core.run_closed_loop(pl, ct, np.full(1, HOLD), np.zeros(1), np.zeros(1))
    ct.retune(default_gains(kind), float(o.x[-1]), HOLD)
    c = core.run_closed_loop(pl, ct, np.full(100, HOLD), np.zeros(100), np.zeros(100))
    steps = np.abs(np.diff(np.concatenate([a.u[-1:], o.u, c.u])))
    assert steps.max() < 0.05, steps.max()
    if kind == "smcpe-pid":                    # and the stage stays (the plant's own creep)
        assert np.abs(c.x_true - a.x_true[-1]).max() < 10e-9
