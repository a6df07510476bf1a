"""`piezod bench soak`: the daemon (a subprocess, simulated plant) for a long run under a
client doing random valid commands and uploads; its memory (RSS), misses and replies.

A benchmark, not a test: it prints figures and says whether the RSS stayed flat (within
`flat` of its value once warmed up), whether every request was answered, and whether the
envelope ever had to cut a setpoint or an output (it should not: the daemon plans within
the limits, the envelope is the backstop).
"""

from __future__ import annotations

import collections
import os
import tempfile
import time
from typing import Any

import numpy as np

from piezod.client import Client, DaemonError, DaemonTimeout
from piezod.testing.daemon import start_daemon, stop_daemon

__all__ = ["bench_soak", "rss_bytes"]

WARMUP_FRACTION = 0.1     # of the run before the RSS reference is taken
X_LO, X_HI = 5e-6, 30e-6  # m: where the random moves and uploads go


def rss_bytes(pid: int) -> int:
    """Resident set size of process `pid` (bytes), from /proc/<pid>/status; 0 if unreadable."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def _upload(rng: np.random.Generator, rate: float) -> np.ndarray:
    """A random smooth upload (m) at the loop rate: 0.5-5 s of a slow sine around 10-25 um."""
    n = int(rng.uniform(0.5, 5.0) * rate)
    t = np.arange(n) / rate
    f = rng.uniform(0.1, 1.0)                     # Hz
    amp = rng.uniform(0.1e-6, 3e-6)               # m
    return rng.uniform(10e-6, 25e-6) + amp * np.sin(2 * np.pi * f * t)


class _Client:
    """Calls counted by outcome: ok, a coded error (by name), or no reply."""

    def __init__(self, c: Client) -> None:
        self.c = c
        self.calls = 0
        self.outcome: collections.Counter[str] = collections.Counter()

    def __call__(self, cmd: str, params: dict[str, Any] | None = None, **kw: Any) -> Any:
        self.calls += 1
        try:
            r = self.c.call(cmd, params, **kw)
        except DaemonError as exc:
            self.outcome[exc.name] += 1
            return None
        except DaemonTimeout:
            self.outcome["no reply"] += 1
            return None
        self.outcome["ok"] += 1
        return r


def _step(call: _Client, c: Client, rng: np.random.Generator, rate: float,
          loaded: list[int]) -> None:
    """One random valid command (or an upload and its start)."""
    k = rng.choice(["status", "move", "upload", "start", "stop", "abort", "cancel", "snapshot",
                    "controller", "cycle", "trajectory_status", "named"],
                   p=[.25, .15, .08, .1, .06, .06, .06, .04, .04, .03, .08, .05])
    if k == "status":
        call("status")
    elif k == "move":
        call("move_to", {"x": float(rng.uniform(X_LO, X_HI))})
    elif k == "upload":
        r = c.load_trajectory(x=_upload(rng, rate))      # raises only on a bug
        call.calls += 1
        call.outcome["ok"] += 1
        loaded.append(r["id"])
    elif k == "named":
        r = call("load_trajectory", {"name": "sine", "params": {}})
        if r:
            loaded.append(r["id"])
    elif k == "start" and loaded:
        call("start_trajectory", {"id": int(rng.choice(loaded)), "approach": True})
    elif k == "stop":
        call("stop")
    elif k == "abort":
        call("abort")
    elif k == "cancel" and loaded:
        call("cancel_trajectory", {"id": int(rng.choice(loaded))})
    elif k == "snapshot":
        call("snapshot", {"seconds": float(rng.uniform(0.1, 2.0))})
    elif k == "controller":
        g = call("get_controller")
        if g:
            call("set_controller", {"lambda1": float(g["lambda1"]) * rng.uniform(0.9, 1.1)})
    elif k == "cycle":
        call("disable_output")
        call("enable_output")
    elif k == "trajectory_status" and loaded:
        call("trajectory_status", {"id": int(rng.choice(loaded))})
    del loaded[:-50]                           # ids the client still picks from


def bench_soak(seconds: float = 3600.0, rate: float = 1000.0, seed: int = 0,
               sample_every: float = 10.0, flat: float = 0.10) -> dict[str, Any]:
    """`seconds` of random valid commands against `piezod run --sim --rate RATE`; the
    daemon's RSS every `sample_every` s; figures out (no pass/fail beyond `ok`)."""
    rd = tempfile.mkdtemp(prefix="piezod-soak-")
    os.chmod(rd, 0o700)
    proc = start_daemon(["--sim", "--rate", str(rate), "--runtime-dir", rd], rd, quiet=True)
    rng = np.random.default_rng(seed)
    rss: list[tuple[float, int]] = []
    try:
        with Client(runtime_dir=rd, timeout=5.0) as c:
            call = _Client(c)
            call("enable_output")
            loaded: list[int] = []
            t0 = time.monotonic()
            next_sample = t0
            while (now := time.monotonic()) - t0 < seconds:
                if now >= next_sample:
                    rss.append((now - t0, rss_bytes(proc.pid)))
                    next_sample += sample_every
                st = call("status")
                if st and st["state"] == "fault":
                    call("clear_fault")
                    call("enable_output")
                elif st and st["state"] == "idle":
                    call("enable_output")
                _step(call, c, rng, rate, loaded)
                time.sleep(float(rng.uniform(0.005, 0.05)))
            rss.append((time.monotonic() - t0, rss_bytes(proc.pid)))
            final = c.status()
            c.call("shutdown")
    finally:
        stop_daemon(proc)
    t = np.array([r[0] for r in rss])
    m = np.array([r[1] for r in rss], dtype=float)
    warm = m[t >= WARMUP_FRACTION * seconds]
    ref = float(warm[0]) if len(warm) else float(m[0])
    end = float(np.median(m[-3:]))
    growth = (end - ref) / ref if ref else float("nan")
    no_reply = call.outcome.get("no reply", 0)
    cuts = final.get("envelope", {})
    return {"seconds": seconds, "rate_hz": rate, "seed": seed, "requests": call.calls,
            "outcomes": dict(call.outcome), "no_reply": no_reply,
            "rss_mib": {"start": m[0] / 2**20, "reference": ref / 2**20, "end": end / 2**20,
                        "max": float(m.max()) / 2**20},
            "rss_growth": growth, "rss_flat": bool(abs(growth) <= flat), "flat_bound": flat,
            "misses": final["timing"]["misses"], "ticks": final["timing"]["ticks"],
            "p99_us": final["timing"]["p99_us"], "rt": final["timing"]["rt"],
            "envelope": cuts, "server": final["server"],
            "ok": bool(abs(growth) <= flat) and no_reply == 0}
