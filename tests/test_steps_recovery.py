"""Steps and saturation recovery (issue 18, parts 4 and 5): the step references, their
metrics, and what the reaching rate beyond the boundary layer (`reach`) buys.

The figures docs/controller.md quotes are printed under `pytest -s`."""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezod import core, references
from piezod.gains import default_gains
from piezod.metrics import recovery_metrics, step_metrics
from piezod.offline import pyref
from piezod.offline.simulate import simulate
from piezod.params import PlantOptions, load_preset
from piezod.trajectory import Limits, TrajectoryError, validate

RATE = 1000.0


# ---------------------------------------------------------------- the references
def test_a_step_reference_steps_each_way_at_its_edges():
    ref = references.make("step-1um")
    t, x, v, a = ref.sample(RATE)
    assert ref.duration == pytest.approx(0.85)
    (t0, lo, hi), (t1, hi2, lo2) = ref.edges()
    assert (t0, t1) == (pytest.approx(0.05), pytest.approx(0.45))
    assert (hi - lo) * ref.d == pytest.approx(1e-6) and (hi2, lo2) == (hi, lo)
    i0, i1 = int(round(t0 * RATE)), int(round(t1 * RATE))
    assert x[i0] - x[i0 - 1] == pytest.approx(1e-6)          # ideal: one tick
    assert x[i1] - x[i1 - 1] == pytest.approx(-1e-6)
    assert not v.any() and not a.any()
    assert x[0] == pytest.approx(75.0 * ref.d) and x[-1] == pytest.approx(x[0])


def test_a_step_with_a_rise_time_has_consistent_derivatives_and_bounds():
    ref = references.Step(height=40.0, rise=0.02)
    t, x, v, a = ref.sample(10_000.0)
    h = 40.0 * ref.d
    np.testing.assert_allclose(np.gradient(x, t), v, atol=2e-3 * np.abs(v).max())
    np.testing.assert_allclose(np.gradient(v, t), a, atol=2e-2 * np.abs(a).max())
    assert np.abs(v).max() == pytest.approx(1.875 * h / 0.02, rel=1e-3)
    assert np.abs(a).max() == pytest.approx(5.7735 * h / 0.02**2, rel=1e-3)


def test_step_fields_are_checked_before_anything_is_made():
    with pytest.raises(references.ReferenceError, match="rise"):
        references.Step(rise=0.5, hold=0.4)
    with pytest.raises(references.ReferenceError, match="hold"):
        references.build("step-1um", {"hold": math.inf}, RATE, 10**6)
    ref = references.build("step-10um", {"height": -20.0, "at": 0.1}, RATE, 10**6)
    assert ref.edges()[0] == (0.1, 75.0, 55.0)


def test_a_trajectory_whose_positions_step_beyond_the_speed_limit_is_refused():
    """x' and x'' given as 0 do not make a jump in x legal: the envelope would only cut it."""
    lim = Limits()
    n = 100
    x = np.full(n, 10e-6)
    x[50:] += 2 * lim.v_max / RATE                 # twice what a tick may move
    zero = np.zeros(n)
    with pytest.raises(TrajectoryError, match=r"sample 50 .*than a tick allows at the velocity limit"):
        validate(x, zero, zero, lim, RATE)
    x[50:] = 10e-6 + 0.99 * lim.v_max / RATE       # within it: taken
    validate(x, zero, zero, lim, RATE)


# ---------------------------------------------------------------- the metrics
def test_step_metrics_of_a_first_order_response():
    tau, dt = 0.01, 1e-5
    t = np.arange(0, 0.3, dt)
    x = 2.0 + 3.0 * (1 - np.exp(-t / tau))
    m = step_metrics(t, x, [(0.0, 2.0, 5.0)])
    assert m["step_t90"] == pytest.approx(tau * math.log(10), abs=2 * dt)
    assert m["step_settle"] == pytest.approx(tau * math.log(50), abs=2 * dt)
    assert m["step_overshoot"] == 0.0


def test_step_metrics_of_an_underdamped_response_and_one_that_never_gets_there():
    zeta, wn, dt = 0.3, 100.0, 1e-5
    t = np.arange(0, 1.0, dt)
    wd = wn * math.sqrt(1 - zeta**2)
    y = 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2)
                                      * np.sin(wd * t))
    m = step_metrics(t, -y, [(0.0, 0.0, -1.0)])       # a step down
    assert m["step_overshoot"] == pytest.approx(math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2)),
                                                rel=1e-3)
    m = step_metrics(t, 0.5 * y, [(0.0, 0.0, 1.0)])
    assert m["step_t90"] is None and m["step_settle"] is None


def test_recovery_metrics_find_the_returns_into_reach_and_time_them():
    dt = 1e-4
    t = np.arange(0, 2.0, dt)
    xd = np.sin(np.pi * t)                         # leaves [-0.8, 0.8] at both ends
    u = np.where(xd > 0.8, 150.0, np.where(xd < -0.8, 0.0, 75.0))
    t_back = [1 - math.asin(0.8) / math.pi, 2 - math.asin(0.8) / math.pi]
    x = np.clip(xd, -0.8, 0.8)
    for tb in t_back:                              # an error decaying in 10 ms after each
        x = x + np.where(t >= tb, 0.05 * np.exp(-(t - tb) / 0.01), 0.0)
    m = recovery_metrics(t, x, xd, u, 0.0, 150.0, band=1e-3)
    assert [r["side"] for r in m["returns"]] == ["high", "low"]
    for r, tb in zip(m["returns"], t_back):
        assert r["t"] == pytest.approx(tb, abs=2 * dt)
        assert r["peak"] == pytest.approx(0.05, rel=0.01)
        assert r["recover"] == pytest.approx(0.01 * math.log(50), abs=3 * dt)
    assert m["recovery_time"] == pytest.approx(0.01 * math.log(50), abs=3 * dt)
    assert recovery_metrics(t, x, xd, np.full_like(t, 75.0), 0.0, 150.0) is None


# ---------------------------------------------------------------- the loop
def _full_drive_t90(preset, x0: float, h: float, rate: float, slew: float) -> float:
    """The fastest t90 any law can give within the drive and slew limits: the output slewed
    to the rail in the step's direction and held there (the plant at rest at x0)."""
    pl = core.Plant(preset.plant, PlantOptions(), rate, x0=x0, seed=0)
    u, rail = pl.u0, (150.0 if h > 0 else 0.0)
    for i in range(int(5 * rate)):
        u = min(u + slew / rate, rail) if h > 0 else max(u - slew / rate, rail)
        pl.step(u)
        if (pl.x - x0) / h >= 0.9:
            return (i + 1) / rate
    return math.inf


def _ms(v: float | None) -> str:
    return "never" if v is None else f"{v * 1e3:.0f} ms"


@pytest.mark.parametrize("name,height", [("step-1um", 1e-6), ("step-10um", 10e-6)])
def test_steps_reach_their_target_near_the_plants_own_limit(name, height):
    pk4 = load_preset("pk4fyc2")
    cp = default_gains("smcpe-pid")
    m = simulate(pk4, cp, name, RATE).metrics
    paper = simulate(pk4, cp.with_(reach=0.0), name, RATE).metrics
    x0 = 75.0 * references.D_LINEAR
    bound = [_full_drive_t90(pk4, x0, height, RATE, cp.slew),
             _full_drive_t90(pk4, x0 + height, -height, RATE, cp.slew)]
    up, down = m["steps"]
    print(f"\n{name} at 1 kHz, smcpe-pid: t90 up {up['t90'] * 1e3:.0f} ms / down "
          f"{down['t90'] * 1e3:.0f} ms (full drive: {bound[0] * 1e3:.0f} / {bound[1] * 1e3:.0f} "
          f"ms), overshoot {up['overshoot'] * 100:.1f} / {down['overshoot'] * 100:.1f} %, "
          f"settled to 2 % in {up['settle'] * 1e3:.0f} / {down['settle'] * 1e3:.0f} ms; "
          f"reach 0 (the paper's law): t90 {_ms(paper['steps'][0]['t90'])} / "
          f"{_ms(paper['steps'][1]['t90'])}")
    assert m["step_overshoot"] <= 0.02
    assert m["step_settle"] is not None
    if height == 1e-6:
        assert up["t90"] <= 0.020 and down["t90"] <= 0.045
    else:
        # within 10 % of the plant's own limit (its slow pole: b/k = 0.2 s), both ways
        assert up["t90"] <= 1.1 * bound[0] and down["t90"] <= 1.1 * bound[1]
    # the paper's law waits on eta = 5 V to bring s back: many times slower, or never there
    # within the step's 0.4 s
    assert paper["steps"][0]["t90"] is None or paper["steps"][0]["t90"] > 5 * up["t90"]


@pytest.mark.parametrize("rate", [1000.0, 10000.0])
def test_the_loop_recovers_from_saturation_bumplessly(rate):
    pk4 = load_preset("pk4fyc2")
    cp = default_gains("smcpe-pid")
    m = simulate(pk4, cp, "sine-overrange", rate).metrics
    paper = simulate(pk4, cp.with_(reach=0.0), "sine-overrange", rate).metrics
    print(f"\nsine-overrange at {rate:g} Hz, smcpe-pid: peak |e| after the return "
          f"{m['recovery_peak'] * 1e9:.0f} nm, below 20 nm for good after "
          + ("never" if m["recovery_time"] is None else f"{m['recovery_time'] * 1e3:.0f} ms")
          + f"; reach 0: {paper['recovery_peak'] * 1e9:.0f} nm")
    assert [r["side"] for r in m["returns"]] == ["high", "low", "high", "low"]
    assert m["recovery_peak"] <= 100e-9
    assert paper["recovery_peak"] > 3 * m["recovery_peak"]
    assert m["recovery_time"] is not None and m["recovery_time"] <= 0.050


# (not smcpe with sgn: its s crosses 0 at full slew, where a last-bit difference in the
# inverse beyond the drive range flips sgn(s) and forks the two runs by a slew step)
@pytest.mark.parametrize("kind,switching", [("smcpe", "sat"), ("smcpe-pid", "sat"),
                                            ("smcpe-pid", "sgn")])
def test_the_reaching_term_matches_python(kind, switching):
    """On a step, where |s| leaves the boundary layer, the C law and pyref agree."""
    pk4 = load_preset("pk4fyc2")
    cp = default_gains(kind).with_(reach=150.0, switching=switching)
    t, xd, xd1, xd2 = references.make("step-10um").sample(2000.0)
    opts = PlantOptions(noise_rms=2e-9)
    pl = core.Plant(pk4.plant, opts, 2000.0, x0=xd[0], seed=3)
    ct = core.Controller(cp, pk4.model, 2000.0, xd[0], pl.u0)
    tr = core.run_closed_loop(pl, ct, xd, xd1, xd2)
    ppl = pyref.PyPlant(pk4.plant, opts, 2000.0, u0=pl.u0, seed=3)
    out = pyref.run(ppl, pyref.PyController(cp, pk4.model, 2000.0, xd[0], ppl.u), xd, xd1, xd2)
    assert np.abs(tr.s).max() > 2 * cp.delta            # the term was in play
    # to 10 uV (the paper's references agree to 1 uV; here the inverse runs at and beyond
    # the drive range, where C's series and Newton and pyref's root differ in the last bits)
    np.testing.assert_allclose(tr.u, out["u"], rtol=0, atol=1e-5)
    np.testing.assert_allclose(tr.x_true, out["x_true"], rtol=0, atol=1e-12)


@pytest.mark.parametrize("kind", ["open", "pi", "smcpe", "smcpe-pid"])
@pytest.mark.parametrize("reach", [math.nan, math.inf, -1.0, 400.0, 1e6])
def test_a_reach_that_is_not_finite_negative_or_beyond_the_estimator_is_refused(kind, reach):
    """reach >= 500 1/s with the 50 Hz filter never settles a 1 um step (it limit-cycles
    rail to rail): at most 2 pi filter_hz, for every kind, in Python and in C."""
    from piezod.params import ParamError

    cp = default_gains(kind).with_(reach=reach)
    with pytest.raises(ParamError, match="reach must be >= 0 and at most 2 pi filter_hz"):
        cp.validate()
    pk4 = load_preset("pk4fyc2")
    ok = default_gains(kind).with_(reach=2 * math.pi * 50.0)
    core.Controller(ok, pk4.model, RATE, 19e-6, 75.0)        # the bound itself is taken


def test_a_model_files_gains_keep_the_kinds_defaults_for_keys_not_given(tmp_path):
    """A [gains.smcpe-pid] table that sets only lambda1 keeps smcpe-pid's reach (and every
    other default), so the file's steps are the defaults' steps."""
    from piezod.params import load_model_file

    from importlib import resources

    text = resources.files("piezod").joinpath("presets/pk4fyc2.toml").read_text()
    f = tmp_path / "stage.toml"
    f.write_text(text + '\n[gains.smcpe-pid]\nlambda1 = "450 1/s"\n')
    cp = load_model_file(f).gains["smcpe-pid"]
    assert cp == default_gains("smcpe-pid")

