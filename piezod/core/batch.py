"""Many independent closed loops at once: `run_many` (issue 21).

Each run is a `Run`, plain parameters (the plant's and the controller's models, gains, plant
options, rate, seed, reference arrays), so that it pickles: the Plant and the Controller are
built where the run happens.  By default the runs go to a pool of Python threads, one per
usable CPU: cffi releases the GIL around every C call, and a run is one `pz_run` call (plus
the plant's and controller's init, also C) between a few tens of microseconds of Python, so
the threads run the C loops in parallel without a line of new C, and each run's state lives
in its own structs (the core has no global mutable state: the noise stream and its tables
are the plant's).  C threads would save only that Python setup and would need a thread pool
in the core.  An `executor` (any concurrent.futures.Executor: a ProcessPoolExecutor, Dask's
or Ray's) takes chunks of runs instead; each chunk returns its traces' rows, which are copied
into the caller's block.  Either way a run's result is bitwise that of the same run alone.

A sweep that wants figures, not traces, passes `reduce`: a function of (index, run, trace)
called on the thread (or in the worker) that ran it, into a block that thread reuses, so the
memory is a block a thread rather than a block a run, the figures are computed on the
threads too (in parallel with the other threads' C loops), and only they come back.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from piezod.core.model import (TRACE_SIGNALS, Controller, CoreError, Plant, Trace,
                               run_closed_loop)
from piezod.params import ControllerParams, ModelParams, PlantOptions

__all__ = ["Run", "run_one", "run_many", "usable_cpus"]


@dataclass(frozen=True)
class Run:
    """One closed loop from rest: `plant` (the simulated stage) under a controller with gains
    `controller` on its nominal model `model`, at `rate` (Hz), plant options `options` (noise
    m RMS, delays ticks, ...), noise seed `seed`, over the reference x_d (m), x_d' (m/s),
    x_d'' (m/s^2).  It starts at rest at x0 (m; default x_d[0]) and the controller from the
    plant's rest voltage, as offline.simulate does."""

    plant: ModelParams
    model: ModelParams
    controller: ControllerParams
    rate: float
    xd: np.ndarray
    xd1: np.ndarray
    xd2: np.ndarray
    options: PlantOptions = field(default_factory=PlantOptions)
    seed: int = 0
    x0: float | None = None

    @property
    def ticks(self) -> int:
        return len(self.xd)


def usable_cpus() -> int:
    """The CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:          # not Linux
        return os.cpu_count() or 1


def run_one(run: Run, out: np.ndarray | None = None) -> Trace:
    """One Run, into `out` (shape (len(TRACE_SIGNALS), ticks)) when given."""
    x0 = float(run.xd[0]) if run.x0 is None else float(run.x0)
    pl = Plant(run.plant, run.options, run.rate, x0=x0, seed=run.seed)
    ctrl = Controller(run.controller, run.model, run.rate, x0=x0, u0=pl.u0)
    return run_closed_loop(pl, ctrl, run.xd, run.xd1, run.xd2, out=out)


def _chunk_rows(runs: Sequence[Run]) -> list[np.ndarray]:
    """An executor's task (module level, so it pickles): the rows of each run's trace."""
    blocks = [np.empty((len(TRACE_SIGNALS), r.ticks)) for r in runs]
    for r, b in zip(runs, blocks):
        run_one(r, b)
    return blocks


def _reduced(blocks: dict[int, np.ndarray], i: int, r: Run,
             reduce: Callable[[int, Run, Trace], Any]) -> Any:
    """Run i into `blocks`' block of its length (made once, then reused), reduced."""
    b = blocks.get(r.ticks)
    if b is None:
        b = blocks[r.ticks] = np.empty((len(TRACE_SIGNALS), r.ticks))
    return reduce(i, r, run_one(r, b))


def _chunk_reduced(first: int, runs: Sequence[Run], reduce: Callable[[int, Run, Trace], Any]
                   ) -> list[Any]:
    """An executor's task with a reduce (module level, so it pickles): the results."""
    blocks: dict[int, np.ndarray] = {}
    return [_reduced(blocks, first + i, r, reduce) for i, r in enumerate(runs)]


def _chunk_size(runs: Sequence[Run], chunk: int | None) -> int:
    """Runs a task for an executor: `chunk`, else the runs split in 4 x usable_cpus()."""
    return chunk or max(1, -(-len(runs) // (4 * usable_cpus())))


def _blocks(runs: Sequence[Run], out) -> list[np.ndarray]:
    """The caller's block for each run (a 3-D array, one (signals, ticks) slab a run, or a
    sequence of 2-D ones), checked; new ones where out is None."""
    shapes = [(len(TRACE_SIGNALS), r.ticks) for r in runs]
    if out is None:
        return [np.empty(s) for s in shapes]
    slabs = list(out) if not isinstance(out, np.ndarray) else (
        [out[i] for i in range(out.shape[0])] if out.ndim == 3 else None)
    if slabs is None or len(slabs) != len(runs):
        raise CoreError(f"out must hold one (signals, ticks) block per run ({len(runs)} runs): "
                        f"a 3-D array or a sequence of 2-D arrays")
    for i, (a, s) in enumerate(zip(slabs, shapes)):
        if not (isinstance(a, np.ndarray) and a.dtype == np.float64 and a.shape == s
                and a.flags.c_contiguous and a.flags.writeable):
            got = f"{a.dtype} {a.shape}" if isinstance(a, np.ndarray) else type(a).__name__
            raise CoreError(f"out[{i}] must be a writeable C-contiguous float64 array of shape "
                            f"{s} (one row per signal of {', '.join(TRACE_SIGNALS)}); got {got}")
    return slabs


def _trace(run: Run, rows: np.ndarray) -> Trace:
    return Trace(t=np.arange(run.ticks) / run.rate, x_d=np.asarray(run.xd, dtype=np.float64),
                 rate=run.rate, **dict(zip(TRACE_SIGNALS, rows)))


def run_many(runs: Sequence[Run], out=None, threads: int | None = None,
             executor: Executor | None = None, chunk: int | None = None,
             reduce: Callable[[int, Run, Trace], Any] | None = None) -> list[Any]:
    """Run every Run; one Trace each, in order, whose arrays are rows of the caller's block
    `out` (a C-contiguous float64 array of shape (len(runs), len(TRACE_SIGNALS), ticks) when
    the runs are of one length, or a sequence of (len(TRACE_SIGNALS), ticks_i) arrays), else
    of new arrays.  threads: the thread pool's size (default usable_cpus(); 1 runs them one
    by one in this thread).  executor: run chunks of `chunk` runs (default: the runs split in
    4 x usable_cpus() chunks) there instead, e.g. a ProcessPoolExecutor or a cluster's; the
    Runs and the rows are pickled both ways.  Results are bitwise those of run_one.

    reduce(index, run, trace): instead of the traces, return what it returns for each run,
    in order; it is called on the thread (or in the worker: it must pickle then) that ran the
    run, with the trace in a block that thread reuses for its next run of the same length
    (copy what you keep).  `out` is then not taken."""
    runs = list(runs)
    if chunk is not None and not (isinstance(chunk, int) and chunk >= 1):
        raise CoreError(f"chunk must be a whole number of runs, 1 or more (got {chunk!r})")
    if reduce is not None:
        if out is not None:
            raise CoreError("run_many: out and reduce exclude each other (with reduce the "
                            "traces go to blocks each thread reuses)")
        return _run_reduced(runs, threads, executor, chunk, reduce)
    blocks = _blocks(runs, out)
    if executor is not None:
        size = _chunk_size(runs, chunk)
        parts = [runs[i:i + size] for i in range(0, len(runs), size)]
        futures = [executor.submit(_chunk_rows, p) for p in parts]
        i = 0
        for f in futures:
            for rows in f.result():
                blocks[i][...] = rows
                i += 1
        return [_trace(r, b) for r, b in zip(runs, blocks)]
    n = _threads(threads)
    if n == 1 or len(runs) <= 1:
        return [run_one(r, b) for r, b in zip(runs, blocks)]
    with ThreadPoolExecutor(max_workers=min(n, len(runs))) as pool:
        return list(pool.map(run_one, runs, blocks))


def _threads(threads: int | None) -> int:
    n = usable_cpus() if threads is None else threads
    if n < 1:
        raise CoreError(f"threads must be at least 1 (got {n})")
    return n


def _run_reduced(runs: list[Run], threads, executor, chunk, reduce) -> list[Any]:
    if executor is not None:
        size = _chunk_size(runs, chunk)
        futures = [executor.submit(_chunk_reduced, i, runs[i:i + size], reduce)
                   for i in range(0, len(runs), size)]
        return [v for f in futures for v in f.result()]
    n = _threads(threads)
    if n == 1 or len(runs) <= 1:
        return _chunk_reduced(0, runs, reduce)
    local = threading.local()           # each thread's blocks

    def job(i: int) -> Any:
        if not hasattr(local, "blocks"):
            local.blocks = {}
        return _reduced(local.blocks, i, runs[i], reduce)

    with ThreadPoolExecutor(max_workers=min(n, len(runs))) as pool:
        return list(pool.map(job, range(len(runs))))
