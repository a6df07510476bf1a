"""`piezod bench loop`: the daemon's loop on the simulated plant, in this process, beside a C
loop doing only the same waits and a naive `time.sleep` loop (figures, no pass/fail)."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from piezod import core
from piezod.records import FIELD_NAMES
from piezod.core.reference_loop import reference_loop
from piezod.core.rtloop import LoopConfig, RtLoop, rt_settings
from piezod.gains import default_gains
from piezod.hw.sim import SimBackend
from piezod.params import PlantOptions, load_preset

__all__ = ["bench_loop"]

_LATE = FIELD_NAMES.index("late")     # the record's column of each tick's lateness, s


def _period_stats(wake_s: np.ndarray, period: float) -> dict[str, Any]:
    """Period error = |interval between consecutive wake-ups - period|, in us; a miss is a
    wake-up more than one period after its deadline (or an interval over two periods)."""
    err = np.abs(np.diff(wake_s) - period) * 1e6
    return {"p50_us": float(np.percentile(err, 50)), "p99_us": float(np.percentile(err, 99)),
            "max_us": float(err.max()), "ticks": int(len(wake_s))}


def _c_reference(rate: float, n: int, rt_priority: int, spin: float
                 ) -> tuple[dict[str, Any], int]:
    """The C reference loop's period error, and the PZ_RT_* bits it ran with."""
    period = 1.0 / rate
    late = np.zeros(n, dtype=np.int64)
    out: dict[str, Any] = {}

    def ref() -> None:      # on a thread of its own, like the daemon's loop
        try:
            out["rt"] = reference_loop(int(round(1e9 / rate)), int(round(spin * 1e9)), late,
                                       rt_priority)
        except Exception as e:      # raised again on the caller's thread
            out["error"] = e

    th = threading.Thread(target=ref)
    th.start()
    th.join()
    if "error" in out:
        raise out["error"]
    st = _period_stats(np.arange(n) * period + late * 1e-9, period)
    st["misses"] = int(np.sum(late * 1e-9 > period))
    return st, out["rt"]


def _daemon_loop(rate: float, seconds: float, n: int, rt_priority: int, spin: float
                 ) -> dict[str, Any]:
    """The daemon's loop: the C loop thread + simulated plant + SMCPE-PID, closed loop."""
    period = 1.0 / rate
    preset = load_preset("pk4fyc2")
    x0 = 10e-6
    pl = core.Plant(preset.plant, PlantOptions(noise_rms=2e-9), rate, x0=x0)
    ct = core.Controller(default_gains("smcpe-pid"), preset.model, rate, x0, pl.u0)
    loop = RtLoop(LoopConfig(rate=rate, ring_seconds=seconds + 1, rt_priority=rt_priority,
                             safe_u=pl.u0, spin=spin), SimBackend(pl), ct)
    loop.start()
    loop.enable()
    while loop.seq < n:
        time.sleep(0.05)
    loop.shutdown(hold=False)
    loop.join(5.0)
    late = loop.records(0, n)[:, _LATE]
    st = _period_stats(np.arange(n) * period + late, period)
    st["misses"] = int(np.sum(late > period))
    tm = loop.timing()
    st["rt"], st["compute_max_us"] = tm["rt"], tm["compute_max_us"]
    return st


def _naive(rate: float, n: int) -> dict[str, Any]:
    """Naive Python: sleep one period each time."""
    period = 1.0 / rate
    wake = np.empty(n)
    for i in range(n):
        time.sleep(period)
        wake[i] = time.monotonic()
    st = _period_stats(wake, period)
    st["misses"] = int(np.sum(np.diff(wake) > 2 * period))
    return st


def bench_loop(rate: float = 1000.0, seconds: float = 5.0, rt_priority: int = 0,
               spin: float = 0.0) -> dict[str, Any]:
    """Period error (lateness of each wake-up past its deadline) of the daemon's loop on the
    simulated plant, beside a C loop doing only the same absolute-deadline waits and a naive
    Python `time.sleep(period)` loop, run one after the other in this process."""
    n = int(rate * seconds)
    c_ref, ref_rt = _c_reference(rate, n, rt_priority, spin)
    daemon = _daemon_loop(rate, seconds, n, rt_priority, spin)
    naive = _naive(rate, n)
    return {"rate_hz": rate, "seconds": seconds, "daemon": daemon, "c_reference": c_ref,
            "naive": naive,
            "c_reference_rt": {**rt_settings(ref_rt), "spin_us": spin * 1e6},
            "p99_ratio": daemon["p99_us"] / max(c_ref["p99_us"], 1e-3)}
