"""Closed-loop sanity bounds at 1 and 10 kHz on the pk4fyc2 pair with 2 nm of sensor noise."""

import pytest

from piezod.offline.simulate import simulate

NOISE = 2e-9


@pytest.fixture(scope="module")
def runs():
    out = {}
    for rate in (1000.0, 10000.0):
        for ref in ("ramp", "ramp-hold", "sine"):
            for kind in ("pi", "smcpe", "smcpe-pid"):
                out[rate, ref, kind] = simulate("pk4fyc2", kind, ref, rate, noise=NOISE).metrics
    return out


@pytest.mark.parametrize("rate", [1000.0, 10000.0])
@pytest.mark.parametrize("ref", ["ramp", "ramp-hold", "sine"])
@pytest.mark.parametrize("kind", ["pi", "smcpe", "smcpe-pid"])
def test_every_controller_is_stable_and_inside_the_drive(runs, rate, ref, kind):
    m = runs[rate, ref, kind]
    # loose bounds: sub-micrometre for the sliding-mode laws, a few um for the PI baseline
    assert m["max_abs"] < (3e-6 if kind == "pi" else 0.5e-6)
    assert 0.0 <= m["u_min"] and m["u_max"] <= 150.0
    assert m["duration"] == pytest.approx(15.0, abs=0.2)


@pytest.mark.parametrize("rate", [1000.0, 10000.0])
@pytest.mark.parametrize("ref", ["ramp", "sine"])
def test_iae_ordering(runs, rate, ref):
    iae = {k: runs[rate, ref, k]["iae"] for k in ("pi", "smcpe", "smcpe-pid")}
    assert iae["smcpe-pid"] < iae["smcpe"] < iae["pi"]


@pytest.mark.parametrize("ref,paper", [("ramp", 5.4097e-7), ("sine", 1.5441e-6)])
def test_smcpe_pid_against_the_paper(runs, ref, paper):
    assert runs[10000.0, ref, "smcpe-pid"]["iae"] <= paper
    assert runs[1000.0, ref, "smcpe-pid"]["iae"] <= 2 * paper


@pytest.mark.parametrize("ref", ["ramp", "sine"])
@pytest.mark.parametrize("kind", ["smcpe", "smcpe-pid"])
def test_same_gains_at_both_rates(runs, ref, kind):
    a, b = runs[1000.0, ref, kind]["iae"], runs[10000.0, ref, kind]["iae"]
    assert max(a, b) / min(a, b) < 1.5


def test_hysteresis_model_on_and_off():
    """Section 3.1's switch: with compensation the law carries the model's h (bounded by
    alpha d / (beta + gamma)); without it, h is left out entirely.  Noise-free: command
    jitter from sensor noise dithers a rate-independent Bouc-Wen h towards zero."""
    from piezod.gains import default_gains
    from piezod.params import load_preset

    cp = default_gains("smcpe")
    bound = load_preset("pk4fyc2").model.hysteresis.bound()
    on = simulate("pk4fyc2", cp, "ramp", 10000.0)
    off = simulate("pk4fyc2", cp.with_(hysteresis_compensation=False), "ramp", 10000.0)
    assert 0.8 * bound < on.trace.h.max() <= bound
    assert not off.trace.h.any()
    assert off.metrics["max_abs"] < 0.5e-6
