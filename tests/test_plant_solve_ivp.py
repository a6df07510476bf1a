"""The plant's trajectory for the paper's sine in open loop against scipy's solve_ivp."""

import numpy as np
import pytest

from piezod import core, references
from piezod.params import PlantOptions

TRAVEL = 38.5e-6  # m


@pytest.mark.parametrize("preset", ["paper", "pk4fyc2"])
def test_open_loop_sine_matches_solve_ivp(preset, request):
    from scipy.integrate import solve_ivp

    from piezod.params import load_preset

    pre = load_preset(preset)
    mod, hy, c = pre.plant, pre.plant.hysteresis, pre.plant.curve
    rate = 10000.0
    ref = references.make("sine")                   # 0.2 Hz, 10-140 V, 15 s
    n = int(ref.duration * rate)
    t = np.arange(n) / rate
    v, v1, _ = ref.volts(t)
    pl = core.Plant(mod, PlantOptions(), rate, x0=c(10.0))
    # the C plant holds each tick's voltage (ZOH); give it the voltage at mid-tick so that
    # both integrate the same input to second order
    vm, _, _ = ref.volts(t + 0.5 / rate)
    _, x, h = core.run_open_loop(pl, vm)

    def u(tt):
        return ref.volts(np.array([tt]))[0][0]

    def f(tt, y):
        # scaled states: x and h in um, x' in um/s
        vv, dv = (a[0] for a in ref.volts(np.array([tt]))[:2])
        xs, vs, hs = y
        hm = hs * 1e-6
        dh = hy.alpha * hy.d * dv - hy.beta * abs(dv) * hm - hy.gamma * dv * abs(hm)
        acc = (mod.k * (c(vv) - hm) - mod.b * vs * 1e-6 - mod.k * xs * 1e-6) / mod.m
        return [vs, acc * 1e6, dh * 1e6]

    sol = solve_ivp(f, (0.0, t[-1]), [c(10.0) * 1e6, 0.0, 0.0], t_eval=t, method="LSODA",
                    rtol=1e-9, atol=1e-9, max_step=0.01)
    assert sol.success
    err = np.max(np.abs(x - sol.y[0] * 1e-6))
    print(f"{preset}: max deviation from solve_ivp {err:.3g} m = {100 * err / TRAVEL:.2g} % of travel")
    assert err < 1e-3 * TRAVEL, f"max deviation {err:.3g} m"
    assert np.max(np.abs(h - sol.y[2] * 1e-6)) < 1e-3 * TRAVEL
