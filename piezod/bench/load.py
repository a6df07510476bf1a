"""`piezod bench loop --load`: the daemon (a subprocess) with and without client load, in
alternating rounds (figures, no pass/fail)."""

from __future__ import annotations

import tempfile
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from piezod.bench.procfs import cpu_interrupts, memory_settings
from piezod.client import Client
from piezod.core.realtime import keep_cpu_for_loop
from piezod.testing.daemon import start_daemon

__all__ = ["bench_loop_load"]

SUBSCRIBERS = 4
UPLOAD_SAMPLES = 1_000_000
CONDITIONS = ("unloaded", "control", "loaded")


@dataclass
class _Run:
    """One benchmark's daemon, its main client, and what the load's clients collect."""
    rd: str
    rate: float
    seconds: float
    cpu: int
    main: Client
    rtt: list[float] = field(default_factory=list)          # status round trips under load, s
    got: list[int] = field(default_factory=lambda: [0] * SUBSCRIBERS)   # rows per subscriber
    upload: np.ndarray | None = None


def _start(rate: float, rt_priority: int, mlock: bool, cpu: int, spin: float,
           keep_awake: bool):
    rd = tempfile.mkdtemp(prefix="piezod-bench-")
    proc = start_daemon(["--sim", "--rate", str(rate), "--runtime-dir", rd, "--rt-priority",
                         str(rt_priority), *(["--mlock"] if mlock else []), "--cpu", str(cpu),
                         "--spin", repr(spin), *(["--keep-awake"] if keep_awake else [])],
                        rd, quiet=True)
    return rd, proc


def _late_over(run: _Run, secs: float) -> np.ndarray:
    """The daemon's per-tick lateness (s) over the next `secs`, from its telemetry."""
    rows, have, want = [], 0, int(secs * run.rate)
    for b in run.main.subscribe(timeout=5.0):
        rows.append(b["late"])
        have += len(b["late"])
        if have >= want:
            break
    return np.concatenate(rows)[:want]


def _stats(late: np.ndarray, rate: float) -> dict[str, Any]:
    err = np.abs(np.diff(late)) * 1e6
    return {"p50_us": float(np.percentile(err, 50)), "p99_us": float(np.percentile(err, 99)),
            "max_us": float(err.max()), "misses": int(np.sum(late > 1.0 / rate)),
            "ticks": int(len(late))}


def _measured_round(run: _Run) -> dict[str, Any]:
    """The period error over `seconds`, and the interrupts the loop's CPU took meanwhile."""
    before = cpu_interrupts(run.cpu)
    st = _stats(_late_over(run, run.seconds), run.rate)
    after = cpu_interrupts(run.cpu)
    return {**st, "interrupts": {k: after[k] - before[k] for k in after}}


def _subscriber(run: _Run, k: int, stop: threading.Event) -> None:
    with Client(runtime_dir=run.rd) as s:
        for b in s.subscribe(timeout=5.0):
            run.got[k] += len(b.data)
            if stop.is_set():
                break


def _uploader(run: _Run, stop: threading.Event) -> None:
    with Client(runtime_dir=run.rd, timeout=60.0) as u:
        while not stop.is_set():
            u.load_trajectory(x=run.upload)


def _poller(run: _Run, stop: threading.Event) -> None:
    """Status at 100 Hz, each round trip timed."""
    with Client(runtime_dir=run.rd) as p:
        while not stop.is_set():
            t0 = time.perf_counter()
            p.status()
            run.rtt.append(time.perf_counter() - t0)
            time.sleep(0.01)


def _loaded_round(run: _Run) -> dict[str, Any]:
    stop = threading.Event()
    threads = [threading.Thread(target=_subscriber, args=(run, k, stop))
               for k in range(SUBSCRIBERS)]
    threads += [threading.Thread(target=_uploader, args=(run, stop)),
                threading.Thread(target=_poller, args=(run, stop))]
    for t in threads:
        t.start()
    time.sleep(0.5)
    st = _measured_round(run)
    stop.set()
    for t in threads:
        t.join(60)
    time.sleep(0.5)     # the daemon's queues drain before the next unloaded round
    return st


def _control_round(run: _Run) -> dict[str, Any]:
    time.sleep(0.5)     # the loaded round's waits, without its clients
    st = _measured_round(run)
    time.sleep(0.5)
    return st


def _rounds(run: _Run, rounds: int) -> dict[str, list[dict[str, Any]]]:
    per: dict[str, list[dict[str, Any]]] = {k: [] for k in CONDITIONS}
    for _ in range(rounds):
        per["unloaded"].append(_measured_round(run))
        per["control"].append(_control_round(run))
        per["loaded"].append(_loaded_round(run))
    return per


def _status_rtt_unloaded(main: Client, n: int = 500) -> list[float]:
    """The status round trip without the load, back to back."""
    rtt0: list[float] = []
    for _ in range(n):
        t0 = time.perf_counter()
        main.status()
        rtt0.append(time.perf_counter() - t0)
    return rtt0


def _combined(rs: list[dict[str, Any]]) -> dict[str, Any]:
    return {"p50_us": float(np.median([r["p50_us"] for r in rs])),
            "p99_us": float(np.median([r["p99_us"] for r in rs])),
            "max_us": max(r["max_us"] for r in rs),
            "misses": sum(r["misses"] for r in rs), "ticks": sum(r["ticks"] for r in rs),
            "p99_us_per_round": [r["p99_us"] for r in rs],
            "interrupts_per_round": [r["interrupts"] for r in rs]}


def _rtt_ms(v: list[float]) -> dict[str, Any]:
    r = np.array(v) * 1e3
    return {"p50": float(np.median(r)), "p99": float(np.percentile(r, 99)), "n": len(r)}


def bench_loop_load(rate: float = 1000.0, seconds: float = 10.0,
                    rt_priority: int = 0, mlock: bool = False, cpu: int = -1,
                    spin: float = 0.0, rounds: int = 3, keep_awake: bool = False) -> dict[str, Any]:
    """The daemon (a subprocess) unloaded, then unloaded again timed like a loaded round (the
    control), then while 4 subscribers read its telemetry and a client uploads
    1,000,000-sample trajectories and polls status at 100 Hz; `rounds` times in turn,
    `seconds` each, so that a drift of this shared machine falls on every condition.
    Period error from the daemon's own per-tick lateness record; the p99 of each condition is
    the median of its rounds' p99s.  The control differs from the unloaded rounds only by
    chance: its ratio to them (`control_ratio`) is how far this machine alone moves the p99
    in this run, the floor below which `p99_ratio` cannot be read.  Also the status round
    trip, under load and without it (500 calls back to back after the rounds).  With `cpu`
    set the daemon keeps that CPU for its loop, and the clients stay off it as well (as a lab
    would keep other work off the loop's CPU), and each round counts the interrupts that CPU
    took (`cpu_interrupts`)."""
    clients_off = keep_cpu_for_loop(cpu)
    rd, proc = _start(rate, rt_priority, mlock, cpu, spin, keep_awake)
    try:
        main = Client(runtime_dir=rd, timeout=10.0)
        main.enable()
        main.move_to(15e-6)
        run = _Run(rd, rate, seconds, cpu, main)
        run.upload = 15e-6 + 1e-6 * np.sin(np.arange(UPLOAD_SAMPLES) / rate * 2 * np.pi * 0.5)
        rt = main.status()["timing"]["rt"]
        per = _rounds(run, rounds)
        rtt0 = _status_rtt_unloaded(main)
        main.call("shutdown")
        main.close()
        proc.wait(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    unloaded, control, loaded = (_combined(per[k]) for k in CONDITIONS)
    floor = max(unloaded["p99_us"], 1e-3)
    return {"rate_hz": rate, "seconds": seconds, "rounds": rounds,
            "unloaded": unloaded, "control": control, "loaded": loaded,
            "rt": {**rt, "clients_off_cpu": clients_off}, "memory": memory_settings(),
            "p99_ratio": loaded["p99_us"] / floor, "control_ratio": control["p99_us"] / floor,
            "status_rtt_ms": _rtt_ms(run.rtt), "status_rtt_unloaded_ms": _rtt_ms(rtt0),
            "subscriber_rows": run.got}
