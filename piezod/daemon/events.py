"""Events on the telemetry PUB (topic `events/`): trajectories started, done and cancelled;
the loop's state, faults and on target, each with its trajectory id, daemon time and the
host's clocks at that instant; and the clock mapping `hello` and `status` give.

The serve loop calls `EventWatcher.poll` every pass.  Trajectory events come from the
registry's states (refreshed from the loop just before); state, fault and on-target events
from the ring's rows, so their daemon time is the tick's own.  Nothing here waits.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import msgpack
import numpy as np

from piezod.records import FIELD_NAMES, FLAG_ON_TARGET, STATE_NAMES, unpack_flags

if TYPE_CHECKING:
    from piezod.core.rtloop import RtLoop
    from piezod.daemon.registry import Registry
    from piezod.daemon.sockets import Sockets

__all__ = ["HostClock", "EventWatcher", "TOPIC"]

TOPIC = b"events/"
_T, _FLAGS = FIELD_NAMES.index("t"), FIELD_NAMES.index("flags")


def _realtime_offset_ns() -> int:
    """CLOCK_REALTIME - CLOCK_MONOTONIC now, ns (the smaller of two reads' brackets)."""
    best = None
    for _ in range(3):
        a = time.monotonic_ns()
        r = time.clock_gettime_ns(time.CLOCK_REALTIME)
        b = time.monotonic_ns()
        if best is None or b - a < best[0]:
            best = (b - a, r - (a + b) // 2)
    assert best is not None
    return best[1]


class HostClock:
    """Daemon time against the host's clocks: tick k is due at CLOCK_MONOTONIC
    t0_ns + k * period_ns (the loop's own schedule); CLOCK_REALTIME is CLOCK_MONOTONIC plus
    the offset measured when the daemon started (`drift`: how far it has moved since, as NTP
    slews the wall clock)."""

    def __init__(self, loop: RtLoop) -> None:
        self.loop = loop
        self.offset_ns = _realtime_offset_ns()

    def monotonic(self, daemon_time: float) -> float:
        """CLOCK_MONOTONIC (s) of daemon time `daemon_time` (s)."""
        return (self.loop.t0_ns + daemon_time * 1e9) / 1e9

    def realtime(self, daemon_time: float) -> float:
        """CLOCK_REALTIME (s, Unix time) of daemon time `daemon_time` (s), by the offset at
        start."""
        return (self.loop.t0_ns + self.offset_ns + daemon_time * 1e9) / 1e9

    def daemon_time_of(self, monotonic: float | None = None,
                       realtime: float | None = None) -> float:
        """Daemon time (s) of a host instant, CLOCK_MONOTONIC or CLOCK_REALTIME (s); the
        wall clock through the offset now."""
        if realtime is not None:
            monotonic = realtime - _realtime_offset_ns() / 1e9
        assert monotonic is not None
        return monotonic - self.loop.t0_ns / 1e9

    def info(self) -> dict[str, Any]:
        """The mapping as hello and status give it."""
        return {"tick0_monotonic": self.loop.t0_ns / 1e9,
                "tick0_realtime": (self.loop.t0_ns + self.offset_ns) / 1e9,
                "period": self.loop.period_ns / 1e9,
                "realtime_drift": (_realtime_offset_ns() - self.offset_ns) / 1e9}


class EventWatcher:
    """Publishes, once each, what changed since the last poll."""

    def __init__(self, loop: RtLoop, registry: Registry, sockets: Sockets, clock: HostClock,
                 rate: float) -> None:
        self.loop, self.registry, self.sockets, self.clock = loop, registry, sockets, clock
        self.rate = rate                          # Hz
        self.next_seq = loop.seq
        self.last: tuple[int, int, bool] | None = None   # state, fault, on target of the row before
        self.states: dict[int, str] = {}          # trajectory id -> the state last published
        self.newest = registry.last_id            # ids above it are yet to be looked at
        self.sent = 0

    def _send(self, event: str, daemon_time: float, **what: Any) -> None:
        msg = {"event": event, "time": daemon_time,
               "monotonic": self.clock.monotonic(daemon_time),
               "realtime": self.clock.realtime(daemon_time), **what}
        self.sockets.publish([TOPIC, msgpack.packb(msg)])
        self.sent += 1

    def poll(self) -> None:
        self._trajectories()
        self._rows()

    def _trajectories(self) -> None:
        """started / done / cancelled from the registry's states."""
        reg, now = self.registry, self.loop.tick / self.rate
        seen = {t.id: t for t in reg.active()}
        for tid in range(self.newest + 1, reg.last_id + 1):   # queued and over since
            t = reg.find(tid)
            if t is not None and t.order and tid not in seen:
                seen[tid] = t
        self.newest = reg.last_id
        for tid in list(self.states):
            if tid not in seen:
                t = reg.find(tid)
                if t is None:                     # forgotten already: it finished
                    del self.states[tid]
                else:
                    seen[tid] = t
        for tid, t in seen.items():
            was, state = self.states.get(tid), t.state.value
            if state == was:
                continue
            start = None if t.start_tick is None else t.start_tick / self.rate
            if state in ("running", "done") and was in (None, "queued"):
                self._send("started", start if start is not None else now, id=tid, kind=t.kind)
            if state == "done":
                end = start + t.n / self.rate if start is not None else now
                self._send("done", min(end, now), id=tid, kind=t.kind)
            elif state == "cancelled":
                self._send("cancelled", now, id=tid, kind=t.kind)
            if state in ("done", "cancelled"):
                self.states.pop(tid, None)
            else:
                self.states[tid] = state

    def _rows(self) -> None:
        """state / fault / on_target from the ring's new rows, at their own ticks."""
        loop = self.loop
        seq = loop.seq
        start = max(self.next_seq, seq - (loop.capacity - 1))
        if seq <= start:
            return
        rows = loop.records(start, seq)
        self.next_seq = seq
        flags = rows[:, _FLAGS].astype(np.int64)
        _, state, fault = unpack_flags(flags)
        ont = (flags & FLAG_ON_TARGET) != 0
        prev = self.last if self.last is not None else (int(state[0]), int(fault[0]),
                                                        bool(ont[0]))
        ps, pf, po = (np.concatenate([[p], a]) for p, a in
                      zip(prev, (state, fault, ont)))
        changed = np.flatnonzero((ps[1:] != ps[:-1]) | (pf[1:] != pf[:-1])
                                 | (po[1:] != po[:-1]))
        for i in changed:
            t = float(rows[i, _T])
            if state[i] != ps[i]:
                self._send("state", t, state=STATE_NAMES[int(state[i])],
                           previous=STATE_NAMES[int(ps[i])])
            if fault[i] != pf[i] and fault[i] != 0:
                self._send("fault", t, fault=loop.fault)
            if ont[i] != po[i]:
                self._send("on_target", t, on_target=bool(ont[i]), id=loop.progress()[2])
        self.last = (int(state[-1]), int(fault[-1]), bool(ont[-1]))
