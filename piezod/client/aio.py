"""`AsyncClient`: the daemon's client on asyncio (pyzmq's zmq.asyncio, no other dependency).

The same requests as `Client` (the same ids, routing id and retries), as coroutines; moves and
trajectories awaited on the daemon's events (docs/protocol.md, "Telemetry"), with a
`trajectory_status` now and then in case an event was lost; `subscribe()` and `events()` as
async iterators.  Coroutines of one client may run concurrently: their requests take turns
on its socket.
"""

from __future__ import annotations

import asyncio
import itertools
import os
import time
from pathlib import Path
from typing import Any, AsyncIterator

import numpy as np
import zmq
import zmq.asyncio

from piezod.client.replies import new_routing_id, read_reply
from piezod.client.wire import (EVENTS, DaemonTimeout, TelemetryBlock, curve_keys, dealer,
                                followed, load_request, on_target_reached, read_event,
                                secure, telemetry_block)
from piezod.paths import default_runtime_dir, endpoints
from piezod.protocol import encode_request

__all__ = ["AsyncClient"]

CHECK_S = 0.25           # s between trajectory_status asks while awaiting events


class AsyncClient:
    """`async with AsyncClient(runtime_dir=...) as c: await c.move_to(20e-6, on_target=True)`."""

    def __init__(self, endpoint: str | None = None, runtime_dir: str | os.PathLike | None = None,
                 timeout: float = 5.0, retries: int = 2,
                 telemetry_endpoint: str | None = None,
                 server_key: str | os.PathLike | None = None,
                 client_key: str | os.PathLike | None = None) -> None:
        """As Client's arguments (CURVE keys included)."""
        self._curve = curve_keys(server_key, client_key)
        rd = Path(runtime_dir) if runtime_dir else default_runtime_dir()
        cmd, tel = endpoints(rd)
        self.endpoint = endpoint or cmd
        self.telemetry_endpoint = telemetry_endpoint or tel
        self.timeout, self.retries = timeout, retries          # s, tries after the first
        self.ctx = zmq.asyncio.Context.instance()
        self.routing_id = new_routing_id()
        self._prefix = f"{self.routing_id.hex()}-"
        self._ids = itertools.count(1)
        self._lock = asyncio.Lock()
        self.sock: zmq.asyncio.Socket | None = None
        self._open()

    def _open(self) -> None:
        if self.sock is not None:
            self.sock.close(0)
        self.sock = dealer(self.ctx, self.routing_id, self.endpoint, self._curve)

    async def close(self) -> None:
        if self.sock is not None:
            self.sock.close(0)
            self.sock = None

    async def __aenter__(self) -> "AsyncClient":
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()

    # ------------------------------------------------------------------ requests
    async def call(self, cmd: str, params: dict[str, Any] | None = None,
                   frames: list[bytes] | None = None, timeout: float | None = None) -> Any:
        """As Client.call: the result, or DaemonError / DaemonTimeout / BadReply."""
        async with self._lock:
            rid = self._prefix + str(next(self._ids))
            msg = [encode_request(rid, cmd, params), *(frames or [])]
            wait = self.timeout if timeout is None else timeout
            for _ in range(self.retries + 1):
                assert self.sock is not None
                await self.sock.send_multipart(msg)
                deadline = time.monotonic() + wait
                while True:
                    left = deadline - time.monotonic()
                    if left <= 0 or not await self.sock.poll(int(left * 1000) + 1):
                        break
                    mine, result = read_reply(await self.sock.recv_multipart(), rid,
                                              self.endpoint)
                    if mine:
                        return result
                self._open()
            raise DaemonTimeout(f"no answer to {cmd!r} from {self.endpoint} in {wait:g} s "
                                f"({self.retries + 1} tries)")

    async def hello(self) -> dict[str, Any]:
        return await self.call("hello")

    async def status(self) -> dict[str, Any]:
        return await self.call("status")

    async def enable(self) -> dict[str, Any]:
        return await self.call("enable_output")

    async def disable(self) -> dict[str, Any]:
        return await self.call("disable_output")

    async def stop(self) -> dict[str, Any]:
        return await self.call("stop")

    async def abort(self) -> dict[str, Any]:
        return await self.call("abort")

    async def load_trajectory(self, name: str | None = None, x: np.ndarray | None = None,
                              v: np.ndarray | None = None, a: np.ndarray | None = None,
                              **params: Any) -> dict[str, Any]:
        """As Client.load_trajectory: a named reference, or positions x (m) at the loop rate."""
        p, frames = load_request(name, x, v, a, params)
        return await self.call("load_trajectory", p, frames=frames,
                               timeout=max(self.timeout, 30.0) if frames else None)

    async def start_trajectory(self, tid: int, wait: bool = False, on_target: bool = False,
                               timeout: float = 30.0, **params: Any) -> dict[str, Any]:
        """Play trajectory `tid` (params: at, at_monotonic, at_realtime, approach, tolerance,
        settle); with wait, until it is done, with on_target until on target after it
        (`timeout` s on top of its duration)."""
        async with self._events() as sub:
            r = await self.call("start_trajectory", {"id": tid, **params})
            if wait or on_target:
                await self._await(sub, r["id"], on_target, r["duration"] + timeout)
        return r

    async def move_to(self, x: float, wait: bool = True, on_target: bool = False,
                      tolerance: float | None = None, settle: float | None = None,
                      timeout: float = 30.0) -> dict[str, Any]:
        """As Client.move_to, completing on the daemon's `done` or `on_target` event."""
        p: dict[str, Any] = {"x": float(x)}
        if tolerance is not None:
            p["tolerance"] = float(tolerance)
        if settle is not None:
            p["settle"] = float(settle)
        async with self._events() as sub:
            r = await self.call("move_to", p)
            if wait or on_target:
                await self._await(sub, r["id"], on_target, r["duration"] + timeout)
        return r

    async def wait_trajectory(self, tid: int, timeout: float) -> dict[str, Any]:
        """Until trajectory `tid` is done or cancelled: its trajectory_status."""
        async with self._events() as sub:
            return await self._await(sub, tid, False, timeout)

    async def wait_on_target(self, tid: int, timeout: float) -> dict[str, Any]:
        """Until on target after trajectory `tid` (NotOnTarget if it cannot be)."""
        async with self._events() as sub:
            return await self._await(sub, tid, True, timeout)

    # ------------------------------------------------------------------ events
    def _events(self) -> "_Subscription":
        return _Subscription(self.ctx, self.telemetry_endpoint, EVENTS, self._curve)

    async def _await(self, sub: "_Subscription", tid: int, on_target: bool,
                     timeout: float) -> dict[str, Any]:
        """Until `tid` is done (or on target after it): on its events, checked against
        trajectory_status every CHECK_S s and once an event says it may be over."""
        deadline = time.monotonic() + timeout
        check = 0.0
        while True:
            now = time.monotonic()
            if now >= check:
                st = await self.call("trajectory_status", {"id": tid})
                if on_target:
                    after = st["state"] == "done" and followed(await self.status())
                    if on_target_reached(st, after):
                        return st
                elif st["state"] in ("done", "cancelled"):
                    return st
                check = now + CHECK_S
            if now > deadline:
                raise DaemonTimeout(f"trajectory {tid} not {'on target' if on_target else 'done'}"
                                    f" after {timeout:g} s")
            ev = await sub.next(min(deadline, check) - time.monotonic())
            if ev is None:
                continue
            if on_target and ev["event"] == "on_target" and ev.get("on_target"):
                check = 0.0               # confirm by trajectory_status (it names the id)
            elif ev.get("id") == tid and ev["event"] in ("done", "cancelled"):
                check = 0.0

    async def events(self, timeout: float | None = None) -> AsyncIterator[dict[str, Any]]:
        """The daemon's events as maps (docs/protocol.md); DaemonTimeout after `timeout` s
        without one."""
        async with self._events() as sub:
            while True:
                ev = await sub.next(timeout)
                if ev is None:
                    raise DaemonTimeout(f"no event in {timeout:g} s")
                yield ev

    async def subscribe(self, timeout: float | None = None) -> AsyncIterator[TelemetryBlock]:
        """Telemetry blocks as they arrive (`gap`: rows missed before each)."""
        sock = self.ctx.socket(zmq.SUB)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVHWM, 100000)
        sock.setsockopt(zmq.SUBSCRIBE, b"telemetry/")
        secure(sock, self._curve)
        sock.connect(self.telemetry_endpoint)
        expect: int | None = None
        try:
            while True:
                if timeout is not None and not await sock.poll(int(timeout * 1000)):
                    raise DaemonTimeout(f"no telemetry in {timeout:g} s")
                parts = await sock.recv_multipart()
                if parts[0] != b"telemetry/":
                    continue
                block = telemetry_block(parts, expect)
                expect = block.seq + len(block.data)
                yield block
        finally:
            sock.close(0)


class _Subscription:
    """A SUB on the events topic for the span of one wait."""

    def __init__(self, ctx: zmq.asyncio.Context, endpoint: str, topic: bytes,
                 curve: Any) -> None:
        self.sock = ctx.socket(zmq.SUB)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.SUBSCRIBE, topic)
        secure(self.sock, curve)
        self.sock.connect(endpoint)

    async def __aenter__(self) -> "_Subscription":
        return self

    async def __aexit__(self, *exc: Any) -> None:
        self.sock.close(0)

    async def next(self, timeout: float | None) -> dict[str, Any] | None:
        """The next event, or None after `timeout` s (None: wait for one)."""
        if timeout is not None and not await self.sock.poll(max(0, int(timeout * 1000)) + 1):
            return None
        return read_event(await self.sock.recv_multipart())
