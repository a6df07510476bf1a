"""The Prandtl-Ishlinskii plant: the stop/play operators' closed-form properties, the C plant
against pyref's, the dither test against Bouc-Wen, the file format and its refusals, and the
pk4fyc2-pi preset against the loop it was fitted to.  Figures print under pytest -s."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from piezod import core, references
from piezod.gains import default_gains
from piezod.offline import fit_pi, pyref
from piezod.params import (MAX_PI_OPERATORS, ModelParams, ParamError, PlantOptions,
                           PrandtlIshlinskii, load_model_file, load_preset)

RNG_SEED = 20240518


@pytest.fixture(scope="module")
def pi_preset():
    return load_preset("pk4fyc2-pi")


@pytest.fixture(scope="module")
def hy(pi_preset):
    return pi_preset.plant.hysteresis


def _piecewise(rng, n, lo=0.0, hi=150.0, step=2.0):
    """A random walk of voltages (V) with many reversals, in [lo, hi]."""
    return np.clip(np.cumsum(rng.normal(0.0, step, n)) + 0.5 * (lo + hi), lo, hi)


def _pi_h(hy: PrandtlIshlinskii, u: np.ndarray, z0=None) -> np.ndarray:
    """h (m) after each sample of u (V), from play states z0 (default virgin at u[0])."""
    z = pyref.play_states(hy.thresholds, u, z0)
    return hy.offset + (u[:, None] - z) @ np.asarray(hy.weights)


def _x(model: ModelParams, u, h):
    """The quasi-static position (m): curve(u) - h."""
    return model.curve(np.asarray(u)) - h


# ---------------------------------------------------------------- the operators

def test_stop_is_input_less_play_and_the_c_core_steps_the_same():
    rng = np.random.default_rng(RNG_SEED)
    hy = PrandtlIshlinskii(thresholds=(0.0, 0.7, 3.0, 11.0, 40.0),
                           weights=(1e-9, 2e-9, -1e-9, 4e-9, 3e-9), offset=1e-8)
    u = _piecewise(rng, 4000)
    z = np.full(5, u[0])                 # play, virgin at u[0]
    s = np.zeros(5)                      # stop, virgin: s = u - z = 0
    s_c = np.zeros(5)
    prev = u[0]
    for ui in u:
        z = np.array([pyref.play(zi, ui, r) for zi, r in zip(z, hy.thresholds)])
        s = np.array([pyref.stop(si, ui - prev, r) for si, r in zip(s, hy.thresholds)])
        h_c = core.pi_update(hy, s_c, float(ui - prev))
        prev = ui
        np.testing.assert_allclose(s, ui - z, rtol=0, atol=1e-12)
        np.testing.assert_allclose(s_c, s, rtol=0, atol=1e-12)
        assert h_c == pytest.approx(pyref.pi_h(hy, ui, z), abs=1e-20)
        assert np.all(np.abs(s) <= np.asarray(hy.thresholds) + 1e-12)


def test_the_play_operator_moves_only_beyond_its_threshold():
    # the closed form: z stays while |u - z| <= r, else trails u by exactly r
    assert pyref.play(10.0, 12.0, 3.0) == 10.0
    assert pyref.play(10.0, 14.0, 3.0) == 11.0
    assert pyref.play(10.0, 5.0, 3.0) == 8.0
    assert pyref.play(10.0, 10.0, 0.0) == 10.0 and pyref.play(10.0, 4.0, 0.0) == 4.0
    assert pyref.stop(0.0, 5.0, 3.0) == 3.0 and pyref.stop(3.0, -1.0, 3.0) == 2.0


def test_one_large_move_is_any_path_of_small_monotonic_steps(hy):
    u_big = np.array([0.0, 120.0, 30.0])
    u_small = np.concatenate([np.linspace(0, 120, 997), np.linspace(120, 30, 613)[1:]])
    assert _pi_h(hy, u_big)[-1] == pytest.approx(_pi_h(hy, u_small)[-1], abs=1e-18)


def test_return_point_memory(hy):
    # up to 110 V, down to 40 V (the reversal), a minor excursion inside [40, 110] that comes
    # back to 110 V: the state is the one at 110 V before, and going on follows the branch
    base = np.concatenate([np.linspace(0, 110, 300), np.linspace(110, 40, 200)[1:]])
    excursion = np.array([70.0, 55.0, 95.0, 60.0, 110.0])
    h_direct = _pi_h(hy, np.concatenate([base, np.linspace(40, 110, 50)[1:]]))[-1]
    with_exc = np.concatenate([base, excursion])
    h_back = _pi_h(hy, with_exc)[-1]
    assert h_back == pytest.approx(h_direct, abs=1e-18)
    # beyond the return point (110 V, where the descent began): the branch from 40 V
    # continues as though the excursion had not been
    on = np.linspace(110, 140, 30)[1:]
    direct = np.concatenate([base, np.linspace(40, 110, 50)[1:], on])
    np.testing.assert_allclose(_pi_h(hy, np.concatenate([with_exc, on]))[-len(on):],
                               _pi_h(hy, direct)[-len(on):], rtol=0, atol=1e-18)
    # while the excursion itself did change h (it is a minor loop, not a no-op)
    assert np.ptp(_pi_h(hy, with_exc)[-len(excursion):]) > 1e-7


def test_wiping_out(hy):
    # two histories with different minor loops inside [20, 130] V; once the input goes past
    # the largest maximum (130 V) both states are the same: only the dominant extrema remain
    a = np.array([0.0, 130.0, 20.0, 100.0, 50.0, 90.0, 60.0])
    b = np.array([0.0, 130.0, 20.0, 70.0, 30.0, 125.0, 90.0, 110.0, 35.0])
    za = pyref.play_states(hy.thresholds, np.concatenate([a, [140.0]]))[-1]
    zb = pyref.play_states(hy.thresholds, np.concatenate([b, [140.0]]))[-1]
    np.testing.assert_allclose(za, zb, rtol=0, atol=1e-12)
    # and below the smallest minimum as well
    za = pyref.play_states(hy.thresholds, np.concatenate([a, [140.0, 5.0]]))[-1]
    zb = pyref.play_states(hy.thresholds, np.concatenate([b, [140.0, 5.0]]))[-1]
    np.testing.assert_allclose(za, zb, rtol=0, atol=1e-12)


def test_branches_are_monotone(pi_preset, hy):
    # from any state, a monotonic move gives a strictly monotonic quasi-static position
    rng = np.random.default_rng(RNG_SEED + 1)
    hist = np.concatenate([_piecewise(rng, 300, step=20.0), [80.0]])
    z0 = pyref.play_states(hy.thresholds, hist)[-1]
    for target in (0.0, 150.0, hist[-1] + 3.0, hist[-1] - 3.0):
        u = np.linspace(hist[-1], target, 2000)[1:]
        x = _x(pi_preset.plant, u, _pi_h(hy, u, z0))
        d = np.diff(x) * np.sign(target - hist[-1])
        assert np.all(d > 0), f"not monotone towards {target} V"


def test_minor_loops_between_the_same_extrema_are_congruent(pi_preset, hy):
    # the same input cycle 60 <-> 90 V after two different histories: the loops are the
    # same shape, shifted in x only (congruency, Mayergoyz)
    cycle = np.concatenate([np.linspace(60, 90, 121), np.linspace(90, 60, 121)[1:]])
    loops = []
    for hist in (np.array([0.0, 150.0, 60.0]), np.array([0.0, 110.0, 25.0, 60.0])):
        u = np.concatenate([hist, cycle, cycle])
        x = _x(pi_preset.plant, u, _pi_h(hy, u))
        loops.append(x[-len(cycle):])
    shape = [lp - lp[0] for lp in loops]
    np.testing.assert_allclose(shape[0], shape[1], rtol=0, atol=1e-15)
    print(f"\nminor loops 60-90 V after two histories: shifted by "
          f"{(loops[0][0] - loops[1][0]) * 1e9:.1f} nm, same shape to "
          f"{np.max(np.abs(shape[0] - shape[1])) * 1e15:.2g} fm")
    assert abs(loops[0][0] - loops[1][0]) > 1e-9     # they are distinct loops


# ---------------------------------------------------------------- C plant against pyref

OPTIONS = {
    "plain": PlantOptions(noise_rms=2e-9),
    "substeps-creep-force": PlantOptions(noise_rms=2e-9, substeps=3, creep_gain=0.05,
                                         creep_tau=0.3, p_const=1e-4, p_amp=2e-4, p_freq=7.0),
    "delays": PlantOptions(noise_rms=2e-9, delay_ticks=1, actuator_delay=0.4, sensor_delay=1.8),
}


@pytest.mark.parametrize("name", list(OPTIONS))
def test_open_loop_c_plant_matches_pyref(pi_preset, name):
    opts, rate = OPTIONS[name], 2000.0
    u = _piecewise(np.random.default_rng(RNG_SEED + 2), 3000, step=1.5)
    pl = core.Plant(pi_preset.plant, opts, rate, u0=float(u[0]), seed=5)
    xm, xt, h = core.run_open_loop(pl, u)
    ppl = pyref.PyPlant(pi_preset.plant, opts, rate, u0=float(u[0]), seed=5)
    pxm, pxt, ph = [], [], []
    for ui in u:
        pxm.append(ppl.measure())
        pxt.append(ppl.x)
        ph.append(ppl.h)
        ppl.step(float(ui))
    np.testing.assert_allclose(xt, pxt, rtol=0, atol=1e-12)
    np.testing.assert_allclose(xm, pxm, rtol=0, atol=1e-12)
    np.testing.assert_allclose(h, ph, rtol=0, atol=1e-14)
    assert pl.h == pytest.approx(ppl.h, abs=1e-14)
    assert np.ptp(h) > 2e-6           # the loop was exercised


@pytest.mark.parametrize("name", list(OPTIONS))
def test_closed_loop_on_the_pi_plant_matches_pyref(pi_preset, name):
    opts, rate = OPTIONS[name], 2000.0
    t, xd, xd1, xd2 = references.make("sine").sample(rate)
    xd, xd1, xd2 = xd[:3000], xd1[:3000], xd2[:3000]
    cp = default_gains("smcpe-pid").with_(sensor_delay=opts.sensor_delay / rate,
                                          actuator_delay=opts.total_actuator_delay / rate)
    pl = core.Plant(pi_preset.plant, opts, rate, x0=xd[0], seed=7)
    ct = core.Controller(cp, pi_preset.model, rate, xd[0], pl.u0)
    tr = core.run_closed_loop(pl, ct, xd, xd1, xd2)
    ppl = pyref.PyPlant(pi_preset.plant, opts, rate, u0=pl.u0, seed=7)
    pct = pyref.PyController(cp, pi_preset.model, rate, xd[0], ppl.u)
    out = pyref.run(ppl, pct, xd, xd1, xd2)
    np.testing.assert_allclose(tr.x_true, out["x_true"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(tr.x, out["x"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(tr.u, out["u"], rtol=0, atol=1e-6)
    assert pl.h == pytest.approx(ppl.h, abs=1e-14)


def test_the_virgin_plant_rests_where_asked(pi_preset):
    for x0 in (0.0, 19e-6, 35e-6):
        for opts in (PlantOptions(), OPTIONS["substeps-creep-force"]):
            pl = core.Plant(pi_preset.plant, opts, 1000.0, x0=x0)
            assert pl.x == pytest.approx(x0, abs=1e-15)
            assert pl.h == pi_preset.plant.hysteresis.offset
            assert core.rest_position(pi_preset.plant, pl.u0, opts) == pytest.approx(x0, abs=1e-15)
    # an offset moves the rest by itself
    m = dataclasses.replace(pi_preset.plant, hysteresis=dataclasses.replace(
        pi_preset.plant.hysteresis, offset=1e-7))
    pl = core.Plant(m, PlantOptions(), 1000.0, u0=75.0)
    assert pl.x == pytest.approx(m.curve(75.0) - 1e-7, abs=1e-15) and pl.h == 1e-7


# ---------------------------------------------------------------- the dither test

def _dithered_width(model: ModelParams, rate=10000.0, ticks=5000, rms=0.2, mid=75.0):
    """The loop's width at mid (V), h_ascending - h_descending (m), before and after
    `ticks` of Gaussian dither of `rms` V around mid on each branch."""
    out = {}
    for branch, path in (("up", [0.0, mid]), ("down", [0.0, 150.0, mid])):
        u = np.concatenate([np.linspace(a, b, int(abs(b - a) / 0.05) + 1)[1:]
                            for a, b in zip(path[:-1], path[1:])])
        pl = core.Plant(model, PlantOptions(), rate, u0=0.0)
        core.run_open_loop(pl, u)
        before = pl.h
        dither = mid + rms * np.random.default_rng(RNG_SEED + 3).standard_normal(ticks)
        core.run_open_loop(pl, np.concatenate([dither, [mid]]))
        out[branch] = (before, pl.h)
    return (out["up"][0] - out["down"][0], out["up"][1] - out["down"][1], out)


def test_dither_keeps_the_pi_loop_and_collapses_bouc_wen(pi_preset):
    bw = load_preset("pk4fyc2").plant
    w_pi0, w_pi1, pi = _dithered_width(pi_preset.plant)
    w_bw0, w_bw1, b = _dithered_width(bw)
    print("\n5000 ticks of 0.2 V RMS dither at 75 V (10 kHz), loop width h_up - h_down:")
    print(f"  Prandtl-Ishlinskii (pk4fyc2-pi): {w_pi0 * 1e6:.4f} um -> {w_pi1 * 1e6:.4f} um "
          f"({100 * w_pi1 / w_pi0:.2f} %); h up {pi['up'][0] * 1e6:.4f} -> "
          f"{pi['up'][1] * 1e6:.4f} um")
    print(f"  Bouc-Wen (pk4fyc2):              {w_bw0 * 1e6:.4f} um -> {w_bw1 * 1e6:.4f} um "
          f"({100 * w_bw1 / w_bw0:.2f} %); h up {b['up'][0] * 1e6:.4f} -> "
          f"{b['up'][1] * 1e6:.4f} um")
    # the two loops start alike (the PI was fitted to the Bouc-Wen major loop)
    assert w_pi0 == pytest.approx(w_bw0, rel=0.02) and w_pi0 > 4e-6
    assert w_pi1 >= 0.9 * w_pi0
    assert w_bw1 <= 0.1 * w_bw0
    # what the PI loop loses is no forgetting: the dither's own extremes are its newest
    # reversal points (remembered, as return-point memory has it), so each branch ends
    # on a short branch back from one, at most the steepest rise of h (the weights' sum)
    # times the dither's peak
    peak = np.max(np.abs(0.2 * np.random.default_rng(RNG_SEED + 3).standard_normal(5000)))
    assert w_pi0 - w_pi1 <= 2 * pi_preset.plant.hysteresis.steepest() * peak


# ---------------------------------------------------------------- the file format

PI_TOML = """
[plant]
m = "0.15445 kg"
b = "59.751 N s/m"
k = "294.31 N/m"

[plant.curve]
p1 = "1.95678e-13 m/V^3"
p2 = "-1.086246e-9 m/V^2"
p3 = "4.49442e-7 m/V"
p4 = "-2.6e-6 m"
u_min = "0 V"
u_max = "150 V"

[plant.hysteresis]
kind = "prandtl-ishlinskii"
offset = "0 m"
thresholds = ["1 V", "10 V", "40 V"]
weights = ["2e-8 m/V", "3e-8 nm/V", "50 nm/V"]

[model]
m = "0.1343 kg"
b = "67.899 N s/m"
k = "262.78 N/m"

[model.curve]
p1 = "1.95678e-13 m/V^3"
p2 = "-1.086246e-9 m/V^2"
p3 = "4.49442e-7 m/V"
p4 = "-2.6e-6 m"
u_min = "0 V"
u_max = "150 V"

[model.hysteresis]
n = 1
alpha = 0.391
beta = "0.0252 1/V"
gamma = "0.0183 1/V"
d = "2.5667e-7 m/V"
"""


def _load(tmp_path, text):
    p = tmp_path / "m.toml"
    p.write_text(text)
    return load_model_file(p)


def test_a_pi_plant_loads_in_si(tmp_path):
    pre = _load(tmp_path, PI_TOML)
    hy = pre.plant.hysteresis
    assert isinstance(hy, PrandtlIshlinskii) and hy.kind == "prandtl-ishlinskii"
    assert hy.thresholds == (1.0, 10.0, 40.0)
    assert hy.weights == pytest.approx((2e-8, 3e-17, 5e-8))
    assert pre.model.bouc_wen and not pre.plant.bouc_wen
    # "bouc-wen" may be named, and a file without a kind is Bouc-Wen as before
    bw = PI_TOML.replace('kind = "prandtl-ishlinskii"', 'kind = "bouc-wen"')
    bw = bw.split("[plant.hysteresis]")[0] + "[plant.hysteresis]\nkind = \"bouc-wen\"\nn = 1\nalpha = 0.45\n" \
        "beta = \"0.0225 1/V\"\ngamma = \"0.0215 1/V\"\nd = \"2.5667e-7 m/V\"\n[model]" + \
        bw.split("[model]", 1)[1]
    assert _load(tmp_path, bw).plant.hysteresis == load_preset("pk4fyc2").plant.hysteresis


BAD = [
    ('kind = "prandtl-ishlinskii"', 'kind = "preisach"', r"plant\.hysteresis\.kind must be one of"),
    ('thresholds = ["1 V", "10 V", "40 V"]', 'thresholds = ["1 V", "10", "40 V"]',
     r"plant\.hysteresis\.thresholds\[1\]: missing unit"),
    ('thresholds = ["1 V", "10 V", "40 V"]', 'thresholds = ["1 V", "40 V", "10 V"]',
     r"plant\.hysteresis\.thresholds must be strictly ascending"),
    ('thresholds = ["1 V", "10 V", "40 V"]', 'thresholds = ["-1 V", "10 V", "40 V"]',
     r"plant\.hysteresis\.thresholds\[0\] must be finite and >= 0"),
    ('thresholds = ["1 V", "10 V", "40 V"]', 'thresholds = "1 V"',
     r"plant\.hysteresis\.thresholds must be an array"),
    ('weights = ["2e-8 m/V", "3e-8 nm/V", "50 nm/V"]', 'weights = ["2e-8 m/V", "3e-8 m/V"]',
     r"plant\.hysteresis\.weights: one per threshold \(3\), got 2"),
    ('weights = ["2e-8 m/V", "3e-8 nm/V", "50 nm/V"]', 'weights = ["2e-8 m/V", "1e400 m/V", "0 m/V"]',
     r"plant\.hysteresis\.weights\[1\]: value is not finite"),
    ('weights = ["2e-8 m/V", "3e-8 nm/V", "50 nm/V"]', 'weights = ["2e-8 m/V", "1e-7 m/V", "5e-8 m/V"]',
     r"plant\.hysteresis\.weights: the loop is not monotonic"),
    ('weights = ["2e-8 m/V", "3e-8 nm/V", "50 nm/V"]', 'wieghts = ["2e-8 m/V"]',
     r"unknown key plant\.hysteresis\.wieghts \(did you mean 'weights'\?\)"),
    ('offset = "0 m"', 'offset = "0 V"', r"plant\.hysteresis\.offset: unit 'V' is not one of"),
    ('offset = "0 m"', 'alpha = 0.4', r"unknown key plant\.hysteresis\.alpha"),
]


@pytest.mark.parametrize("old,new,pattern", BAD)
def test_bad_pi_tables_are_refused_naming_the_key(tmp_path, old, new, pattern):
    assert old in PI_TOML
    with pytest.raises(ParamError, match=pattern):
        _load(tmp_path, PI_TOML.replace(old, new))


def test_too_many_operators_are_refused(tmp_path):
    n = MAX_PI_OPERATORS + 1
    r = ", ".join(f'"{i} V"' for i in range(n))
    w = ", ".join('"1e-10 m/V"' for _ in range(n))
    text = PI_TOML.replace('thresholds = ["1 V", "10 V", "40 V"]', f"thresholds = [{r}]") \
        .replace('weights = ["2e-8 m/V", "3e-8 nm/V", "50 nm/V"]', f"weights = [{w}]")
    with pytest.raises(ParamError, match=rf"plant\.hysteresis\.thresholds: 1 to {MAX_PI_OPERATORS}"):
        _load(tmp_path, text)


def test_the_controller_refuses_a_pi_model(tmp_path, pi_preset):
    # as the preset's [model] ...
    pi_model = PI_TOML.split("[model]")[0] + "[model]" + PI_TOML.split("[plant]", 1)[1] \
        .split("[model]")[0].replace("plant.", "model.")
    with pytest.raises(ParamError, match=r"model\.hysteresis\.kind: the controller's nominal "
                                         r"model must be Bouc-Wen"):
        _load(tmp_path, pi_model)
    # ... as a file with only a PI [plant] (which the controller would take as its model) ...
    with pytest.raises(ParamError, match=r"needs a \[model\] table with a Bouc-Wen"):
        _load(tmp_path, PI_TOML.split("[model]")[0])
    # ... and handed to the controller directly
    with pytest.raises(ParamError, match=r"the controller's nominal model must be Bouc-Wen"):
        core.Controller(default_gains("smcpe-pid"), pi_preset.plant, 1000.0, 0.0, 0.0)


def test_the_c_core_refuses_what_python_would(pi_preset):
    bad = dataclasses.replace(pi_preset.plant, hysteresis=PrandtlIshlinskii(
        thresholds=(5.0, 1.0), weights=(1e-9, 1e-9)))
    with pytest.raises(core.CoreError, match="plant parameters"):
        core.Plant(bad, PlantOptions(), 1000.0, u0=0.0)


# ---------------------------------------------------------------- the preset

def test_the_preset_reproduces_pk4fyc2s_major_loop(pi_preset):
    pk4 = load_preset("pk4fyc2")
    dev = fit_pi.loop_deviation(pi_preset.plant, pk4.plant)
    u, x, h = fit_pi.major_loop(pi_preset.plant)
    print(f"\npk4fyc2-pi's major loop 0-150 V against pk4fyc2's: max deviation {dev * 1e9:.2f} nm "
          f"(tolerance {fit_pi.TOLERANCE * 1e9:g} nm) on a loop {np.ptp(x) * 1e6:.2f} um tall, "
          f"h {h.min() * 1e6:.3f} to {h.max() * 1e6:.3f} um")
    assert dev <= fit_pi.TOLERANCE
    # the rest is pk4fyc2's: the plant's dynamics and curve, and the controller's model
    for key in ("m", "b", "k", "curve"):
        assert getattr(pi_preset.plant, key) == getattr(pk4.plant, key)
    for key in ("m", "b", "k", "curve", "hysteresis"):
        assert getattr(pi_preset.model, key) == getattr(pk4.model, key)
    hy = pi_preset.plant.hysteresis
    assert len(hy.thresholds) == fit_pi.OPERATORS and min(hy.weights) >= 0.0


def test_a_fresh_fit_gives_the_stored_preset(pi_preset):
    hy = fit_pi.fit_pi(load_preset("pk4fyc2").plant)
    stored = pi_preset.plant.hysteresis
    assert hy.thresholds == stored.thresholds
    np.testing.assert_allclose(hy.weights, stored.weights, rtol=1e-6, atol=1e-16)
