"""`piezod bench core`: the C controller step beside the pure-Python reference, and the batch
simulation speed, and run_many's on every core against one (figures, no pass/fail)."""

from __future__ import annotations

import os
import statistics
import time
from typing import Any

import numpy as np

from piezod import core, references
from piezod.gains import default_gains
from piezod.offline import pyref
from piezod.params import PlantOptions, load_preset

__all__ = ["bench_core"]


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _runs_job(runs) -> int:
    """A process's share of the runs (module level: it pickles); nothing comes back."""
    out = np.empty((len(core.TRACE_SIGNALS), runs[0].ticks))
    for r in runs:
        core.run_one(r, out)
    return len(runs)


def _parallel(preset, cp, rate: float, repeats: int, runs_per_cpu: int = 16) -> dict[str, Any]:
    """run_many on every usable CPU against the same runs on one thread, in this process:
    rounds alternate (one thread, then all, then the runs split over as many processes), so
    a neighbour's load falls on each; the speed-ups are the medians of the rounds' ratios.
    cpu_per_wall: the process's CPU time over the wall time of the threaded runs (how many
    cores they held on average).  Processes have no GIL: threads doing as well as they do
    means the GIL is not what bounds the threads (the machine's free CPU is).  16 runs a CPU:
    with 4, one run's wait at the end of a round (a thread idle while the other finishes its
    last run) was a tenth of the round; one untimed round of all three first, as the first
    timed one-thread round ran slow (ratios above 2.2 in every run)."""
    from concurrent.futures import ProcessPoolExecutor

    cpus = core.usable_cpus()
    t, xd, xd1, xd2 = references.make("sine").sample(rate)
    opts = PlantOptions(noise_rms=2e-9)
    runs = [core.Run(preset.plant, preset.model, cp.with_(lambda1=cp.lambda1 * (1 + 0.01 * i)),
                     rate, xd, xd1, xd2, opts, seed=i) for i in range(runs_per_cpu * cpus)]
    out = np.empty((len(runs), len(core.TRACE_SIGNALS), len(xd)))
    core.run_many(runs, out=out)                       # warm: pages, thread start-up
    ratios, walls, cpu_ratio, proc = [], [], [], []
    parts = [runs[i::cpus] for i in range(cpus)]
    with ProcessPoolExecutor(cpus) as pool:
        list(pool.map(_runs_job, [p[:1] for p in parts]))     # warm the workers
        core.run_many(runs, out=out, threads=1)               # and one untimed round
        core.run_many(runs, out=out, threads=cpus)
        list(pool.map(_runs_job, parts))
        for _ in range(max(3, repeats)):
            t0 = time.perf_counter()
            core.run_many(runs, out=out, threads=1)
            t1, c1 = time.perf_counter(), time.process_time()
            core.run_many(runs, out=out, threads=cpus)
            t2, c2 = time.perf_counter(), time.process_time()
            list(pool.map(_runs_job, parts))
            t3 = time.perf_counter()
            ratios.append((t1 - t0) / (t2 - t1))
            proc.append((t1 - t0) / (t3 - t2))
            walls.append((t1 - t0, t2 - t1))
            cpu_ratio.append((c2 - c1) / (t2 - t1))
    return {"parallel_speedup": statistics.median(ratios), "parallel_cpus": cpus,
            "parallel_process_speedup": statistics.median(proc),
            "parallel_runs": len(runs), "parallel_rate_hz": rate,
            "parallel_one_thread_ms_per_run": statistics.median(w[0] for w in walls)
            / len(runs) * 1e3,
            "parallel_ms_per_run": statistics.median(w[1] for w in walls) / len(runs) * 1e3,
            "parallel_cpu_per_wall": statistics.median(cpu_ratio),
            "parallel_speedups": ratios, "load_average": list(os.getloadavg())}


def bench_core(repeats: int = 7, plant: str = "pk4fyc2", rate: float = 10000.0,
               python_steps: int = 20000) -> dict[str, Any]:
    """C controller step (ns), the same step in pure Python (ns), their ratio, and batch
    plant + controller speed as a multiple of real time, medians over `repeats` runs.  The
    batch is timed in the runner's build this CPU takes (batch_isa) and, beside it, in the
    baseline build."""
    preset = load_preset(plant)
    cp = default_gains("smcpe-pid")
    ref = references.make("sine")
    t, xd, xd1, xd2 = ref.sample(rate)
    n = len(t)
    opts = PlantOptions(noise_rms=2e-9)
    # recorded positions for the controller-only timings: a closed-loop run's measurements
    pl = core.Plant(preset.plant, opts, rate, x0=float(xd[0]), seed=1)
    ctrl = core.Controller(cp, preset.model, rate, float(xd[0]), pl.u0)
    closed = core.run_closed_loop(pl, ctrl, xd, xd1, xd2)
    x_meas, u_applied = closed.x, closed.u

    def c_steps() -> None:
        c = core.Controller(cp, preset.model, rate, float(xd[0]), pl.u0)
        core.run_controller(c, x_meas, xd, xd1, xd2)

    # the runs write into caller-owned arrays, as a sweep of runs would; fresh ones cost a
    # page fault per 4 kB on first write, timed apart as batch_fresh_ns_per_tick
    trace_out = np.empty((len(core.TRACE_SIGNALS), n))
    open_out = np.empty((3, n))

    def plant_only(o: PlantOptions = opts) -> None:   # the same voltages, open loop
        p = core.Plant(preset.plant, o, rate, x0=float(xd[0]), seed=1)
        core.run_open_loop(p, u_applied, out=open_out)

    def batch(out: np.ndarray | None = trace_out, isa: str = "auto", gains=cp) -> None:
        p = core.Plant(preset.plant, opts, rate, x0=float(xd[0]), seed=1)
        c = core.Controller(gains, preset.model, rate, float(xd[0]), p.u0)
        core.run_closed_loop(p, c, xd, xd1, xd2, out=out, isa=isa)

    m = min(python_steps, n)
    xs, r0, r1, r2 = (a[:m].tolist() for a in (x_meas, xd, xd1, xd2))

    def py_steps() -> None:
        c = pyref.PyController(cp, preset.model, rate, xs[0], pl.u0)
        step = c.step
        for i in range(m):
            step(xs[i], r0[i], r1[i], r2[i])

    c_s = _median_time(c_steps, repeats)
    b_s = _median_time(batch, repeats)
    bf_s = _median_time(lambda: batch(None), repeats)
    bb_s = _median_time(lambda: batch(isa="baseline"), repeats)
    law = cp.with_(hysteresis_mode="law")    # the paper's h: no inverse of the reference
    bl_s = _median_time(lambda: batch(gains=law), repeats)
    pl_s = _median_time(plant_only, repeats)
    pq_s = _median_time(lambda: plant_only(PlantOptions()), repeats)   # without sensor noise
    p_s = _median_time(py_steps, max(3, repeats // 2))
    step_ns = c_s / n * 1e9
    python_step_ns = p_s / m * 1e9
    par = _parallel(preset, cp, rate, repeats)
    return {
        **par,
        "step_ns": step_ns,
        "python_step_ns": python_step_ns,
        "speedup": python_step_ns / step_ns,
        "batch_ns_per_tick": b_s / n * 1e9,
        "batch_fresh_ns_per_tick": bf_s / n * 1e9,
        "batch_isa": core.run_isa(),
        "batch_baseline_ns_per_tick": bb_s / n * 1e9,
        "plant_ns_per_tick": pl_s / n * 1e9,
        "plant_noiseless_ns_per_tick": pq_s / n * 1e9,
        "realtime_factor": (n / rate) / b_s,
        "baseline_realtime_factor": (n / rate) / bb_s,
        "batch_law_ns_per_tick": bl_s / n * 1e9,
        "law_realtime_factor": (n / rate) / bl_s,
        "rate_hz": rate,
        "ticks": n,
        "repeats": repeats,
        "controller": "smcpe-pid",
        "plant": plant,
        "substeps": opts.substeps_for(preset.plant, rate),
    }
