"""Benchmarks that print figures (no pass/fail): `piezod bench core`."""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np

from piezod import core, pyref, references
from piezod.gains import default_gains
from piezod.params import PlantOptions, load_preset

__all__ = ["bench_core"]


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_core(repeats: int = 7, plant: str = "pk4fyc2", rate: float = 10000.0,
               python_steps: int = 20000) -> dict[str, Any]:
    """C controller step (ns), the same step in pure Python (ns), their ratio, and batch
    plant + controller speed as a multiple of real time, medians over `repeats` runs."""
    preset = load_preset(plant)
    cp = default_gains("smcpe-pid")
    ref = references.make("sine")
    t, xd, xd1, xd2 = ref.sample(rate)
    n = len(t)
    opts = PlantOptions(noise_rms=2e-9)
    # recorded positions for the controller-only timings: a closed-loop run's measurements
    pl = core.Plant(preset.plant, opts, rate, x0=float(xd[0]), seed=1)
    ctrl = core.Controller(cp, preset.model, rate, float(xd[0]), pl.u0)
    x_meas = core.run_closed_loop(pl, ctrl, xd, xd1, xd2).x

    def c_steps() -> None:
        c = core.Controller(cp, preset.model, rate, float(xd[0]), pl.u0)
        core.run_controller(c, x_meas, xd, xd1, xd2)

    def batch() -> None:
        p = core.Plant(preset.plant, opts, rate, x0=float(xd[0]), seed=1)
        c = core.Controller(cp, preset.model, rate, float(xd[0]), p.u0)
        core.run_closed_loop(p, c, xd, xd1, xd2)

    m = min(python_steps, n)
    xs, r0, r1, r2 = (a[:m].tolist() for a in (x_meas, xd, xd1, xd2))

    def py_steps() -> None:
        c = pyref.PyController(cp, preset.model, rate, xs[0], pl.u0)
        step = c.step
        for i in range(m):
            step(xs[i], r0[i], r1[i], r2[i])

    c_s = _median_time(c_steps, repeats)
    b_s = _median_time(batch, repeats)
    p_s = _median_time(py_steps, max(3, repeats // 2))
    step_ns = c_s / n * 1e9
    python_step_ns = p_s / m * 1e9
    return {
        "step_ns": step_ns,
        "python_step_ns": python_step_ns,
        "speedup": python_step_ns / step_ns,
        "batch_ns_per_tick": b_s / n * 1e9,
        "realtime_factor": (n / rate) / b_s,
        "rate_hz": rate,
        "ticks": n,
        "repeats": repeats,
        "controller": "smcpe-pid",
        "plant": plant,
        "substeps": opts.substeps_for(preset.plant, rate),
    }
