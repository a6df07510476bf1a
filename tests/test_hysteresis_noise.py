"""Issue 18, parts 3 and 6: hysteresis compensation against none (Section 3.1) and the
command's noise at hold against accel_filter_hz.  `pytest -s` prints the figures
docs/controller.md quotes."""

import numpy as np
import pytest

from piezod.gains import default_gains
from piezod.offline.experiments import HYSTERESIS_VARIANTS
from piezod.offline.noise import format_noise_table, hold_noise, noise_table
from piezod.offline.simulate import simulate

PLANTS = ["pk4fyc2", "pk4fyc2-pi"]


def _iae(plant, kind, ref, rate, noise, variant):
    cp = default_gains(kind).with_(**HYSTERESIS_VARIANTS[variant])
    return simulate(plant, cp, ref, rate, noise=noise).metrics["iae"]


@pytest.mark.parametrize("plant", PLANTS)
@pytest.mark.parametrize("rate", [1000.0, 10000.0])
@pytest.mark.parametrize("noise", [0.0, 2e-9])
def test_reference_hysteresis_beats_none_on_the_sine(plant, rate, noise):
    """SMCPE-PID, the paper's sine: h along the reference's inverse is at least 3 % better
    than no compensation (measured 5-9 %); the law's h is at least 20 % worse (26-38 %)."""
    none = _iae(plant, "smcpe-pid", "sine", rate, noise, "without h")
    ref = _iae(plant, "smcpe-pid", "sine", rate, noise, "with h (ref)")
    law = _iae(plant, "smcpe-pid", "sine", rate, noise, "with h (law)")
    print(f"\n{plant} {rate:g} Hz {noise:g} m: sine IAE none {none:.4e}, law {law:.4e} "
          f"({law / none:.3f}), ref {ref:.4e} ({ref / none:.3f})")
    assert ref <= 0.97 * none
    assert law >= 1.2 * none


@pytest.mark.parametrize("plant", PLANTS)
@pytest.mark.parametrize("rate", [1000.0, 10000.0])
@pytest.mark.parametrize("noise", [0.0, 2e-9])
def test_reference_hysteresis_on_the_ramp_of_section_3_1(plant, rate, noise):
    """SMCPE, the ramp (3.1): the reference's h is better than none on both plants without
    noise and on the Prandtl-Ishlinskii plant with it; on the Bouc-Wen plant with 2 nm it is
    worse, by under 5 % (measured +2.7 % at 1 kHz, +1.8 % at 10 kHz): the noise erodes that
    plant's loop and the reference's h does not know it (see the next test)."""
    none = _iae(plant, "smcpe", "ramp", rate, noise, "without h")
    ref = _iae(plant, "smcpe", "ramp", rate, noise, "with h (ref)")
    print(f"\n{plant} {rate:g} Hz {noise:g} m: ramp IAE none {none:.4e}, ref {ref:.4e} "
          f"({ref / none:.3f})")
    if plant == "pk4fyc2" and noise:
        assert none < ref <= 1.05 * none
    else:
        assert ref <= none


@pytest.mark.parametrize("rate, lo, hi", [(1000.0, 0.5, 0.8), (10000.0, 0.05, 0.25)])
def test_noise_erodes_the_bouc_wen_plants_loop(rate, lo, hi):
    """The measured reason for the last test's exception: with 2 nm of sensor noise the
    command's dither shrinks the Bouc-Wen plant's h (each small reversal takes ~beta |du| h)
    to lo..hi of its noise-free RMS (measured 0.64 at 1 kHz, 0.13 at 10 kHz)."""
    import piezod.core as core
    from piezod import references
    from piezod.params import PlantOptions, load_preset

    pre = load_preset("pk4fyc2")
    rms = {}
    for noise in (0.0, 2e-9):
        r = simulate(pre, default_gains("smcpe-pid").with_(hysteresis_compensation=False),
                     "sine", rate, noise=noise)
        t, xd, _, _ = references.make("sine").sample(rate)
        pl = core.Plant(pre.plant, PlantOptions(), rate, x0=float(xd[0]))
        _, _, h = core.run_open_loop(pl, np.concatenate([[pl.u0], r.trace.u[:-1]]))
        rms[noise] = float(np.std(h[t > 5.0]))
    ratio = rms[2e-9] / rms[0.0]
    print(f"\n{rate:g} Hz: plant h RMS {rms[0.0] * 1e9:.0f} nm without noise, "
          f"{rms[2e-9] * 1e9:.0f} nm with 2 nm ({ratio:.2f})")
    assert lo <= ratio <= hi


def test_accel_filter_at_filter_hz_is_the_default():
    """A second filter at filter_hz gives F's own x'': the run is the default's, bit for bit."""
    cp = default_gains("smcpe-pid")
    a = simulate("pk4fyc2", cp, "sine", 1000.0, noise=2e-9).trace
    b = simulate("pk4fyc2", cp.with_(accel_filter_hz=cp.filter_hz), "sine", 1000.0,
                 noise=2e-9).trace
    assert np.array_equal(a.u, b.u) and np.array_equal(a.x, b.x)


def test_accel_filter_trades_hold_noise_for_tracking():
    """At 20 nm and 1 kHz, accel_filter_hz = 10 Hz cuts the hold's du RMS by at least 25 %
    (measured 33 %) and its u RMS by at least 10 % (16 %), for at most 15 % more sine IAE
    (4 %); at 10 kHz it changes du by under 5 % (the switching term's raw-e path dominates
    there).  Prints the whole table (docs/controller.md, "Noise")."""
    print("\n" + format_noise_table(noise_table()))
    base, lev = hold_noise(20e-9, 1000.0), hold_noise(20e-9, 1000.0, 10.0)
    assert lev["du_rms"] <= 0.75 * base["du_rms"]
    assert lev["u_rms"] <= 0.90 * base["u_rms"]
    assert lev["sine_iae"] <= 1.15 * base["sine_iae"]
    b10, l10 = hold_noise(20e-9, 10000.0), hold_noise(20e-9, 10000.0, 10.0)
    assert abs(l10["du_rms"] / b10["du_rms"] - 1) < 0.05


# (start, change): every way in and out of the model's h, and the accel filter switched on
RETUNES = [({"hysteresis_mode": "reference"}, {"hysteresis_mode": "law"}),
           ({"hysteresis_mode": "law"}, {"hysteresis_mode": "reference"}),
           ({"hysteresis_mode": "law"}, {"hysteresis_compensation": False}),
           ({"hysteresis_mode": "reference"}, {"hysteresis_compensation": False}),
           ({"hysteresis_compensation": False}, {"hysteresis_compensation": True}),
           ({"hysteresis_compensation": False},
            {"hysteresis_compensation": True, "hysteresis_mode": "law"}),
           ({}, {"accel_filter_hz": 10.0})]


@pytest.mark.parametrize("start,change", RETUNES)
def test_switching_the_mode_or_the_accel_filter_mid_run_is_bumpless(start, change):
    """A retune in the middle of the sine (the daemon's set_controller), noise-free, moves
    the output by no more than 3x the law's own largest per-tick step before it, and the run
    goes on tracking."""
    from piezod import core, references
    from piezod.params import PlantOptions, load_preset

    pre, rate = load_preset("pk4fyc2"), 1000.0
    t, xd, xd1, xd2 = references.make("sine").sample(rate)
    cp = default_gains("smcpe-pid").with_(**start)
    pl = core.Plant(pre.plant, PlantOptions(), rate, x0=xd[0], seed=1)
    ct = core.Controller(cp, pre.model, rate, xd[0], pl.u0)
    half = len(t) // 2
    a = core.run_closed_loop(pl, ct, xd[:half], xd1[:half], xd2[:half])
    ct.retune(cp.with_(**change), float(a.x[-1]), float(xd[half - 1]))
    b = core.run_closed_loop(pl, ct, xd[half:], xd1[half:], xd2[half:])
    du_before = np.abs(np.diff(a.u[-200:])).max()
    jump = np.abs(np.diff(np.concatenate([a.u[-1:], b.u[:5]]))).max()
    assert jump <= 3 * du_before + 0.01, (jump, du_before)
    e = b.x_true - xd[half:]
    assert np.abs(e[:50]).max() < 30e-9 and np.abs(e[200:]).max() < 60e-9


@pytest.mark.parametrize("mode", ["reference", "law"])
@pytest.mark.parametrize("came_from", [150.0, 0.0])
def test_enabling_on_a_stage_with_a_history_is_bumpless(mode, came_from):
    """The loop enables on a stage at rest at 75 V that came from a rail (its hysteresis
    far from virgin): the controller starts from the measured position and the applied
    voltage, and holding there moves the output by well under a volt and the stage by
    under 3 nm."""
    from piezod import core
    from piezod.params import PlantOptions, load_preset

    pre, rate = load_preset("pk4fyc2"), 1000.0
    pl = core.Plant(pre.plant, PlantOptions(), rate, u0=75.0)
    for u in np.concatenate([np.linspace(75.0, came_from, 500), np.linspace(came_from, 75.0, 500),
                             np.full(3000, 75.0)]):
        pl.step(float(u))
    x0 = pl.x
    ct = core.Controller(default_gains("smcpe-pid").with_(hysteresis_mode=mode), pre.model, rate,
                         x0, 75.0)
    n = 300
    tr = core.run_closed_loop(pl, ct, np.full(n, x0), np.zeros(n), np.zeros(n))
    assert np.abs(np.diff(np.concatenate([[75.0], tr.u[:20]]))).max() < 0.3
    assert np.abs(tr.x_true - x0).max() < 3e-9
