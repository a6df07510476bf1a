"""`PiezodFlyer`: sampled trajectories on one or several `PiezodAxis` flown from one start
instant, their per-tick telemetry rows collected as one event page.

- `prepare(positions)`: positions (m) at the loop rate, one array an axis (or one array for
  one axis); each is checked here (finite, 1-D, at least 2 samples, inside the position
  limits, equal lengths), uploaded (`load_trajectory`, validated by the daemon), and each axis
  moved to its first sample (on target).
- `kickoff()`: starts every trajectory at one host instant (`start_trajectory` with
  `at_monotonic` `lead` s ahead and `approach` true, as `piezod.client.group.Group`); each
  start must land within one loop period of it, else all are cancelled.
- `complete()`: until each trajectory's rows are in (telemetry, matched by the `traj` column;
  rows lost in transit are taken from the daemon's `snapshot` ring); fails if one was
  cancelled (MoveStopped) or the loop faulted (AxisFault).
- `describe_collect()` / `collect_pages()`: one stream named after the flyer; per axis NAME: NAME (position), NAME-setpoint,
  NAME-error (m), NAME-voltage (V), NAME-tick (the daemon's tick index); one row a sample of
  the trajectory asked (the approach, if any, left out), stamped with the daemon's time of its
  tick on the wall clock.
"""

from __future__ import annotations

import asyncio
import time
from typing import Any, AsyncGenerator, Iterator, Sequence

import numpy as np
from bluesky.protocols import DataKey, PartialEventPage
from ophyd_async.core import AsyncStatus, Device, WatchableAsyncStatus, WatcherUpdate

from piezod.bluesky.axis import AxisFault, MoveStopped, PiezodAxis, _Telemetry
from piezod.client import DaemonTimeout
from piezod.errors import PiezodError

__all__ = ["PiezodFlyer", "FlyError", "MIN_LEAD"]

MIN_LEAD = 0.05          # s: the least lead a start may be asked with
CHECK_S = 0.2            # s between trajectory_status asks while collecting
COLUMNS = (("", "x", "m"), ("-setpoint", "x_d", "m"), ("-error", "e", "m"),
           ("-voltage", "u", "V"))


class FlyError(PiezodError, RuntimeError):
    """The flight could not be started together, or its rows are not all there."""


class _Flight:
    """One axis's part of a flight: its trajectory id, samples, start reply and rows."""

    def __init__(self, axis: PiezodAxis, tid: int, samples: int, duration: float) -> None:
        self.axis, self.id, self.samples, self.duration = axis, tid, samples, duration
        self.start: dict[str, Any] = {}
        self.rows: list[np.ndarray] = []
        self.seqs: list[np.ndarray] = []
        self.fields: list[str] = []
        self.gaps = 0
        self.state = "loaded"

    @property
    def got(self) -> int:
        return int(sum(len(r) for r in self.rows))


class PiezodFlyer(Device):
    """Flies `axes` (a PiezodAxis or several) together; `lead` (s) is how far ahead the
    common start instant is asked, `timeout` (s) how long past a trajectory's duration its
    rows are awaited."""

    def __init__(self, axes: PiezodAxis | Sequence[PiezodAxis], name: str = "",
                 lead: float = 0.3, timeout: float = 10.0) -> None:
        axes = [axes] if isinstance(axes, PiezodAxis) else list(axes)
        if not axes or not all(isinstance(a, PiezodAxis) for a in axes):
            raise ValueError(f"axes must be one PiezodAxis or a sequence of them, got {axes!r}")
        if not (isinstance(lead, (int, float)) and np.isfinite(lead) and lead >= MIN_LEAD):
            raise ValueError(f"lead must be at least {MIN_LEAD} s, got {lead!r}")
        if not (isinstance(timeout, (int, float)) and timeout > 0):
            raise ValueError(f"timeout must be a positive number of seconds, got {timeout!r}")
        self._axes = axes                   # a list, not children: their names stay theirs
        self.lead, self.timeout = float(lead), float(timeout)
        self._flights: list[_Flight] = []
        self._collecting: asyncio.Future[Any] | None = None
        super().__init__(name=name)

    @property
    def axes(self) -> list[PiezodAxis]:
        return list(self._axes)

    # ------------------------------------------------------------------ prepare
    def _checked(self, value: Any) -> list[np.ndarray]:
        """One float array an axis, each finite, 1-D, >= 2 samples, within its limits."""
        if isinstance(value, np.ndarray) and value.ndim == 1 or (
                len(self._axes) == 1 and not _is_nested(value)):
            value = [value]
        try:
            arrays = [np.asarray(v, dtype=float) for v in value]
        except (TypeError, ValueError) as exc:
            raise ValueError(f"positions must be numbers (m), one array an axis: {exc}") from None
        if len(arrays) != len(self._axes):
            raise ValueError(f"{len(arrays)} position arrays for {len(self._axes)} axes")
        for a, x in zip(self._axes, arrays):
            who = a.name or "axis"
            if x.ndim != 1 or len(x) < 2:
                raise ValueError(f"{who}: positions must be a 1-D array of at least 2 samples "
                                 f"(m, at the loop rate), got shape {x.shape}")
            bad = np.flatnonzero(~np.isfinite(x))
            if len(bad):
                raise ValueError(f"{who}: position sample {bad[0]} is {x[bad[0]]!r}, not finite")
            lo, hi = a.limits
            out = np.flatnonzero((x < lo) | (x > hi))
            if len(out):
                raise ValueError(f"{who}: position sample {out[0]} ({x[out[0]]!r} m) is outside "
                                 f"the daemon's limits [{lo!r}, {hi!r}] m")
        if len({len(x) for x in arrays}) > 1:
            raise ValueError(f"the axes' position arrays differ in length "
                             f"({[len(x) for x in arrays]}): one stream needs one row a tick")
        if len({a.rate_hz for a in self._axes}) > 1:
            raise ValueError(f"the axes' daemons run at different rates "
                             f"({[a.rate_hz for a in self._axes]} Hz)")
        return arrays

    @WatchableAsyncStatus.wrap
    async def prepare(self, value: Any) -> AsyncGenerator[WatcherUpdate[float], None]:
        """Upload one trajectory an axis (positions in m at the loop rate) and move each axis
        to its first sample."""
        self._flights = []
        arrays = self._checked(value)
        flights = []
        for a, x in zip(self._axes, arrays):
            r = await a.client.load_trajectory(x=x)
            flights.append(_Flight(a, int(r["id"]), int(r["samples"]), float(r["duration"])))
        moves = [a.set(float(x[0])) for a, x in zip(self._axes, arrays)]
        for i, st in enumerate(moves):
            await st
            yield WatcherUpdate(current=float(i + 1), initial=0.0, target=float(len(moves)),
                                name=self.name, fraction=(i + 1) / len(moves))
        self._flights = flights

    # ------------------------------------------------------------------ kickoff
    @AsyncStatus.wrap
    async def kickoff(self) -> None:
        """Start every trajectory at one host instant `lead` s ahead; rows collected from
        then on (the telemetry subscription is live before the start is asked)."""
        if not self._flights or any(f.state != "loaded" for f in self._flights):
            raise FlyError(f"{self.name or 'flyer'}: prepare() a flight before kickoff()")
        subs = [_Telemetry(f.axis.client) for f in self._flights]
        try:
            for s, f in zip(subs, self._flights):      # live: a block has come through
                while await asyncio.wait_for(s.next_or(asyncio.Future()), 5.0) is None:
                    pass
            period = max(1.0 / f.axis.rate_hz for f in self._flights)       # s
            at = time.monotonic() + self.lead
            started = []
            try:
                for f in self._flights:
                    f.start = await f.axis.client.call(
                        "start_trajectory", {"id": f.id, "at_monotonic": at, "approach": True})
                    f.state = "queued"
                    started.append(f)
                late = [(f, f.start["start_monotonic"] - at) for f in self._flights
                        if abs(f.start["start_monotonic"] - at) > period]
                if late:
                    f, off = late[0]
                    raise FlyError(f"{f.axis.name}: starts {off * 1e3:.3f} ms from the instant "
                                   f"asked, more than a period ({period * 1e3:g} ms): a longer "
                                   f"lead than {self.lead:g} s would help")
                if len({int(f.start.get("approach") or 0) for f in self._flights}) > 1:
                    raise FlyError("the axes' approaches differ in length "
                                   f"{[f.start.get('approach') for f in self._flights]}: "
                                   "an axis was moved after prepare()")
            except BaseException:
                for f in started:
                    try:
                        await f.axis.client.call("cancel_trajectory", {"id": f.id})
                    except PiezodError:
                        pass
                raise
        except BaseException:
            for s in subs:
                s.close()
            raise
        self._collecting = asyncio.ensure_future(
            asyncio.gather(*(self._collect(f, s) for f, s in zip(self._flights, subs))))

    async def _collect(self, f: _Flight, sub: _Telemetry) -> None:
        """The rows of flight f from its subscription until all are in or it ended."""
        c = f.axis.client
        total = int(f.start["samples"])             # the approach's included
        deadline = time.monotonic() + self.lead + float(f.start["duration"]) + self.timeout
        check = time.monotonic() + self.lead
        timer: asyncio.Future[Any] = asyncio.Future()
        try:
            while f.got < total:
                now = time.monotonic()
                if now > deadline:
                    raise DaemonTimeout(f"{f.axis.name}: trajectory {f.id} still {f.state} "
                                        f"{self.timeout:g} s after its end")
                if now >= check:
                    f.state = (await c.call("trajectory_status", {"id": f.id}))["state"]
                    check = now + CHECK_S
                    if f.state in ("done", "cancelled"):
                        # what is still in transit comes within a batch or two
                        await self._drain(f, sub, total)
                        break
                timer = asyncio.ensure_future(asyncio.sleep(max(0.0, check - now)))
                block = await sub.next_or(timer)
                timer.cancel()
                if block is not None:
                    self._take(f, block)
            else:
                f.state = "done"
        finally:
            timer.cancel()
            sub.close()

    async def _drain(self, f: _Flight, sub: _Telemetry, total: int) -> None:
        end = time.monotonic() + 0.5
        while f.got < total and time.monotonic() < end:
            timer = asyncio.ensure_future(asyncio.sleep(end - time.monotonic()))
            block = await sub.next_or(timer)
            timer.cancel()
            if block is not None:
                self._take(f, block)

    @staticmethod
    def _take(f: _Flight, block: Any) -> None:
        f.fields = block.fields
        if f.rows:
            f.gaps += max(0, block.gap)
        mine = np.flatnonzero(block["traj"] == f.id)
        if len(mine):
            f.rows.append(np.array(block.data[mine]))
            f.seqs.append(block.seq + mine)

    # ------------------------------------------------------------------ complete
    @WatchableAsyncStatus.wrap
    async def complete(self) -> AsyncGenerator[WatcherUpdate[float], None]:
        """Until every trajectory's rows are in; MoveStopped if one was cancelled, AxisFault
        if a loop faulted, FlyError if rows are missing even from the daemon's ring."""
        if self._collecting is None:
            raise FlyError(f"{self.name or 'flyer'}: kickoff() before complete()")
        total = sum(int(f.start["samples"]) for f in self._flights)
        try:
            while not self._collecting.done():
                timer = asyncio.ensure_future(asyncio.sleep(0.1))
                await asyncio.wait({self._collecting, timer},
                                   return_when=asyncio.FIRST_COMPLETED)
                timer.cancel()
                got = sum(f.got for f in self._flights)
                yield WatcherUpdate(current=float(got), initial=0.0, target=float(total),
                                    name=self.name, fraction=got / total)
            self._collecting.result()
        finally:
            if not self._collecting.done():
                self._collecting.cancel()
        for f in self._flights:
            if f.state == "cancelled":
                st = await f.axis.status()
                if st.get("state") == "fault":
                    raise AxisFault(f"{f.axis.name}: the daemon's loop faulted "
                                    f"({st.get('fault')}) during trajectory {f.id}")
                raise MoveStopped(f"{f.axis.name}: trajectory {f.id} was cancelled before its "
                                  f"end ({f.got} of {f.start['samples']} rows)")
            if f.got < int(f.start["samples"]) or f.gaps:
                await self._from_ring(f)

    async def _from_ring(self, f: _Flight) -> None:
        """Rows lost in transit: the flight's rows from the daemon's snapshot ring."""
        snap = await f.axis.client.call("snapshot", {"seconds": float(f.start["duration"]) + 2})
        rows = np.frombuffer(snap["data"], dtype=snap["dtype"]).reshape(snap["shape"])
        fields = list(snap["fields"])
        mine = np.flatnonzero(rows[:, fields.index("traj")] == f.id)
        if len(mine) != int(f.start["samples"]):
            raise FlyError(f"{f.axis.name}: {f.got} of trajectory {f.id}'s "
                           f"{f.start['samples']} rows came by telemetry "
                           f"({f.gaps} lost) and the daemon's ring holds {len(mine)}")
        first_seq = int(snap["seq"])            # the seq of its first row
        f.rows, f.seqs, f.fields, f.gaps = [rows[mine]], [first_seq + mine], fields, 0

    # ------------------------------------------------------------------ collect
    async def describe_collect(self) -> dict[str, dict[str, DataKey]]:
        """The data keys of one stream named after the flyer (so `bp.fly([flyer])` needs no
        declare_stream)."""
        keys: dict[str, DataKey] = {}
        for a in self._axes:
            lo, hi = a.limits
            for suffix, field, unit in COLUMNS:
                dk: dict[str, Any] = {"source": f"piezod://{a.name}/telemetry/{field}",
                                      "dtype": "number", "shape": [], "dtype_numpy": "<f8",
                                      "units": unit}
                if unit == "m" and suffix != "-error":
                    dk["limits"] = {"control": {"low": lo, "high": hi}}
                    dk["precision"] = 9
                keys[a.name + suffix] = dk      # type: ignore[assignment]
            keys[f"{a.name}-tick"] = {"source": f"piezod://{a.name}/telemetry/seq",
                                      "dtype": "integer", "shape": [], "dtype_numpy": "<i8"}
        return {self.name: keys}

    def rows(self) -> dict[str, np.ndarray]:
        """The flight's rows per axis name (the approach left out): the telemetry fields'
        columns, plus `seq`, the tick index."""
        out = {}
        for f in self._flights:
            if not f.rows:
                raise FlyError(f"{f.axis.name}: no rows collected (complete() first)")
            data, seq = np.concatenate(f.rows), np.concatenate(f.seqs)
            skip = int(f.start.get("approach") or 0)
            cols = {k: data[skip:, i] for i, k in enumerate(f.fields)}
            cols["seq"] = seq[skip:]
            out[f.axis.name] = cols
        return out

    def collect_pages(self) -> Iterator[PartialEventPage]:
        if self._collecting is None or not self._collecting.done():
            raise FlyError(f"{self.name or 'flyer'}: complete() before collect")
        rows = self.rows()
        data: dict[str, list[Any]] = {}
        stamps: dict[str, list[float]] = {}
        times: list[float] = []
        for a in self._axes:
            cols = rows[a.name]
            wall = (float(a._clock["tick0_realtime"]) + cols["t"]).tolist()
            if not times:
                times = wall
            for suffix, field, _ in COLUMNS:
                data[a.name + suffix] = cols[field].tolist()
                stamps[a.name + suffix] = wall
            data[f"{a.name}-tick"] = cols["seq"].astype(int).tolist()
            stamps[f"{a.name}-tick"] = wall
        self._collecting = None
        for f in self._flights:
            f.state = "collected"
        yield PartialEventPage(data=data, timestamps=stamps, time=times)

    async def stop(self, success: bool = True) -> None:
        """Stop every axis (PiezodAxis.stop)."""
        await asyncio.gather(*(a.stop(success=success) for a in self._axes))


def _is_nested(value: Any) -> bool:
    """Whether `value` is a sequence of arrays (one an axis) rather than one array."""
    try:
        first = value[0]
    except (TypeError, IndexError, KeyError):
        return False
    return isinstance(first, (list, tuple, np.ndarray))
