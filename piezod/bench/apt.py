"""`piezod bench apt`: the daemon on the APT emulator (115200-baud wire timing, 1 ms latency
timer), the highest loop rate it holds without misses beside the bound computed from bytes
on the wire and latency, tracking at that rate, and the APT parser's throughput."""

from __future__ import annotations

import random
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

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
    """Hold a position for `seconds`: misses, replies lost, samples per tick."""
    s0 = c.status()
    time.sleep(seconds)            # the measuring window itself
    s1 = c.status()
    ticks = s1["timing"]["ticks"] - s0["timing"]["ticks"]
    return {"ticks": ticks, "misses": s1["timing"]["misses"] - s0["timing"]["misses"],
            "no_reply": s1["backend"]["no_reply"] - s0["backend"]["no_reply"],
            "samples": s1["backend"]["samples"] - s0["backend"]["samples"],
            "state": s1["state"]}


def bench_apt(seconds: float = 3.0, latency: float = 1e-3, rt_priority: int = 50
              ) -> dict[str, Any]:
    """The link is what is measured, so the daemon's loop asks for SCHED_FIFO at
    `rt_priority` (refused -> it runs without, and `rt` in the result says so)."""
    from piezod.offline.simulate import simulate

    budget = LinkBudget(latency_timer=latency)
    bound = budget.max_rate
    fractions = (0.6, 0.7, 0.8, 0.85, 0.9, 0.95, 1.0)
    trials = []
    best = None
    rt: dict[str, str] = {}
    with tempfile.TemporaryDirectory(prefix="piezod-bench-apt-") as tmp:
        tmp_p = Path(tmp)
        emu = EmulatorProcess(tmp_p / "dev", "--latency", str(latency))
        try:
            for f in fractions:
                rate = float(int(bound * f))
                cfg = apt_config(tmp_p, emu, rate,
                                 extra=f"[realtime]\npriority = {rt_priority}\n")
                proc = start_daemon(["--config", str(cfg)], tmp_p / "rt")
                try:
                    with Client(runtime_dir=tmp_p / "rt", timeout=5.0) as c:
                        c.enable()
                        c.move_to(20e-6, wait=True)
                        h = _hold(c, seconds)
                        rt = c.status()["timing"]["rt"]
                        ok = (h["misses"] == 0 and h["no_reply"] == 0 and h["state"] == "running"
                              and h["samples"] >= 0.99 * h["ticks"])
                        h.update(rate_hz=rate, held=ok)
                        if ok:
                            r = c.run_trajectory("sine")
                            h.update(iae_sine=r.iae, max_abs_sine=r.max_abs)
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
            "iae_sim_1khz": sim.metrics["iae"], "latency_timer_s": latency,
            "seconds_per_rate": seconds, "trials": trials, "rt": rt, "parser": bench_parser()}
