"""Benchmarks that print figures (no pass/fail): `piezod bench core`."""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np

from piezod import core, references
from piezod.offline import pyref
from piezod.hw.sim import SimBackend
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

    def batch(out: np.ndarray | None = trace_out, isa: str = "auto") -> None:
        p = core.Plant(preset.plant, opts, rate, x0=float(xd[0]), seed=1)
        c = core.Controller(cp, preset.model, rate, float(xd[0]), p.u0)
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
    pl_s = _median_time(plant_only, repeats)
    pq_s = _median_time(lambda: plant_only(PlantOptions()), repeats)   # without sensor noise
    p_s = _median_time(py_steps, max(3, repeats // 2))
    step_ns = c_s / n * 1e9
    python_step_ns = p_s / m * 1e9
    return {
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
        "rate_hz": rate,
        "ticks": n,
        "repeats": repeats,
        "controller": "smcpe-pid",
        "plant": plant,
        "substeps": opts.substeps_for(preset.plant, rate),
    }


def _period_stats(wake_s: np.ndarray, period: float) -> dict[str, Any]:
    """Period error = |interval between consecutive wake-ups - period|, in us; a miss is a
    wake-up more than one period after its deadline (or an interval over two periods)."""
    err = np.abs(np.diff(wake_s) - period) * 1e6
    return {"p50_us": float(np.percentile(err, 50)), "p99_us": float(np.percentile(err, 99)),
            "max_us": float(err.max()), "ticks": int(len(wake_s))}


def bench_loop(rate: float = 1000.0, seconds: float = 5.0, rt_priority: int = 0,
               spin: float = 0.0) -> dict[str, Any]:
    """Period error (lateness of each wake-up past its deadline) of the daemon's loop on the
    simulated plant, beside a C loop doing only the same absolute-deadline waits and a naive
    Python `time.sleep(period)` loop, run one after the other in this process."""
    import threading
    import time as _time

    from piezod._core import ffi, lib
    from piezod.core.rtloop import LoopConfig, RtLoop, rt_settings

    n = int(rate * seconds)
    period = 1.0 / rate
    ideal = np.arange(n) * period
    # (a) the C reference, on a thread of its own like the daemon's loop
    late = np.zeros(n, dtype=np.int64)
    out: dict[str, Any] = {}

    def ref() -> None:
        out["rt"] = lib.pz_ref_loop(int(round(1e9 / rate)), int(round(spin * 1e9)), n,
                                    ffi.cast("long long *", ffi.from_buffer(late)), rt_priority)

    th = threading.Thread(target=ref)
    th.start()
    th.join()
    c_ref = _period_stats(ideal + late * 1e-9, period)
    c_ref["misses"] = int(np.sum(late * 1e-9 > period))
    # (b) the daemon's loop: C loop thread + simulated plant + SMCPE-PID, closed loop
    preset = load_preset("pk4fyc2")
    x0 = 10e-6
    pl = core.Plant(preset.plant, PlantOptions(noise_rms=2e-9), rate, x0=x0)
    ct = core.Controller(default_gains("smcpe-pid"), preset.model, rate, x0, pl.u0)
    loop = RtLoop(LoopConfig(rate=rate, ring_seconds=seconds + 1, rt_priority=rt_priority,
                             safe_u=pl.u0, spin=spin), SimBackend(pl), ct)
    loop.start()
    loop.enable()
    while loop.seq < n:
        _time.sleep(0.05)
    loop.shutdown(hold=False)
    loop.join(5.0)
    rows = loop.records(0, n)
    daemon = _period_stats(ideal + rows[:, 8], period)
    daemon["misses"] = int(np.sum(rows[:, 8] > period))
    tm = loop.timing()
    daemon["rt"], daemon["compute_max_us"] = tm["rt"], tm["compute_max_us"]
    # (c) naive Python: sleep one period each time
    wake = np.empty(n)
    for i in range(n):
        _time.sleep(period)
        wake[i] = _time.monotonic()
    naive = _period_stats(wake, period)
    naive["misses"] = int(np.sum(np.diff(wake) > 2 * period))
    return {"rate_hz": rate, "seconds": seconds, "daemon": daemon, "c_reference": c_ref,
            "naive": naive,
            "c_reference_rt": {**rt_settings(out.get("rt", 0)), "spin_us": spin * 1e6},
            "p99_ratio": daemon["p99_us"] / max(c_ref["p99_us"], 1e-3)}


# /proc/interrupts rows counted per CPU by the load benchmark: the local timer, rescheduling
# and function-call IPIs, TLB shootdowns, and the sum of the device interrupts
_INTERRUPT_ROWS = {"LOC:": "timer", "RES:": "reschedule", "CAL:": "function_call", "TLB:": "tlb"}


def cpu_interrupts(cpu: int) -> dict[str, int]:
    """Interrupts taken so far by `cpu` (Linux /proc/interrupts), by kind; {} for no such
    CPU or where the file cannot be read."""
    out = dict.fromkeys(list(_INTERRUPT_ROWS.values()) + ["devices"], 0)
    try:
        with open("/proc/interrupts") as f:
            ncpu = len(f.readline().split())
            if not 0 <= cpu < ncpu:
                return {}
            for line in f:
                fields = line.split()
                if len(fields) <= ncpu:
                    continue
                try:
                    n = int(fields[1 + cpu])
                except ValueError:
                    continue
                if fields[0] in _INTERRUPT_ROWS:
                    out[_INTERRUPT_ROWS[fields[0]]] += n
                elif fields[0].rstrip(":").isdigit():
                    out["devices"] += n
    except OSError:
        return {}
    return out


def memory_settings() -> dict[str, Any]:
    """The machine's memory settings that moved the load benchmark's figures here: free page
    reporting (a virtual machine handing its free memory back to the host, in blocks of
    2^order pages; None where no device reports) and transparent huge pages."""
    out: dict[str, Any] = {"free_page_reporting_order": None, "transparent_hugepage": None}
    try:
        with open("/proc/interrupts") as f:
            reporting = any("reporting_vq" in line for line in f)
        if reporting:
            with open("/sys/module/page_reporting/parameters/page_reporting_order") as f:
                out["free_page_reporting_order"] = int(f.read())
    except (OSError, ValueError):
        pass
    try:
        with open("/sys/kernel/mm/transparent_hugepage/enabled") as f:
            thp = f.read()
        out["transparent_hugepage"] = thp[thp.index("[") + 1:thp.index("]")]
    except (OSError, ValueError):
        pass
    return out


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
    import tempfile
    import threading
    import time as _time

    from piezod.client import Client
    from piezod.testing.daemon import start_daemon
    from piezod.core.realtime import keep_cpu_for_loop

    clients_off = keep_cpu_for_loop(cpu)

    rd = tempfile.mkdtemp(prefix="piezod-bench-")
    proc = start_daemon(["--sim", "--rate", str(rate), "--runtime-dir", rd, "--rt-priority",
                         str(rt_priority), *(["--mlock"] if mlock else []), "--cpu", str(cpu),
                         "--spin", repr(spin), *(["--keep-awake"] if keep_awake else [])],
                        rd, quiet=True)
    try:
        main = Client(runtime_dir=rd, timeout=10.0)
        main.enable()
        main.move_to(15e-6)

        def late_over(secs: float) -> np.ndarray:
            rows, have, want = [], 0, int(secs * rate)
            for b in main.subscribe(timeout=5.0):
                rows.append(b["late"])
                have += len(b["late"])
                if have >= want:
                    break
            return np.concatenate(rows)[:want]

        def stats(late: np.ndarray) -> dict[str, Any]:
            err = np.abs(np.diff(late)) * 1e6
            return {"p50_us": float(np.percentile(err, 50)), "p99_us": float(np.percentile(err, 99)),
                    "max_us": float(err.max()), "misses": int(np.sum(late > 1.0 / rate)),
                    "ticks": int(len(late))}

        def measured_round() -> dict[str, Any]:
            # the period error over `seconds`, and the interrupts the loop's CPU took meanwhile
            before = cpu_interrupts(cpu)
            st = stats(late_over(seconds))
            after = cpu_interrupts(cpu)
            return {**st, "interrupts": {k: after[k] - before[k] for k in after}}

        rtt: list[float] = []
        got = [0] * 4
        x = 15e-6 + 1e-6 * np.sin(np.arange(1_000_000) / rate * 2 * np.pi * 0.5)

        def loaded_round() -> dict[str, Any]:
            stop = threading.Event()

            def subscriber(k: int) -> None:
                with Client(runtime_dir=rd) as s:
                    for b in s.subscribe(timeout=5.0):
                        got[k] += len(b.data)
                        if stop.is_set():
                            break

            def uploader() -> None:
                with Client(runtime_dir=rd, timeout=60.0) as u:
                    while not stop.is_set():
                        u.load_trajectory(x=x)

            def poller() -> None:
                with Client(runtime_dir=rd) as p:
                    while not stop.is_set():
                        t0 = _time.perf_counter()
                        p.status()
                        rtt.append(_time.perf_counter() - t0)
                        _time.sleep(0.01)

            threads = [threading.Thread(target=subscriber, args=(k,)) for k in range(4)]
            threads += [threading.Thread(target=uploader), threading.Thread(target=poller)]
            for t in threads:
                t.start()
            _time.sleep(0.5)
            st = measured_round()
            stop.set()
            for t in threads:
                t.join(60)
            _time.sleep(0.5)     # the daemon's queues drain before the next unloaded round
            return st

        def control_round() -> dict[str, Any]:
            _time.sleep(0.5)     # the loaded round's waits, without its clients
            st = measured_round()
            _time.sleep(0.5)
            return st

        rt = main.status()["timing"]["rt"]
        per: dict[str, list[dict[str, Any]]] = {"unloaded": [], "control": [], "loaded": []}
        for _ in range(rounds):
            per["unloaded"].append(measured_round())
            per["control"].append(control_round())
            per["loaded"].append(loaded_round())
        rtt0: list[float] = []        # the status round trip without the load, back to back
        for _ in range(500):
            t0 = _time.perf_counter()
            main.status()
            rtt0.append(_time.perf_counter() - t0)
        main.call("shutdown")
        main.close()
        proc.wait(timeout=20)

        def combined(rs: list[dict[str, Any]]) -> dict[str, Any]:
            return {"p50_us": float(np.median([r["p50_us"] for r in rs])),
                    "p99_us": float(np.median([r["p99_us"] for r in rs])),
                    "max_us": max(r["max_us"] for r in rs),
                    "misses": sum(r["misses"] for r in rs), "ticks": sum(r["ticks"] for r in rs),
                    "p99_us_per_round": [r["p99_us"] for r in rs],
                    "interrupts_per_round": [r["interrupts"] for r in rs]}

        unloaded, control, loaded = (combined(per[k]) for k in ("unloaded", "control", "loaded"))
        floor = max(unloaded["p99_us"], 1e-3)

        def rtt_ms(v: list[float]) -> dict[str, Any]:
            r = np.array(v) * 1e3
            return {"p50": float(np.median(r)), "p99": float(np.percentile(r, 99)), "n": len(r)}

        return {"rate_hz": rate, "seconds": seconds, "rounds": rounds,
                "unloaded": unloaded, "control": control, "loaded": loaded,
                "rt": {**rt, "clients_off_cpu": clients_off}, "memory": memory_settings(),
                "p99_ratio": loaded["p99_us"] / floor, "control_ratio": control["p99_us"] / floor,
                "status_rtt_ms": rtt_ms(rtt), "status_rtt_unloaded_ms": rtt_ms(rtt0),
                "subscriber_rows": got}
    finally:
        if proc.poll() is None:
            proc.kill()


def bench_telemetry(rate: float = 10000.0, seconds: float = 60.0, subscribers: int = 4
                    ) -> dict[str, Any]:
    """Telemetry completeness: `subscribers` clients read every batch for `seconds` while one
    more subscribes and stalls (reads nothing after its first block); sequence gaps per
    subscriber, from the batches' sequence numbers."""
    import subprocess
    import tempfile
    import threading
    import time as _time

    import zmq

    from piezod.client import Client
    from piezod.testing.daemon import start_daemon

    rd = tempfile.mkdtemp(prefix="piezod-bench-tel-")
    proc = start_daemon(["--sim", "--rate", str(rate), "--runtime-dir", rd], rd, quiet=True)
    try:
        results: list[dict[str, Any]] = [{} for _ in range(subscribers)]
        t_end = _time.monotonic() + seconds

        def reader(k: int) -> None:
            rows = gaps = blocks = 0
            first = last = None
            with Client(runtime_dir=rd) as s:
                for b in s.subscribe(timeout=5.0):
                    if first is None:
                        first = b.seq
                    elif b.gap:
                        gaps += b.gap
                    rows += len(b.data)
                    blocks += 1
                    last = b.seq + len(b.data)
                    if _time.monotonic() >= t_end:
                        break
            results[k] = {"rows": rows, "blocks": blocks, "gap_rows": gaps,
                          "span_rows": (last - first) if first is not None else 0}

        # the stalled subscriber: a raw SUB socket that reads one message and then sleeps
        ctx = zmq.Context.instance()
        stalled = ctx.socket(zmq.SUB)
        stalled.setsockopt(zmq.RCVHWM, 10)
        stalled.setsockopt(zmq.SUBSCRIBE, b"telemetry/")
        with Client(runtime_dir=rd) as c:
            stalled.connect(c.telemetry_endpoint)
        threads = [threading.Thread(target=reader, args=(k,)) for k in range(subscribers)]
        for t in threads:
            t.start()
        stalled.recv_multipart()
        for t in threads:
            t.join(seconds + 30)
        # what the stalled one has queued now is all it will ever get of the run
        queued = 0
        while stalled.poll(0):
            stalled.recv_multipart()
            queued += 1
        stalled.close(0)
        with Client(runtime_dir=rd) as c:
            st = c.status()
        return {"rate_hz": rate, "seconds": seconds, "subscribers": results,
                "complete": all(r.get("gap_rows", 1) == 0 and r.get("rows", 0) >= r.get("span_rows", 1)
                                for r in results),
                "stalled_messages_kept": queued, "loop_misses": st["timing"]["misses"],
                "server": st["server"]}
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
