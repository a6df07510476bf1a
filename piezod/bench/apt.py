"""`piezod bench apt`: the daemon on the APT emulator (115200-baud wire timing, 1 ms latency
timer), the highest loop rate it holds without misses beside the bound computed from bytes
on the wire and latency, tracking at each rate held, and the APT parser's throughput.

Tracking is given twice for the paper's sine:
- recorded (`iae_sine`, `max_abs_sine`): each sample the loop used against the reference at
  its tick, as the daemon records it; the samples are a tick or two old, so this is not the
  stage's error;
- true (`true_iae_sine`, `true_max_abs_sine`): the emulated stage's true position against the
  reference at the same instant.  The emulator keeps the stage's true position at every step
  of its plant (10 kHz, `truth FILE`); the daemon's record time t of tick k (s since the
  loop's start) is the instant t0_ns + t * 1e9 on CLOCK_MONOTONIC, t0_ns from the backend's
  status (`loop_clock`), the emulator's clock too; the truth is interpolated linearly there.
Beside them, the backend's own estimates of its delays over the hold (status `sample_age`
p50 and `actuator_delay`), in ticks."""

from __future__ import annotations

import random
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from piezod.hw.apt import codec
from piezod.hw.apt.link_budget import LinkBudget
from piezod.testing.apt import EmulatorProcess, apt_config
from piezod.testing.daemon import start_daemon, stop_daemon
from piezod.client import Client

__all__ = ["bench_apt", "bench_parser"]


def bench_parser(frames: int = 200_000, repeats: int = 5) -> dict[str, Any]:
    """Frames per second through Parser.feed in 64-byte chunks, and what a burst of garbage
    costs: bytes dropped and frames lost after 10 kB of random bytes."""
    one = codec.pack(codec.MsgId.PZ_GET_TSG_READING, 1234, 0, to_host=True)
    data = one * frames
    times = []
    for _ in range(repeats):
        p = codec.Parser()
        t0 = time.perf_counter()
        n = 0
        for i in range(0, len(data), 64):
            for _f in p.feed(data[i:i + 64]):
                n += 1
        times.append(time.perf_counter() - t0)
        assert n == frames
    rnd = random.Random(0)
    garbage = bytes(rnd.randrange(256) for _ in range(10_000))
    p = codec.Parser()
    got = list(p.feed(garbage + one * 100))
    tail = sum(1 for f in got if f.encode() == one)
    return {"frames_per_s": frames / statistics.median(times), "garbage_bytes": len(garbage),
            "dropped_bytes": p.dropped, "frames_after_garbage": tail, "frames_sent_after": 100,
            "spurious_frames": len(got) - tail}


def _hold(c: Client, seconds: float) -> dict[str, Any]:
    """Hold a position for `seconds`: misses, replies lost, samples per tick, and the
    backend's delays at its end (over its last second)."""
    s0 = c.status()
    time.sleep(seconds)            # the measuring window itself
    s1 = c.status()
    ticks = s1["timing"]["ticks"] - s0["timing"]["ticks"]
    b = s1["backend"]
    age, act = b.get("sample_age"), b.get("actuator_delay")
    return {"ticks": ticks, "misses": s1["timing"]["misses"] - s0["timing"]["misses"],
            "no_reply": b["no_reply"] - s0["backend"]["no_reply"],
            "late_requests": b.get("late_requests", 0) - s0["backend"].get("late_requests", 0),
            "samples": b["samples"] - s0["backend"]["samples"],
            "state": s1["state"],
            "sample_age_ticks": age["p50_ticks"] if age else None,
            "sample_age_p99_ticks": age["p99_ticks"] if age else None,
            "sample_age_ms": age["p50_ms"] if age else None,
            "actuator_delay_ticks": act["ticks"] if act else None,
            "actuator_delay_ms": act["ms"] if act else None,
            "round_trip_ms": b.get("round_trip_ms"), "request_lead_ms": b.get("request_lead_ms")}


def _fed(h: dict[str, Any]) -> bool:
    """The loop ran, and 99 % of its ticks had a new sample."""
    return h["state"] == "running" and h["samples"] >= 0.99 * h["ticks"]


def _held(h: dict[str, Any]) -> bool:
    """A rate held: fed, no tick missed, at most 0.1 % of the requests unanswered."""
    return _fed(h) and h["misses"] == 0 and h["no_reply"] <= 0.001 * h["ticks"]


def true_tracking(t: np.ndarray, x_d: np.ndarray, t0_ns: int, truth_t_ns: np.ndarray,
                  truth_x: np.ndarray) -> tuple[float, float]:
    """The true IAE (m s) and max |e| (m) of a run: the stage's true position (truth_x, m, at
    truth_t_ns, CLOCK_MONOTONIC ns) at each tick's instant t0_ns + t * 1e9 (t: the record's
    times, s since the loop's start), against the reference x_d (m) of that tick."""
    at = t0_ns + np.round(t * 1e9).astype(np.int64)
    if len(at) == 0 or at[0] < truth_t_ns[0] or at[-1] > truth_t_ns[-1]:
        raise RuntimeError("the emulator's truth does not cover the run")
    x = np.interp((at - truth_t_ns[0]).astype(float), (truth_t_ns - truth_t_ns[0]).astype(float),
                  truth_x)
    e = x - x_d
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    return float(np.sum(np.abs(e)) * dt), float(np.max(np.abs(e)))


def bench_apt(seconds: float = 3.0, latency: float = 1e-3, rt_priority: int = 50,
              rates: list[float] | None = None, latency_mode: str = "periodic"
              ) -> dict[str, Any]:
    """The link is what is measured, so the daemon's loop asks for SCHED_FIFO at
    `rt_priority` (refused -> it runs without, and `rt` in the result says so).  `rates`
    (Hz): those, in order, instead of fractions of the bound; either way it stops at the
    first rate not held.  `latency_mode`: the emulator's latency timer (wire.py)."""
    from piezod.offline.simulate import simulate

    budget = LinkBudget(latency_timer=latency)
    bound = budget.max_rate
    fractions = (0.6, 0.7, 0.8, 0.85, 0.9, 0.95, 1.0)
    todo = list(rates) if rates else [float(int(bound * f)) for f in fractions]
    trials = []
    best = None
    rt: dict[str, str] = {}
    with tempfile.TemporaryDirectory(prefix="piezod-bench-apt-") as tmp:
        tmp_p = Path(tmp)
        emu = EmulatorProcess(tmp_p / "dev", "--latency", str(latency),
                              "--latency-mode", latency_mode)
        try:
            for rate in todo:
                cfg = apt_config(tmp_p, emu, rate,
                                 extra=f"[realtime]\npriority = {rt_priority}\n")
                proc = start_daemon(["--config", str(cfg)], tmp_p / "rt")
                try:
                    with Client(runtime_dir=tmp_p / "rt", timeout=5.0) as c:
                        c.enable()
                        c.move_to(20e-6, wait=True)
                        h = _hold(c, seconds)
                        if _fed(h) and not _held(h):
                            # the samples came but the loop missed a tick or a reply was
                            # lost: this shared VM stalls now and then (docs/apt.md); the
                            # hold is measured once more, and both are reported
                            first = h
                            h = _hold(c, seconds)
                            h["first_try"] = first
                        rt = c.status()["timing"]["rt"]
                        ok = _held(h)
                        h.update(rate_hz=rate, held=ok)
                        if ok:
                            r = c.run_trajectory("sine")
                            h.update(iae_sine=r.iae, max_abs_sine=r.max_abs)
                            t0_ns = c.status()["backend"]["loop_clock"]["t0_ns"]
                            span = float(r.t[-1] - r.t[0]) + 5.0 if len(r.t) else 5.0
                            tt, tx = emu.truth(tmp_p / "truth.csv", span)
                            h["true_iae_sine"], h["true_max_abs_sine"] = true_tracking(
                                r.t, r.x_d, t0_ns, tt, tx)
                            if best is None or rate > best["rate_hz"]:
                                best = h
                        trials.append(h)
                finally:
                    stop_daemon(proc)
                if not ok:
                    break
        finally:
            emu.close()
    sim = simulate("pk4fyc2", "smcpe-pid", "sine", 1000.0, noise=2e-9)
    return {"max_rate_hz": best["rate_hz"] if best else 0.0, "bound_hz": bound,
            "ratio": (best["rate_hz"] / bound) if best else 0.0,
            "iae_sine": best.get("iae_sine") if best else None,
            "max_abs_sine": best.get("max_abs_sine") if best else None,
            "true_iae_sine": best.get("true_iae_sine") if best else None,
            "true_max_abs_sine": best.get("true_max_abs_sine") if best else None,
            "sample_age_ticks": best.get("sample_age_ticks") if best else None,
            "actuator_delay_ticks": best.get("actuator_delay_ticks") if best else None,
            "latency_mode": latency_mode,
            "iae_sim_1khz": sim.metrics["iae"], "latency_timer_s": latency,
            "seconds_per_rate": seconds, "trials": trials, "rt": rt, "parser": bench_parser()}
