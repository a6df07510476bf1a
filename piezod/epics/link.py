"""One axis's link to its daemon: requests on an `AsyncClient`, and one SUB on the daemon's
PUB for telemetry (positions), status (2 Hz) and events (moves done, on target, faults).
Nothing here imports caproto.

Everything SI: m, s.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from pathlib import Path
from typing import Any, Callable

import msgpack
import zmq
import zmq.asyncio

from piezod.client import EVENTS, DaemonError, DaemonTimeout, read_event, telemetry_block
from piezod.client.aio import AsyncClient

__all__ = ["DaemonLink", "CHECK_S", "STATUS_STALE_S", "DaemonError", "DaemonTimeout"]

CHECK_S = 0.25            # s: trajectory_status asked this often while waiting on events
STATUS_STALE_S = 1.5      # s without a status message: ask for one (the daemon says 2 Hz)
SILENT_S = 3.0            # s without any answer: the daemon is unreachable


class DaemonLink:
    """`await link.start()`, then `link.client` for requests, `link.status` (the last status
    map), `link.x` (the last telemetry position, m), `link.open_queue()` for events; callbacks
    `on_status(status)`, `on_event(event)`, `on_comm(ok)` and `sinks` (each telemetry block)."""

    def __init__(self, runtime_dir: Path, timeout: float = 2.0) -> None:
        self.runtime_dir = Path(runtime_dir)
        self.client = AsyncClient(runtime_dir=self.runtime_dir, timeout=timeout, retries=1)
        self.hello: dict[str, Any] = {}
        self.status: dict[str, Any] = {}
        self.status_at = 0.0          # CLOCK_MONOTONIC s of the last status
        self.x: float | None = None   # m
        self.x_time = -math.inf       # daemon time (s) of the row `x` is from
        self.comm_ok = False
        self.on_status: Callable[[dict[str, Any]], Any] | None = None
        self.on_event: Callable[[dict[str, Any]], Any] | None = None
        self.on_comm: Callable[[bool], Any] | None = None
        self.sinks: list[Callable[[Any], None]] = []
        self._queues: set[asyncio.Queue] = set()
        self._tasks: list[asyncio.Task] = []
        self._sub: zmq.asyncio.Socket | None = None

    @property
    def limits(self) -> dict[str, Any]:
        return self.hello["limits"]

    async def start(self) -> None:
        """hello and status (DaemonTimeout if the daemon does not answer), then the reader."""
        self.hello = await self.client.hello()
        lim = self.hello.get("limits", {})
        for k in ("x_min", "x_max", "v_max", "a_max"):
            if not (isinstance(lim.get(k), (int, float)) and math.isfinite(lim[k])):
                raise DaemonError(f"{self.runtime_dir}: hello gave limits.{k} "
                                  f"{lim.get(k)!r}, not a number")
        if not lim["x_min"] < lim["x_max"]:
            raise DaemonError(f"{self.runtime_dir}: x_min {lim['x_min']} >= x_max "
                              f"{lim['x_max']}")
        self.status = await self.client.status()
        self.status_at = time.monotonic()
        self.comm_ok = True
        sub = self.client.ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.LINGER, 0)
        sub.setsockopt(zmq.RCVHWM, 100000)
        for topic in (b"telemetry/", b"status/", EVENTS):
            sub.setsockopt(zmq.SUBSCRIBE, topic)
        sub.connect(self.client.telemetry_endpoint)
        self._sub = sub
        self._tasks = [asyncio.create_task(self._read()), asyncio.create_task(self._watch())]

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        if self._sub is not None:
            self._sub.close(0)
        await self.client.close()

    def open_queue(self) -> asyncio.Queue:
        """A queue of the events from now on, until `close_queue`."""
        q: asyncio.Queue = asyncio.Queue()
        self._queues.add(q)
        return q

    def close_queue(self, q: asyncio.Queue) -> None:
        self._queues.discard(q)

    async def _read(self) -> None:
        assert self._sub is not None
        expect: int | None = None
        while True:
            parts = await self._sub.recv_multipart()
            topic = parts[0]
            if topic == b"telemetry/" and len(parts) == 3:
                block = telemetry_block(parts, expect)
                expect = block.seq + len(block.data)
                if len(block.data):
                    self.x = float(block["x"][-1])
                    self.x_time = float(block["t"][-1])
                for sink in list(self.sinks):
                    sink(block)
            elif topic == b"status/" and len(parts) == 2:
                st = msgpack.unpackb(parts[1], raw=False)
                if isinstance(st, dict):
                    await self._got_status(st)
            else:
                ev = read_event(parts)
                if ev is None:
                    continue
                for q in list(self._queues):
                    q.put_nowait(ev)
                if self.on_event is not None:
                    await self.on_event(ev)

    async def _got_status(self, st: dict[str, Any]) -> None:
        self.status, self.status_at = st, time.monotonic()
        if not self.comm_ok:
            self.comm_ok = True
            if self.on_comm is not None:
                await self.on_comm(True)
        if self.on_status is not None:
            await self.on_status(st)

    async def refresh(self) -> dict[str, Any]:
        """A fresh status (and the callbacks); DaemonTimeout if none."""
        st = await self.client.call("status", timeout=1.0)
        await self._got_status(st)
        return st

    async def _watch(self) -> None:
        """Ask for a status when the PUB has been quiet; say when the daemon is silent."""
        while True:
            await asyncio.sleep(0.5)
            if time.monotonic() - self.status_at < STATUS_STALE_S:
                continue
            try:
                await self.refresh()
            except (DaemonTimeout, DaemonError):
                if self.comm_ok and time.monotonic() - self.status_at > SILENT_S:
                    self.comm_ok = False
                    if self.on_comm is not None:
                        await self.on_comm(False)

    async def wait_state(self, states: tuple[str, ...], timeout: float) -> str:
        """The daemon's state once it is one of `states` (by status), else after `timeout` s
        the state it is in."""
        deadline = time.monotonic() + timeout
        while True:
            st = await self.client.status()
            if st["state"] in states or time.monotonic() > deadline:
                return st["state"]
            await asyncio.sleep(0.01)

    async def until(self, q: asyncio.Queue, tid: int, on_target: bool, deadline: float
                    ) -> str:
        """How trajectory `tid` ended, from the events in `q` (checked against
        trajectory_status every CHECK_S s in case an event was lost): "on_target", "done"
        (with on_target False), "cancelled" (also: done, but another trajectory followed it
        before it was on target), "fault", or "timeout" at `deadline` (CLOCK_MONOTONIC s)."""
        check = 0.0
        done = False
        while True:
            now = time.monotonic()
            if now >= check:
                st = await self.client.call("trajectory_status", {"id": tid})
                if st.get("on_target") and on_target:
                    return "on_target"
                if st["state"] == "cancelled":
                    return "cancelled"
                if st["state"] == "done":
                    if not on_target:
                        return "done"
                    done = True
                    now_st = await self.client.status()
                    if now_st.get("trajectory") or now_st.get("queued"):
                        return "cancelled"    # another one followed: not on target after it
                if self.status.get("state") == "fault":
                    return "fault"
                check = now + CHECK_S
            if now > deadline:
                return "timeout"
            try:
                ev = await asyncio.wait_for(q.get(), max(0.0, min(deadline, check) - now))
            except asyncio.TimeoutError:
                continue
            kind = ev["event"]
            if kind == "fault" or (kind == "state" and ev.get("state") == "fault"):
                return "fault"
            if ev.get("id") == tid:
                if kind == "cancelled":
                    return "cancelled"
                if kind == "done":
                    if not on_target:
                        return "done"
                    done = True
                if kind == "on_target" and ev.get("on_target") and on_target:
                    return "on_target"
            elif done and kind == "started":
                return "cancelled"    # another one followed (a stop): not on target after it
