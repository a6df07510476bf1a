"""core.run_many: many closed loops across the cores, bitwise the runs done one by one."""

from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

from piezod import core, references
from piezod.gains import default_gains
from piezod.offline.robustness import perturbed
from piezod.params import PlantOptions, load_preset

RATE = 1000.0


def _runs(n: int = 6, duration_ticks: int = 3000) -> list[core.Run]:
    """Different gains, plants, seeds and delays."""
    pr = load_preset("pk4fyc2")
    t, xd, xd1, xd2 = (a[:duration_ticks] for a in references.make("sine").sample(RATE))
    cp = default_gains("smcpe-pid")
    runs = []
    for i in range(n):
        plant = perturbed(pr.plant, ("k", "b", None)[i % 3], 1.0 + 0.1 * i)
        opts = PlantOptions(noise_rms=2e-9, sensor_delay=0.3 * (i % 2), actuator_delay=0.2 * i)
        g = cp.with_(lambda1=300.0 + 50 * i, eta=3.0 + i, sensor_delay=0.3 * (i % 2) / RATE,
                     actuator_delay=0.2 * i / RATE)
        runs.append(core.Run(plant, pr.model, g, RATE, xd, xd1, xd2, opts, seed=7 * i))
    return runs


def _rows(tr: core.Trace) -> np.ndarray:
    return np.stack([getattr(tr, k) for k in core.TRACE_SIGNALS])


def test_threads_are_bitwise_the_runs_one_by_one_into_the_callers_block():
    runs = _runs()
    alone = [_rows(core.run_one(r)) for r in runs]
    out = np.full((len(runs), len(core.TRACE_SIGNALS), runs[0].ticks), np.nan)
    got = core.run_many(runs, out=out, threads=2)
    for i, (a, tr) in enumerate(zip(alone, got)):
        assert np.array_equal(a, out[i])                  # bitwise, into the caller's block
        assert np.shares_memory(tr.u, out[i])
        assert np.array_equal(tr.t, np.arange(runs[i].ticks) / RATE)
    # and the runs differ from each other (the comparison means something)
    assert not np.array_equal(out[0], out[1])
    # one thread gives the same bits
    one = core.run_many(runs, threads=1)
    assert all(np.array_equal(a, _rows(t)) for a, t in zip(alone, one))


@pytest.mark.e2e            # worker processes
def test_a_process_pool_gives_the_same_results():
    runs = _runs(4, 1500)
    alone = [_rows(core.run_one(r)) for r in runs]
    with ProcessPoolExecutor(max_workers=2) as ex:
        got = core.run_many(runs, executor=ex, chunk=1)
    assert all(np.array_equal(a, _rows(t)) for a, t in zip(alone, got))


def test_runs_of_different_lengths_take_a_list_of_blocks():
    runs = _runs(3)
    runs[1] = core.Run(**{**runs[1].__dict__, "xd": runs[1].xd[:1000], "xd1": runs[1].xd1[:1000],
                          "xd2": runs[1].xd2[:1000]})
    blocks = [np.empty((len(core.TRACE_SIGNALS), r.ticks)) for r in runs]
    got = core.run_many(runs, out=blocks)
    assert [len(t.u) for t in got] == [3000, 1000, 3000]
    assert np.array_equal(blocks[1], _rows(core.run_one(runs[1])))


def test_a_wrong_block_is_refused_naming_its_shape():
    runs = _runs(2)
    with pytest.raises(core.CoreError, match=r"out\[1\] must be .* shape \(7, 3000\)"):
        core.run_many(runs, out=[np.empty((7, 3000)), np.empty((7, 10))])
    with pytest.raises(core.CoreError, match="one .* block per run"):
        core.run_many(runs, out=np.empty((3, 7, 3000)))


def _figs(i, run, tr):
    """A reduce: module level, so that it pickles for the process pool."""
    return i, run.seed, float(np.sum(np.abs(tr.x_true - tr.x_d))), tr.u.copy()


def test_reduce_gives_each_runs_figures_in_order_from_blocks_the_threads_reuse():
    runs = _runs(6, 2000)
    alone = [_figs(i, r, core.run_one(r)) for i, r in enumerate(runs)]
    assert len({a[2] for a in alone}) == len(runs)          # the runs' figures differ
    for threads in (1, 2):
        got = core.run_many(runs, threads=threads, reduce=_figs)
        assert [g[:3] for g in got] == [a[:3] for a in alone]   # bitwise, in order
        assert all(np.array_equal(g[3], a[3]) for g, a in zip(got, alone))
    # a list of blocks and a reduce: refused, naming both
    with pytest.raises(core.CoreError, match="out and reduce"):
        core.run_many(runs, out=np.empty((6, 7, 2000)), reduce=_figs)


def test_reduce_reuses_a_block_a_thread():
    runs = _runs(6, 500)
    # the blocks themselves, kept alive by the list: a new block a run would give 6
    seen = core.run_many(runs, threads=2, reduce=lambda i, r, tr: tr.u.base)
    assert all(isinstance(b, np.ndarray) and b.shape == (7, 500) for b in seen)
    assert len({id(b) for b in seen}) <= 2


@pytest.mark.e2e            # worker processes
def test_reduce_runs_in_the_process_pools_workers():
    runs = _runs(4, 1500)
    alone = [_figs(i, r, core.run_one(r)) for i, r in enumerate(runs)]
    with ProcessPoolExecutor(max_workers=2) as ex:
        got = core.run_many(runs, executor=ex, chunk=1, reduce=_figs)
    assert [g[:3] for g in got] == [a[:3] for a in alone]
    assert all(np.array_equal(g[3], a[3]) for g, a in zip(got, alone))


@pytest.mark.parametrize("chunk", [0, -1, 2.5])
def test_a_chunk_that_is_not_a_whole_number_of_runs_is_refused(chunk):
    from concurrent.futures import ThreadPoolExecutor

    runs = _runs(3, 200)
    with ThreadPoolExecutor(2) as ex:
        for reduce in (None, _figs):
            with pytest.raises(core.CoreError, match="chunk must be a whole number of runs"):
                core.run_many(runs, executor=ex, chunk=chunk, reduce=reduce)
