"""`PiezodAxis`: one daemon's axis as an ophyd-async device (Movable, Readable, Locatable,
Stoppable, Checkable; its flyer is `piezod.bluesky.flyer.PiezodFlyer`).

A move (`set`) completes on the daemon's on-target event (AsyncClient.move_to with
on_target), and fails if the axis will not be on target after it: the move was stopped,
aborted or superseded (`MoveStopped`), or the loop faulted (`AxisFault`).  Every read asks the
daemon for its status (one request shared by the signals read together), so a readback read
after a move is the position then, stamped with the daemon's time of it.
"""

from __future__ import annotations

import asyncio
import math
import os
import time
from typing import Any, AsyncGenerator

from bluesky.protocols import Location
from ophyd_async.core import (DeviceConnector, StandardReadable, StandardReadableFormat,
                              WatchableAsyncStatus, WatcherUpdate)
import zmq

from piezod.bluesky._signals import Fetch, daemon_signal, wall_clock
from piezod.client import (ClientError, DaemonError, NotOnTarget, TelemetryBlock,
                           telemetry_block)
from piezod.client.aio import AsyncClient
from piezod.errors import PiezodError
from piezod.protocol import Code

__all__ = ["PiezodAxis", "AxisFault", "MoveStopped", "GAINS", "PRECISION"]

PRECISION = 9            # digits after the decimal point of a position in m: 1 nm
MOVE_TIMEOUT = 10.0      # s on top of a move's duration before it is given up
# the controller's numeric gains (get_controller) read as configuration, with their units
GAINS = (("lambda1", "1/s"), ("lambda2", "1/s^2"), ("eta", "V"), ("delta", "m/s"),
         ("reach", "1/s"), ("kp", "V/m"), ("ki", "V/(m s)"), ("filter_hz", "Hz"))


class AxisFault(PiezodError, RuntimeError):
    """The daemon's loop is in fault: the move cannot end on target."""


class MoveStopped(PiezodError, RuntimeError):
    """The move was stopped, aborted or superseded before the axis was on target."""


class _DaemonConnector(DeviceConnector):
    """Connecting the device first says hello to its daemon (and checks the answer)."""

    async def connect_real(self, device: Any, timeout: float, force_reconnect: bool) -> None:
        await device._connect_daemon(timeout, force_reconnect)
        await super().connect_real(device, timeout, force_reconnect)


def _number(value: Any, what: str, unit: str = "metres") -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{what} must be a finite number of {unit}, got {value!r}")
    return float(value)


class PiezodAxis(StandardReadable):
    """The axis of the daemon owning `runtime_dir` (or at `endpoint` and
    `telemetry_endpoint`).  Positions in m; `timeout` (s) is each request's."""

    def __init__(self, runtime_dir: str | os.PathLike | None = None, name: str = "",
                 endpoint: str | None = None, telemetry_endpoint: str | None = None,
                 timeout: float = 5.0, move_timeout: float = MOVE_TIMEOUT) -> None:
        if not (isinstance(move_timeout, (int, float)) and move_timeout > 0):
            raise ValueError(f"move_timeout must be a positive number of seconds, got "
                             f"{move_timeout!r}")
        self._where = {"runtime_dir": runtime_dir, "endpoint": endpoint,
                       "telemetry_endpoint": telemetry_endpoint, "timeout": timeout}
        self.move_timeout = float(move_timeout)
        self._client: AsyncClient | None = None
        self.hello_info: dict[str, Any] = {}
        self._clock: dict[str, Any] | None = None
        self._moves = 0                     # set()s in progress
        self._stops = 0                     # stop()s asked so far
        self._status = Fetch(self._fetch_status)
        self._config = Fetch(self._fetch_config)

        async def nothing() -> None:
            return None

        self._watchers = 0                  # subscribed readbacks
        self._feeding: asyncio.Task[None] | None = None
        w = self._watched
        with self.add_children_as_readables(StandardReadableFormat.HINTED_UNCACHED_SIGNAL):
            self.position, self._b_position = daemon_signal(float, 0.0, self._status, "m",
                                                            PRECISION, watch=w)
        with self.add_children_as_readables(StandardReadableFormat.UNCACHED_SIGNAL):
            self.setpoint, self._b_setpoint = daemon_signal(float, 0.0, self._status, "m",
                                                            PRECISION, watch=w)
            self.error, self._b_error = daemon_signal(float, 0.0, self._status, "m", PRECISION,
                                                      watch=w)
            self.voltage, self._b_voltage = daemon_signal(float, 0.0, self._status, "V", 3,
                                                          watch=w)
        with self.add_children_as_readables(StandardReadableFormat.CONFIG_SIGNAL):
            self.controller, self._b_controller = daemon_signal(str, "", self._config)
            self._b_gains = {}
            for key, unit in GAINS:
                sig, self._b_gains[key] = daemon_signal(float, 0.0, self._config, unit)
                setattr(self, key, sig)
            self.rate, self._b_rate = daemon_signal(float, 0.0, nothing, "Hz")
            self.backend, self._b_backend = daemon_signal(str, "", nothing)
        super().__init__(name=name, connector=_DaemonConnector())

    # ------------------------------------------------------------------ naming, connection
    def set_name(self, name: str, *, child_name_separator: str | None = None) -> None:
        super().set_name(name, child_name_separator=child_name_separator)
        self.position.set_name(name)        # the readback goes by the axis's name

    async def _connect_daemon(self, timeout: float, force_reconnect: bool) -> None:
        if self._client is not None and not force_reconnect:
            return
        if self._client is not None:
            await self._client.close()
        w = self._where
        c = AsyncClient(endpoint=w["endpoint"], runtime_dir=w["runtime_dir"],
                        telemetry_endpoint=w["telemetry_endpoint"],
                        timeout=min(float(w["timeout"]), float(timeout)))
        try:
            hello = await c.hello()
            self._check_hello(hello, c.endpoint)
        except BaseException:
            await c.close()
            raise
        self._client, self.hello_info, self._clock = c, hello, hello["clock"]
        lim = hello["limits"]
        for b in (self._b_position, self._b_setpoint):
            b.set_limits(lim["x_min"], lim["x_max"])
        self._b_voltage.set_limits(lim["u_min"], lim["u_max"])
        now = time.time()
        self._b_rate.feed(float(hello["rate_hz"]), now)
        self._b_backend.feed(str(hello["backend"]), now)
        await self._status()
        await self._config()

    @staticmethod
    def _check_hello(hello: Any, where: str) -> None:
        """The daemon's hello must be protocol 1 with positions in m and finite limits."""
        if not isinstance(hello, dict) or hello.get("protocol") != 1:
            raise ConnectionError(f"{where} does not speak piezod protocol 1: "
                                  f"{hello.get('protocol') if isinstance(hello, dict) else hello!r}")
        if hello.get("units", {}).get("position") != "m":
            raise ConnectionError(f"{where} gives positions in {hello.get('units')!r}, not m")
        lim = hello.get("limits", {})
        lo, hi = lim.get("x_min"), lim.get("x_max")
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in (lo, hi)) or lo >= hi:
            raise ConnectionError(f"{where} gives position limits {lo!r}..{hi!r} m")
        rate = hello.get("rate_hz")
        if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
            raise ConnectionError(f"{where} gives rate_hz {rate!r}")
        if not isinstance(hello.get("clock"), dict) or "tick0_realtime" not in hello["clock"]:
            raise ConnectionError(f"{where} gives no clock in hello")

    @property
    def client(self) -> AsyncClient:
        """The axis's AsyncClient (on the RunEngine's event loop), once connected."""
        if self._client is None:
            raise ClientError(f"{self.name or 'axis'} is not connected: connect it first "
                              f"(init_devices, or await axis.connect())")
        return self._client

    @property
    def limits(self) -> tuple[float, float]:
        """The daemon's position limits (x_min, x_max), m."""
        self.client                         # ClientError unless connected
        lim = self.hello_info["limits"]
        return float(lim["x_min"]), float(lim["x_max"])

    @property
    def rate_hz(self) -> float:
        """The daemon's loop rate, Hz."""
        self.client
        return float(self.hello_info["rate_hz"])

    def wall_clock(self, t: float) -> float:
        """Wall-clock time (s since the epoch) of daemon time `t` (s)."""
        assert self._clock is not None
        return wall_clock(self._clock, t)

    # ------------------------------------------------------------------ reading
    async def _fetch_status(self) -> dict[str, Any]:
        st = await self.client.status()
        self._clock = st["clock"]
        ts = wall_clock(st["clock"], st["time"])
        self._b_position.feed(float(st["position"]), ts)
        self._b_setpoint.feed(float(st["setpoint"]), ts)
        self._b_error.feed(float(st["error"]), ts)
        self._b_voltage.feed(float(st["voltage"]), ts)
        return st

    async def _fetch_config(self) -> dict[str, Any]:
        g = await self.client.call("get_controller")
        now = time.time()
        self._b_controller.feed(str(g["kind"]), now)
        for key, b in self._b_gains.items():
            b.feed(float(g.get(key, math.nan)), now)
        return g

    def _feed_block(self, block: TelemetryBlock) -> None:
        """The last row of a telemetry block into the readbacks (if newer than theirs)."""
        ts = self.wall_clock(float(block["t"][-1]))
        self._b_position.feed(float(block["x"][-1]), ts)
        self._b_setpoint.feed(float(block["x_d"][-1]), ts)
        self._b_error.feed(float(block["e"][-1]), ts)
        self._b_voltage.feed(float(block["u"][-1]), ts)

    def _watched(self, on: bool) -> None:
        """A readback subscribed (on) or cleared: while any is, telemetry feeds them all
        (the last row of each block, about 20 a second)."""
        self._watchers += 1 if on else -1
        if self._watchers > 0 and self._feeding is None and self._client is not None:
            self._feeding = asyncio.ensure_future(self._feed_forever())
        elif self._watchers <= 0 and self._feeding is not None:
            self._feeding.cancel()
            self._feeding = None

    async def _feed_forever(self) -> None:
        sub = _Telemetry(self.client)
        never: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        try:
            while True:
                block = await sub.next_or(never)
                if block is not None:
                    self._feed_block(block)
        finally:
            sub.close()

    async def status(self) -> dict[str, Any]:
        """The daemon's status now (and the readbacks fed from it)."""
        return await self._status()

    async def locate(self) -> Location[float]:
        """The setpoint and the position now, m."""
        st = await self._status()
        return Location(setpoint=float(st["setpoint"]), readback=float(st["position"]))

    # ------------------------------------------------------------------ moving
    async def check_value(self, value: float) -> None:
        """ValueError unless `value` is a finite position (m) inside the daemon's limits."""
        x = _number(value, f"{self.name or 'axis'} target")
        lo, hi = self.limits
        if not lo <= x <= hi:
            raise ValueError(f"{self.name or 'axis'} target {x!r} m is outside the daemon's "
                             f"position limits [{lo!r}, {hi!r}] m")

    def set(self, value: float, timeout: float | None = None) -> WatchableAsyncStatus[float]:
        """Move to `value` (m); done when the daemon says the axis is on target after the
        move.  `timeout` (s, on top of the move's duration; default move_timeout)."""
        self._moves += 1                    # at once: a stop() from now on stops it
        status = WatchableAsyncStatus(self._move(value, timeout, self._stops), name=self.name)
        status.add_callback(self._one_move_less)
        return status

    def _one_move_less(self, _status: Any) -> None:
        self._moves -= 1

    async def _move(self, value: float, timeout: float | None, stops: int
                    ) -> AsyncGenerator[WatcherUpdate[float], None]:
        """The move; `stops` is the count of stop()s when it was asked (one asked since
        fails it, even before anything was sent)."""
        await self.check_value(value)
        x = float(value)
        wait = self.move_timeout if timeout is None else _number(timeout, "timeout", "seconds")
        if wait <= 0:
            raise ValueError(f"timeout must be a positive number of seconds, got {timeout!r}")
        c = self.client
        initial = float((await self._status())["position"])
        if self._stops != stops:
            raise MoveStopped(f"{self.name or 'axis'}: the move to {x!r} m was stopped by "
                              f"stop() before it was sent")
        sub = _Telemetry(c)
        move = asyncio.ensure_future(c.move_to(x, on_target=True, timeout=wait))
        try:
            while not move.done():
                block = await sub.next_or(move)
                if block is None:
                    continue
                self._feed_block(block)
                yield self._update(float(block["x"][-1]), initial, x)
            try:
                move.result()
            except NotOnTarget as exc:
                raise await self._why_not(x, exc, self._stops != stops) from exc
            except DaemonError as exc:
                if exc.code == Code.FAULT:
                    raise await self._why_not(x, exc, self._stops != stops) from exc
                raise
            if self._stops != stops:        # asked while the move was on its way: it failed
                raise MoveStopped(f"{self.name or 'axis'}: stop() was asked during the move to "
                                  f"{x!r} m")
            st = await self._status()      # the readbacks are those of now, after the move
            yield self._update(float(st["position"]), initial, x)
        finally:
            if not move.done():
                move.cancel()
            sub.close()

    def _update(self, current: float, initial: float, target: float) -> WatcherUpdate[float]:
        span = target - initial
        frac = 1.0 if span == 0 else min(1.0, max(0.0, (current - initial) / span))
        return WatcherUpdate(current=current, initial=initial, target=target, name=self.name,
                             unit="m", precision=PRECISION, fraction=frac)

    async def _why_not(self, x: float, exc: Exception, stopped: bool) -> Exception:
        """Why a move to x (m) will not end on target: AxisFault or MoveStopped."""
        who = self.name or "axis"
        try:
            st = await self._status()
        except PiezodError:
            st = {}
        if st.get("state") == "fault":
            return AxisFault(f"{who}: the daemon's loop faulted ({st.get('fault')}) during the "
                             f"move to {x!r} m; clear_fault, then enable_output")
        why = "stopped by stop()" if stopped else "cancelled on the daemon"
        return MoveStopped(f"{who}: the move to {x!r} m was {why} before it was on target "
                           f"({exc})")

    async def stop(self, success: bool = True) -> None:
        """Stop a move: `stop` (decelerate smoothly to rest) when success, else `abort`
        (hold the setpoint now).  A set() in progress fails (MoveStopped) either way: the
        axis is not where it was asked to go.  Nothing is sent when nothing moves."""
        c = self.client
        self._stops += 1
        if not self._moves:
            st = await c.status()
            if not (st.get("trajectory") or st.get("queued")):
                return
        try:
            await (c.stop() if success else c.abort())
        except DaemonError as exc:
            if exc.code not in (Code.FAULT, Code.NOT_ENABLED):
                raise                       # in fault or disabled nothing moves


class _Telemetry:
    """A SUB on the telemetry topic for the span of a move or a flight."""

    def __init__(self, c: AsyncClient) -> None:
        self.sock = c.ctx.socket(zmq.SUB)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.RCVHWM, 100000)
        self.sock.setsockopt(zmq.SUBSCRIBE, b"telemetry/")
        self.sock.connect(c.telemetry_endpoint)
        self.expect: int | None = None

    async def next_or(self, other: asyncio.Future[Any]) -> TelemetryBlock | None:
        """The next telemetry block, or None once `other` is done first."""
        recv = asyncio.ensure_future(self.sock.recv_multipart())
        done, _ = await asyncio.wait({recv, other}, return_when=asyncio.FIRST_COMPLETED)
        if recv not in done:
            recv.cancel()
            return None
        parts = recv.result()
        if parts[0] != b"telemetry/":
            return None
        block = telemetry_block(parts, self.expect)
        self.expect = block.seq + len(block.data)
        return block

    def close(self) -> None:
        self.sock.close(0)
