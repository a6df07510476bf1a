"""Signals whose values come from the daemon: a read asks the daemon (one `status` shared
by the signals read together), and the value carries the daemon's own time of it, mapped to
the wall clock (`hello()["clock"]["tick0_realtime"] + t`, s)."""

from __future__ import annotations

import asyncio
import math
from typing import Any, Awaitable, Callable, Generic, TypeVar

from bluesky.protocols import Reading
from ophyd_async.core import SignalR, SoftSignalBackend

T = TypeVar("T")

__all__ = ["DaemonBackend", "Fetch", "daemon_signal", "wall_clock"]


class Fetch(Generic[T]):
    """A coroutine shared by its concurrent callers: a call while one is in flight awaits
    that one, so the signals read together by one `read()` make one request; a call after it
    has finished makes a new one (never a stale answer)."""

    def __init__(self, fn: Callable[[], Awaitable[T]]) -> None:
        self._fn = fn
        self._task: asyncio.Task[T] | None = None

    async def __call__(self) -> T:
        if self._task is None or self._task.done():
            self._task = asyncio.ensure_future(self._fn())
        return await asyncio.shield(self._task)


class DaemonBackend(SoftSignalBackend[T]):
    """A soft signal whose reading is fed from the daemon: `refresh()` (the device's shared
    fetch) runs before each get, and `feed(value, timestamp)` sets a value with its time
    (s since the epoch).  `limits` ({"low", "high"}, in the signal's unit) go into describe()
    as the control and display limits."""

    def __init__(self, datatype: type[T], initial: T, units: str | None,
                 precision: int | None, refresh: Callable[[], Awaitable[Any]],
                 limits: tuple[float, float] | None = None,
                 watch: Callable[[bool], None] | None = None) -> None:
        super().__init__(datatype, initial, units, precision)
        self._refresh = refresh
        self._watch = watch
        self._stamp = -math.inf
        if limits is not None:
            self.set_limits(*limits)

    def set_limits(self, low: float, high: float) -> None:
        """The control and display limits of describe() (in the signal's unit)."""
        rng = {"low": float(low), "high": float(high)}
        self.metadata["limits"] = {"control": dict(rng), "display": dict(rng)}

    def feed(self, value: T, timestamp: float) -> None:
        """A value of the daemon's at `timestamp` (s, wall clock); an older one than the
        last fed is ignored (a late telemetry block never hides a fresher status)."""
        if timestamp < self._stamp:
            return
        self._stamp = timestamp
        self.reading = Reading(value=self.converter.write_value(value), timestamp=timestamp,
                               alarm_severity=0)
        if self.callback:
            self.callback(self.reading)

    def set_callback(self, callback: Any) -> None:
        """A subscription (a monitor, observe_value) also tells the device, which then feeds
        the signal from telemetry (`watch(True)`) until it is cleared (`watch(False)`)."""
        had = self.callback is not None
        super().set_callback(callback)
        if self._watch is not None and had != (callback is not None):
            self._watch(callback is not None)

    def source(self, name: str, read: bool) -> str:
        return f"piezod://{name}"

    async def get_reading(self) -> Reading[T]:
        await self._refresh()
        return self.reading

    async def get_value(self) -> T:
        await self._refresh()
        return self.reading["value"]


def daemon_signal(datatype: type[T], initial: T, refresh: Callable[[], Awaitable[Any]],
                  units: str | None = None, precision: int | None = None,
                  limits: tuple[float, float] | None = None, name: str = "",
                  watch: Callable[[bool], None] | None = None
                  ) -> tuple[SignalR[T], DaemonBackend[T]]:
    """A read-only signal fed from the daemon, and its backend (to feed it)."""
    backend = DaemonBackend(datatype, initial, units, precision, refresh, limits, watch)
    return SignalR(backend=backend, name=name), backend


def wall_clock(clock: dict[str, Any], t: float) -> float:
    """The wall-clock time (s since the epoch) of daemon time `t` (s), by its `clock` map."""
    return float(clock["tick0_realtime"]) + float(t)

