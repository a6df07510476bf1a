"""`python -m piezod.bluesky.bench`: what the ophyd-async device costs (figures, no pass/fail).

- **Move-to-done latency**: for each of `moves` moves, `PiezodAxis.set(x)` awaited on the
  RunEngine's event loop; the instant its status is done (time.monotonic() in its callback)
  against the `monotonic` field of the daemon's own `on_target` event for that move (both
  CLOCK_MONOTONIC, s).  The same for `AsyncClient.move_to(x, on_target=True)` alone, beside it.
- **Scan wall time**: `bp.scan([axis], axis, a, b, points)` run by a RunEngine, against the same
  points moved to one after another with `Client.move_to(x, on_target=True)`.

A simulated daemon is started in a fresh runtime directory unless `--runtime-dir` names one
that is running (its output enabled and the axis inside its limits first).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import tempfile
import time
from typing import Any

import numpy as np
import zmq
import zmq.asyncio

from piezod.bluesky.axis import PiezodAxis
from piezod.client import EVENTS, Client, read_event
from piezod.testing.daemon import start_daemon, stop_daemon

__all__ = ["bench_bluesky", "main"]

HOME = 20e-6             # m


def _stats(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs) * 1e3
    return {"median_ms": round(float(np.median(a)), 3), "max_ms": round(float(a.max()), 3),
            "min_ms": round(float(a.min()), 3), "n": int(len(a))}


class _Events:
    """The daemon's events, kept from the moment this is made (one SUB, drained per move)."""

    def __init__(self, endpoint: str) -> None:
        self.sock = zmq.asyncio.Context.instance().socket(zmq.SUB)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.SUBSCRIBE, EVENTS)
        self.sock.connect(endpoint)

    async def on_target_of(self, tid: int, timeout: float = 5.0) -> dict[str, Any]:
        """The on_target event (true) of trajectory `tid`, s on CLOCK_MONOTONIC in it."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not await self.sock.poll(int(left * 1000) + 1):
                raise TimeoutError(f"no on_target event for trajectory {tid} in {timeout} s")
            ev = read_event(await self.sock.recv_multipart())
            if ev and ev["event"] == "on_target" and ev.get("on_target") and ev.get("id") == tid:
                return ev

    async def started_move(self, timeout: float = 5.0) -> int:
        """The id of the next `started` event of a move."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not await self.sock.poll(int(left * 1000) + 1):
                raise TimeoutError(f"no started event in {timeout} s")
            ev = read_event(await self.sock.recv_multipart())
            if ev and ev["event"] == "started" and ev.get("kind") == "move":
                return int(ev["id"])

    def close(self) -> None:
        self.sock.close(0)


async def _latencies(axis: PiezodAxis, targets: list[float]) -> dict[str, list[float]]:
    ev = _Events(axis.client.telemetry_endpoint)
    out: dict[str, list[float]] = {"adapter": [], "async_client": []}
    try:
        await asyncio.sleep(0.2)        # the SUB joined (events are not replayed)
        for x in targets:
            done: list[float] = []
            st = axis.set(x)
            st.add_callback(lambda _s: done.append(time.monotonic()))
            await st
            tid = await ev.started_move()
            on = await ev.on_target_of(tid)
            out["adapter"].append(done[0] - float(on["monotonic"]))
        for x in targets:
            r = await axis.client.move_to(x, on_target=True)
            back = time.monotonic()
            on = await ev.on_target_of(int(r["id"]))
            out["async_client"].append(back - float(on["monotonic"]))
    finally:
        ev.close()
    return out


def bench_bluesky(moves: int = 20, points: int = 100, step: float = 10e-9,
                  rate: float = 1000.0, runtime_dir: str | None = None) -> dict[str, Any]:
    """The figures (see the module's doc); `step` (m) between scan points and moves."""
    from bluesky import RunEngine
    import bluesky.plans as bp
    from bluesky.run_engine import call_in_bluesky_event_loop
    from ophyd_async.core import init_devices

    proc = None
    if runtime_dir is None:
        runtime_dir = tempfile.mkdtemp(prefix="piezod-bench-bs-")
        proc = start_daemon(["--sim", "--rate", str(rate), "--runtime-dir", runtime_dir],
                            runtime_dir, quiet=True)
    try:
        with Client(runtime_dir=runtime_dir) as c:
            c.enable()
            deadline = time.monotonic() + 5
            while c.status()["state"] != "running":
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the daemon in {runtime_dir} did not close the loop")
                time.sleep(0.01)
            c.move_to(HOME, on_target=True)
            RE = RunEngine({})
            with init_devices():
                axis = PiezodAxis(runtime_dir=runtime_dir)
            targets = [HOME + step * (k % 2 + 1) for k in range(moves)]
            lat = call_in_bluesky_event_loop(_latencies(axis, targets), timeout=600)
            c.move_to(HOME, on_target=True)
            xs = HOME + step * np.arange(points)
            t0 = time.perf_counter()
            RE(bp.scan([axis], axis, float(xs[0]), float(xs[-1]), points))
            scan_s = time.perf_counter() - t0
            c.move_to(HOME, on_target=True)
            t0 = time.perf_counter()
            for x in xs:
                c.move_to(float(x), on_target=True)
            direct_s = time.perf_counter() - t0
            st = c.status()
        return {"rate_hz": rate, "moves": moves, "step_m": step,
                "set_done_after_on_target_event": _stats(lat["adapter"]),
                "async_client_after_on_target_event": _stats(lat["async_client"]),
                "scan_points": points, "bp_scan_s": round(scan_s, 3),
                "client_move_to_s": round(direct_s, 3),
                "scan_overhead_per_point_ms": round((scan_s - direct_s) / points * 1e3, 3),
                "on_target_settle_s": st["on_target_settle"],
                "on_target_tolerance_m": st["on_target_tolerance"]}
    finally:
        if proc is not None:
            stop_daemon(proc)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m piezod.bluesky.bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--moves", type=int, default=20, help="moves timed (default 20)")
    ap.add_argument("--points", type=int, default=100, help="scan points (default 100)")
    ap.add_argument("--step", type=float, default=10e-9, help="m between points (1e-8)")
    ap.add_argument("--rate", type=float, default=1000.0, help="loop rate, Hz (1000)")
    ap.add_argument("--runtime-dir", help="a running daemon's directory (default: start one)")
    a = ap.parse_args(argv)
    for name, v, lo in (("--moves", a.moves, 1), ("--points", a.points, 2)):
        if v < lo:
            ap.error(f"{name} must be at least {lo}, got {v}")
    if not (np.isfinite(a.step) and 0 < a.step <= 1e-6):
        ap.error(f"--step must be in (0, 1e-6] m, got {a.step!r}")
    if not (np.isfinite(a.rate) and a.rate > 0):
        ap.error(f"--rate must be a positive number of Hz, got {a.rate!r}")
    print(json.dumps(bench_bluesky(a.moves, a.points, a.step, a.rate, a.runtime_dir),
                     indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
