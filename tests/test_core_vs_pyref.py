"""Whole trajectories of the C core against the independent pure-Python implementation."""

import numpy as np
import pytest

from piezod import core, references
from piezod.core.model import lib
from piezod.offline import pyref
from piezod.gains import default_gains
from piezod.params import PlantOptions


@pytest.mark.parametrize("kind", ["open", "pi", "smcpe", "smcpe-pid"])
@pytest.mark.parametrize("ref", ["ramp", "sine"])
@pytest.mark.parametrize("delay", [0, 1])   # 0: the plant's step without its delay line
@pytest.mark.parametrize("isa", ["auto", "baseline"])   # the runner's two builds
def test_closed_loop_trajectory_matches_python(pk4, kind, ref, delay, isa):
    rate = 2000.0
    r = references.make(ref)
    t, xd, xd1, xd2 = r.sample(rate)
    sl = slice(0, 3000)  # 1.5 s
    xd, xd1, xd2 = xd[sl], xd1[sl], xd2[sl]
    # no DAC quantum here: a 1e-12 V difference could flip a code and fork the runs
    opts = PlantOptions(noise_rms=2e-9, delay_ticks=delay)
    cp = default_gains(kind)
    pl = core.Plant(pk4.plant, opts, rate, x0=xd[0], seed=7)
    ct = core.Controller(cp, pk4.model, rate, xd[0], pl.u0)
    tr = core.run_closed_loop(pl, ct, xd, xd1, xd2, isa=isa)

    ppl = pyref.PyPlant(pk4.plant, opts, rate, u0=pl.u0, seed=7)
    pct = pyref.PyController(cp, pk4.model, rate, xd[0], ppl.u)
    out = pyref.run(ppl, pct, xd, xd1, xd2)
    # positions to 1 pm, voltages to 1 uV over 3000 ticks of noisy closed loop
    _assert_traces_agree(tr, out)
    # the plant draws its noise 64 samples ahead (3000 is not a multiple): the stream goes
    # on where the run stopped
    assert pl.measure() == pytest.approx(ppl.measure(), abs=1e-12)


@pytest.mark.parametrize("kind", ["open", "smcpe", "smcpe-pid"])
@pytest.mark.parametrize("variant", ["reference", "accel", "both"])
def test_hysteresis_mode_and_accel_filter_match_python(pk4, kind, variant):
    """hysteresis_mode = "reference" (h along the model's inverse of the reference) and
    accel_filter_hz (the law's x'' from a second filter), each and together, in C and pyref."""
    rate = 2000.0
    t, xd, xd1, xd2 = references.make("ramp").sample(rate)
    xd, xd1, xd2 = xd[:3000], xd1[:3000], xd2[:3000]
    opts = PlantOptions(noise_rms=2e-9)
    kw = {"reference": {"hysteresis_mode": "reference"}, "accel": {"accel_filter_hz": 20.0},
          "both": {"hysteresis_mode": "reference", "accel_filter_hz": 20.0}}[variant]
    cp = default_gains(kind).with_(**kw)
    pl = core.Plant(pk4.plant, opts, rate, x0=xd[0], seed=7)
    ct = core.Controller(cp, pk4.model, rate, xd[0], pl.u0)
    tr = core.run_closed_loop(pl, ct, xd, xd1, xd2)
    ppl = pyref.PyPlant(pk4.plant, opts, rate, u0=pl.u0, seed=7)
    pct = pyref.PyController(cp, pk4.model, rate, xd[0], ppl.u)
    out = pyref.run(ppl, pct, xd, xd1, xd2)
    _assert_traces_agree(tr, out)


# the plant's delays, ticks: (delay_ticks, actuator_delay, sensor_delay)
DELAYS = {
    "int2": (2, 0.0, 0.0),
    "act0.4": (0, 0.4, 0.0),
    "act1.4": (0, 1.4, 0.0),
    "sens1.8": (0, 0.0, 1.8),
    "all": (1, 0.4, 1.8),
}


def _closed_loop_pair(model_preset, kind, ref, delays, predictor, isa="auto", n=3000,
                      rate=2000.0):
    """The same delayed closed loop in C and in pyref, the controller told the plant's
    delays; (C trace, pyref signals, C plant, pyref plant)."""
    dt, ad, sd = delays
    t, xd, xd1, xd2 = references.make(ref).sample(rate)
    xd, xd1, xd2 = xd[:n], xd1[:n], xd2[:n]
    opts = PlantOptions(noise_rms=2e-9, delay_ticks=dt, actuator_delay=ad, sensor_delay=sd)
    cp = default_gains(kind).with_(sensor_delay=sd / rate,
                                   actuator_delay=opts.total_actuator_delay / rate,
                                   predictor=predictor)
    pl = core.Plant(model_preset.plant, opts, rate, x0=xd[0], seed=7)
    ct = core.Controller(cp, model_preset.model, rate, xd[0], pl.u0)
    tr = core.run_closed_loop(pl, ct, xd, xd1, xd2, isa=isa)
    ppl = pyref.PyPlant(model_preset.plant, opts, rate, u0=pl.u0, seed=7)
    pct = pyref.PyController(cp, model_preset.model, rate, xd[0], ppl.u)
    out = pyref.run(ppl, pct, xd, xd1, xd2)
    return tr, out, pl, ppl


def _assert_traces_agree(tr, out):
    """C and pyref agree: positions to 1 pm, voltages to 1 uV, s to 1 nm/s, p_est to 1e-6."""
    np.testing.assert_allclose(tr.x, out["x"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(tr.x_true, out["x_true"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(tr.u, out["u"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(tr.e, out["e"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(tr.h, out["h"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(tr.s, out["s"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(tr.p_est, out["p_est"], rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("kind", ["open", "pi", "smcpe-pid"])
@pytest.mark.parametrize("delays", list(DELAYS), ids=list(DELAYS))
@pytest.mark.parametrize("predictor", [True, False], ids=["predict", "no-predict"])
def test_delayed_closed_loop_matches_python(pk4, kind, delays, predictor):
    """Fractional actuator delay (two exact steps a tick), sensor delay (Hermite between
    past ticks) and the controller told both, with its predictor on and off."""
    tr, out, pl, ppl = _closed_loop_pair(pk4, kind, "sine", DELAYS[delays], predictor)
    _assert_traces_agree(tr, out)
    assert pl.measure() == pytest.approx(ppl.measure(), abs=1e-12)


@pytest.mark.parametrize("delays", list(DELAYS), ids=list(DELAYS))
@pytest.mark.parametrize("isa", ["auto", "baseline"])
def test_delayed_smcpe_with_its_predictor_matches_python(pk4, delays, isa):
    # (without its predictor the delayed smcpe loop chatters at its switching gain, and the
    # two implementations' rounding differences grow past the voltage tolerance)
    tr, out, _, _ = _closed_loop_pair(pk4, "smcpe", "ramp", DELAYS[delays], True, isa=isa)
    _assert_traces_agree(tr, out)


def test_predictor_changes_the_delayed_run(pk4):
    """The comparisons above are not of two runs that ignore the delays: with them told the
    predictor moves the law's voltages, in C and in pyref alike."""
    on, on_py, _, _ = _closed_loop_pair(pk4, "smcpe-pid", "sine", DELAYS["all"], True)
    off, off_py, _, _ = _closed_loop_pair(pk4, "smcpe-pid", "sine", DELAYS["all"], False)
    assert np.max(np.abs(on.u - off.u)) > 1e-3
    assert np.max(np.abs(on_py["u"] - off_py["u"])) > 1e-3


@pytest.mark.parametrize("kind", ["pi", "smcpe-pid"])
def test_controller_with_measured_ages_matches_python(pk4, kind):
    """pz_ctrl_set_age: each sample's own age stands for sensor_delay in its step (a loop
    that knows its samples' instants); ages from 0 to 3 ticks, some steps without one."""
    rate = 2000.0
    t, xd, xd1, xd2 = references.make("sine").sample(rate)
    n = 2000
    xd, xd1, xd2 = xd[:n], xd1[:n], xd2[:n]
    opts = PlantOptions(noise_rms=2e-9, delay_ticks=1, sensor_delay=1.3)
    cp = default_gains(kind).with_(sensor_delay=1.3 / rate, actuator_delay=1.0 / rate)
    pl = core.Plant(pk4.plant, opts, rate, x0=xd[0], seed=11)
    x = core.run_closed_loop(pl, core.Controller(cp, pk4.model, rate, xd[0], pl.u0),
                             xd, xd1, xd2).x
    rng = np.random.default_rng(1)
    ages = rng.uniform(0.0, 3.0 / rate, n)
    ages[::7] = np.nan            # no age given: the step takes sensor_delay
    ct = core.Controller(cp, pk4.model, rate, xd[0], pl.u0)
    pct = pyref.PyController(cp, pk4.model, rate, xd[0], pl.u0)
    u_c, u_py, e_c, e_py = [], [], [], []
    for i in range(n):
        if not np.isnan(ages[i]):
            lib.pz_ctrl_set_age(ct.struct, ages[i])
            pct.set_age(ages[i])
        u_c.append(ct.step(x[i], xd[i], xd1[i], xd2[i]))
        u_py.append(pct.step(x[i], xd[i], xd1[i], xd2[i]))
        e_c.append(ct.struct.e)
        e_py.append(pct.e)
        assert ct.struct.x_pred == pytest.approx(pct.x_pred, abs=1e-12)
    np.testing.assert_allclose(u_c, u_py, rtol=0, atol=1e-6)
    np.testing.assert_allclose(e_c, e_py, rtol=0, atol=1e-12)


@pytest.mark.parametrize("delays", [(0, 0.0, 0.0), (0, 0.4, 0.0), (2, 0.7, 0.0), (0, 0.0, 1.8),
                                    (1, 0.4, 2.5)], ids=str)
def test_open_loop_plant_matches_python(paper, delays):
    rate = 1000.0
    u = 75 + 65 * np.sin(2 * np.pi * 0.2 * np.arange(3000) / rate - np.pi / 2)
    dt, ad, sd = delays
    opts = PlantOptions(noise_rms=5e-9, sensor_lsb=1e-9, creep_gain=0.05, creep_tau=0.5,
                        p_const=1e-4, p_amp=2e-4, p_freq=3.0, delay_ticks=dt,
                        actuator_delay=ad, sensor_delay=sd)
    x0 = paper.plant.curve(10.0) * 1.05 + 1e-4 / 262.78
    pl = core.Plant(paper.plant, opts, rate, x0=x0, seed=3)
    assert pl.u0 == pytest.approx(10.0, abs=1e-9)
    xm, xt, h = core.run_open_loop(pl, u)
    ppl = pyref.PyPlant(paper.plant, opts, rate, u0=pl.u0, seed=3)
    got = []
    for ui in u:
        got.append((ppl.measure(), ppl.x, ppl.h))
        ppl.step(ui)
    got = np.array(got)
    np.testing.assert_allclose(xm, got[:, 0], atol=1e-13, rtol=0)
    np.testing.assert_allclose(xt, got[:, 1], atol=1e-13, rtol=0)
    np.testing.assert_allclose(h, got[:, 2], atol=1e-15, rtol=0)


def test_a_retuned_controller_runs_as_one_built_with_the_new_gains(pk4):
    # the law keeps 1/delta and delta/lambda2 beside its parameters: a retune must renew
    # them.  Retuned at rest before the first tick, a controller is the one built with the
    # new gains, tick for tick; with the old gains the run differs.
    import dataclasses

    rate = 2000.0
    t, xd, xd1, xd2 = references.make("sine").sample(rate)
    g = default_gains("smcpe-pid")
    g2 = dataclasses.replace(g, delta=0.5 * g.delta, lambda2=2.0 * g.lambda2)
    runs = {}
    for name, first, then in (("retuned", g, g2), ("built", g2, None), ("old", g, None)):
        pl = core.Plant(pk4.plant, PlantOptions(noise_rms=2e-9), rate, x0=xd[0], seed=5)
        ct = core.Controller(first, pk4.model, rate, xd[0], pl.u0)
        if then is not None:
            ct.retune(then, xd[0], xd[0])
        runs[name] = core.run_closed_loop(pl, ct, xd, xd1, xd2)
    np.testing.assert_array_equal(runs["retuned"].u, runs["built"].u)
    np.testing.assert_array_equal(runs["retuned"].s, runs["built"].s)
    assert np.max(np.abs(runs["old"].u - runs["built"].u)) > 1e-3


def test_runs_write_into_the_callers_arrays_or_refuse_them(pk4):
    rate = 2000.0
    t, xd, xd1, xd2 = references.make("ramp").sample(rate)
    xd, xd1, xd2 = xd[:2000], xd1[:2000], xd2[:2000]
    g = default_gains("smcpe-pid")

    def pair():
        pl = core.Plant(pk4.plant, PlantOptions(noise_rms=2e-9), rate, x0=xd[0], seed=2)
        return pl, core.Controller(g, pk4.model, rate, xd[0], pl.u0)

    fresh = core.run_closed_loop(*pair(), xd, xd1, xd2)
    out = np.full((len(core.TRACE_SIGNALS), 2000), np.nan)
    reused = core.run_closed_loop(*pair(), xd, xd1, xd2, out=out)
    for k in core.TRACE_SIGNALS:
        np.testing.assert_array_equal(getattr(reused, k), getattr(fresh, k))
    np.testing.assert_array_equal(out[core.TRACE_SIGNALS.index("u")], fresh.u)
    pl, ct = pair()
    for bad in (np.empty((7, 1999)), np.empty((7, 2000), dtype=np.float32),
                np.empty((2000, 7)).T, np.empty((7, 2000))[::-1], [[0.0]]):
        with pytest.raises(ValueError, match="out must be a writeable C-contiguous float64"):
            core.run_closed_loop(pl, ct, xd, xd1, xd2, out=bad)
    assert pl.t == 0.0 and ct.u == pl.u0          # a refused array changes nothing
    xm, xt, h = core.run_open_loop(pl, np.full(100, pl.u0), out=np.empty((3, 100)))
    assert xt.shape == (100,) and np.all(np.isfinite(xm))
    with pytest.raises(ValueError, match=r"shape \(3, 100\)"):
        core.run_open_loop(pl, np.full(100, pl.u0), out=np.empty((7, 100)))


def test_the_runners_two_builds_agree_but_for_rounding(pk4):
    """pz_run takes its AVX2 + FMA build where the CPU has them; FMA rounds once where a
    multiply and an add round twice, so the two builds' closed loops agree to rounding, not
    bit for bit.  A name that is neither build is refused before anything runs."""
    assert core.run_isa() in ("avx2+fma", "baseline")
    rate = 10000.0
    t, xd, xd1, xd2 = references.make("sine").sample(rate)
    xd, xd1, xd2 = xd[:20000], xd1[:20000], xd2[:20000]
    g = default_gains("smcpe-pid")
    runs = {}
    for isa in ("auto", "baseline"):
        pl = core.Plant(pk4.plant, PlantOptions(noise_rms=2e-9), rate, x0=xd[0], seed=4)
        ct = core.Controller(g, pk4.model, rate, xd[0], pl.u0)
        runs[isa] = core.run_closed_loop(pl, ct, xd, xd1, xd2, isa=isa)
    a, b = runs["auto"], runs["baseline"]
    np.testing.assert_allclose(a.x_true, b.x_true, rtol=0, atol=1e-15)
    np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-7)
    np.testing.assert_allclose(a.h, b.h, rtol=0, atol=1e-15)
    if core.run_isa() == "avx2+fma":    # then "auto" did take the other build: its bits differ
        assert not np.array_equal(a.u, b.u)
    pl = core.Plant(pk4.plant, PlantOptions(noise_rms=2e-9), rate, x0=xd[0], seed=4)
    ct = core.Controller(g, pk4.model, rate, xd[0], pl.u0)
    refused = r"isa must be one of \['auto', 'baseline'\] \(got 'avx512'\)"
    with pytest.raises(ValueError, match=refused):
        core.run_closed_loop(pl, ct, xd, xd1, xd2, isa="avx512")
    assert pl.t == 0.0 and ct.u == pl.u0
