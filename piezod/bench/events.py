"""`piezod bench events`: how soon an awaited move returns after the axis is on target
(AsyncClient on the daemon's events, Client polling trajectory_status), against the
telemetry batch period; and how close a Group starts two daemons (figures, no pass/fail).

The on-target instant is the host's CLOCK_MONOTONIC of the first tick whose telemetry row
says on target after the move (`clock.tick0_monotonic + t`), taken from the daemon's own
record; the return is the client's CLOCK_MONOTONIC when the await or the call returns.
"""

from __future__ import annotations

import asyncio
import subprocess
import tempfile
import time
from typing import Any

import numpy as np

from piezod.client import Client
from piezod.client.aio import AsyncClient
from piezod.client.group import Group
from piezod.records import FIELD_NAMES, on_target
from piezod.testing.daemon import start_daemon

__all__ = ["bench_events", "on_target_instant", "group_starts"]

_T, _FLAGS, _TRAJ = (FIELD_NAMES.index(k) for k in ("t", "flags", "traj"))


def on_target_instant(c: Client, tid: int) -> float:
    """CLOCK_MONOTONIC (s) of the first tick on target after trajectory `tid` (from the
    daemon's ring; NaN if none is there)."""
    snap = c.call("snapshot", {"seconds": 5.0})
    rows = np.frombuffer(snap["data"], dtype=snap["dtype"]).reshape(snap["shape"])
    mine = np.flatnonzero(rows[:, _TRAJ] == tid)
    if not len(mine):
        return float("nan")
    after = rows[mine[-1] + 1:]
    hit = np.flatnonzero(on_target(after[:, _FLAGS]))
    if not len(hit):
        return float("nan")
    return c.hello()["clock"]["tick0_monotonic"] + float(after[hit[0], _T])


def _stats(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs) * 1e3
    return {"p50_ms": float(np.median(a)), "max_ms": float(a.max()), "min_ms": float(a.min())}


async def _async_moves(rd: str, targets: list[float], sync: Client) -> list[float]:
    """Each move's return after its on-target tick, s."""
    out = []
    async with AsyncClient(runtime_dir=rd) as c:
        for x in targets:
            r = await c.move_to(x, on_target=True)
            back = time.monotonic()
            out.append(back - on_target_instant(sync, r["id"]))
    return out


def group_starts(rds: list[str], tries: int, lead: float = 0.3) -> list[float]:
    """Over `tries` Group starts of a hold trajectory on each daemon: the spread (s) of the
    host instants of their first ticks, from each daemon's record."""
    clients = [Client(runtime_dir=rd) for rd in rds]
    spreads = []
    try:
        for c in clients:
            c.move_to(20e-6)                 # both inside the position limits
        g = Group(clients)
        for _ in range(tries):
            xs = [np.full(50, c.status()["setpoint"]) for c in clients]
            ids = g.load(xs)
            g.start(ids, lead=lead)
            g.wait(ids, timeout=10)
            firsts = []
            for c, tid in zip(clients, ids):
                snap = c.call("snapshot", {"seconds": 2.0})
                rows = np.frombuffer(snap["data"], dtype=snap["dtype"]).reshape(snap["shape"])
                first = rows[np.flatnonzero(rows[:, _TRAJ] == tid)[0], _T]
                firsts.append(c.hello()["clock"]["tick0_monotonic"] + float(first))
            spreads.append(max(firsts) - min(firsts))
    finally:
        for c in clients:
            c.close()
    return spreads


def bench_events(moves: int = 20, rate: float = 1000.0, tries: int = 20) -> dict[str, Any]:
    rds = [tempfile.mkdtemp(prefix="piezod-bench-ev-") for _ in range(2)]
    procs = [start_daemon(["--sim", "--rate", str(rate), "--runtime-dir", rd], rd, quiet=True)
             for rd in rds]
    try:
        for rd in rds:
            with Client(runtime_dir=rd) as d:
                d.enable()
                deadline = time.monotonic() + 5
                while d.status()["state"] != "running" and time.monotonic() < deadline:
                    time.sleep(0.01)
        with Client(runtime_dir=rds[0]) as c:
            targets = [18e-6 + 2e-6 * (k % 2) for k in range(moves)]
            lat_async = asyncio.run(_async_moves(rds[0], targets, c))
            lat_poll = []
            for x in targets:
                r = c.move_to(x, on_target=True)
                lat_poll.append(time.monotonic() - on_target_instant(c, r["id"]))
            batch = 1.0 / 20.0         # s: telemetry at its default 20 Hz
            st = c.status()
        spreads = group_starts(rds, tries)
        period = 1.0 / rate
        return {"rate_hz": rate, "moves": moves, "telemetry_batch_ms": batch * 1e3,
                "async_on_target_latency": _stats(lat_async),
                "poll_on_target_latency": _stats(lat_poll),
                "group_tries": tries, "group_spread_ms": _stats(spreads),
                "group_within_one_period": int(sum(s <= period + 1e-9 for s in spreads)),
                "rt": st["timing"]["rt"]}
    finally:
        for p in procs:
            p.terminate()
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
