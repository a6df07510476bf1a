"""The trajectories the daemon knows: loaded, queued, playing and finished ones, by id.

The C loop plays one trajectory and keeps one more in its mailbox until that one's start
tick.  A trajectory asked for while the mailbox is full waits here (`waiting`) and the
serve loop hands it over once the mailbox frees (`handoff`), so no handler has to wait.

The arrays it keeps are bounded in count (`keep`) and in bytes (`max_bytes`, MAX_BYTES): a
new trajectory first evicts the oldest finished ones, then the oldest loaded ones, until it
fits; one queued or running is never evicted, and if it still does not fit it is refused
(LIMIT).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Callable, Iterator, Literal

import numpy as np

from piezod.protocol import Code, ProtocolError

__all__ = ["TrajState", "Trajectory", "Registry", "Kind", "MAX_BYTES"]

MAX_BYTES = 256 * 1024 * 1024    # bytes of x, v, a kept for every trajectory together
ORDERS_KEPT = 1000               # queue orders remembered (of the trajectories queued last)

Kind = Literal["upload", "move", "stop", "excite"]


class TrajState(str, Enum):
    """A trajectory's state; the values are the wire strings of trajectory_status."""

    LOADED = "loaded"          # validated and kept, not started
    QUEUED = "queued"          # given a start tick, not playing yet
    RUNNING = "running"        # the loop plays it
    DONE = "done"              # played to its end, or replaced by a newer one
    CANCELLED = "cancelled"    # stopped, aborted, or superseded before it ended


ACTIVE = (TrajState.QUEUED, TrajState.RUNNING)
FINISHED = (TrajState.DONE, TrajState.CANCELLED)


@dataclass(eq=False)
class Trajectory:
    id: int
    kind: Kind
    x: np.ndarray                    # setpoints a tick, m
    v: np.ndarray                    # m/s
    a: np.ndarray                    # m/s^2
    state: TrajState = TrajState.LOADED
    start_tick: int | None = None    # the loop tick its first sample plays at
    approach: int = 0                # samples of an approach move prepended to it
    handed: bool = False             # given to the C loop (False while it waits here)
    order: int = 0                   # when it was queued: 1, 2, ... (0 = never); ids are
                                     # not that order (an older upload may start later)
    on_target: tuple[float, float] | None = None   # its own on-target tolerance (m) and
                                                   # settle (s); None: the configured ones

    @property
    def n(self) -> int:
        """Samples (ticks) long."""
        return len(self.x)

    @property
    def active(self) -> bool:
        return self.state in ACTIVE

    @property
    def nbytes(self) -> int:
        return self.x.nbytes + self.v.nbytes + self.a.nbytes


class Registry:
    """Trajectories by id (ids only grow); finished and loaded ones beyond the newest `keep`,
    or beyond `max_bytes` of arrays, are forgotten, oldest (and finished) first."""

    def __init__(self, keep: int = 100, max_bytes: int = MAX_BYTES) -> None:
        self.keep, self.max_bytes = keep, max_bytes
        self._items: dict[int, Trajectory] = {}
        self._active: dict[int, Trajectory] = {}   # queued and running (at most one: each
                                                   # queued one supersedes the others)
        self._next_id = 1
        self.waiting: Trajectory | None = None   # queued, for the loop's mailbox to free
        self.held_upto = 0                       # queued up to this order must not play (abort)
        self._queued = 0                         # the last order given
        self._orders: dict[int, int] = {}        # id -> order of the last ORDERS_KEPT queued

    def __iter__(self) -> Iterator[Trajectory]:
        return iter(self._items.values())

    def __len__(self) -> int:
        return len(self._items)

    @property
    def last_id(self) -> int:
        """The id of the newest trajectory made (0 before the first)."""
        return self._next_id - 1

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays kept."""
        return sum(t.nbytes for t in self._items.values())

    def _make_room(self, need: int) -> None:
        """Evict finished, then loaded, trajectories (oldest first) until `need` more bytes
        fit in max_bytes; LIMIT if they cannot, with nothing evicted."""
        total = self.nbytes
        if total + need <= self.max_bytes:
            return
        order = ([t for t in self._items.values() if t.state in FINISHED]
                 + [t for t in self._items.values() if t.state is TrajState.LOADED])
        drop, freed = [], 0
        for t in order:
            if total - freed + need <= self.max_bytes:
                break
            drop.append(t.id)
            freed += t.nbytes
        if total - freed + need > self.max_bytes:
            mib = 1024 * 1024
            raise ProtocolError(Code.LIMIT, (
                f"a trajectory of {need / mib:.1f} MiB does not fit in the "
                f"{self.max_bytes / mib:.0f} MiB the daemon keeps for trajectories: "
                f"{(total - freed) / mib:.1f} MiB are queued or running"))
        for k in drop:
            del self._items[k]

    def new(self, kind: Kind, x: np.ndarray, v: np.ndarray, a: np.ndarray) -> Trajectory:
        """A loaded trajectory, room made for it first (or LIMIT, nothing changed)."""
        self._make_room(x.nbytes + v.nbytes + a.nbytes)
        t = Trajectory(self._next_id, kind, x, v, a)
        self._next_id += 1
        self._items[t.id] = t
        idle = [k for k, u in self._items.items() if not u.active]
        for k in idle[:-self.keep]:
            del self._items[k]
        return t

    def get(self, tid: object) -> Trajectory:
        """The trajectory `tid`, or ProtocolError NOT_FOUND."""
        t = self._items.get(tid) if isinstance(tid, int) and not isinstance(tid, bool) else None
        if t is None:
            raise ProtocolError(Code.NOT_FOUND, f"no trajectory with id {tid!r}")
        return t

    def find(self, tid: int) -> Trajectory | None:
        """The trajectory `tid`, or None if there is none (or it was forgotten)."""
        return self._items.get(tid)

    def active(self) -> list[Trajectory]:
        """The queued and running ones, oldest first."""
        return list(self._active.values())

    def running(self) -> Trajectory | None:
        return next((t for t in self._active.values() if t.state is TrajState.RUNNING), None)

    def order(self, tid: int) -> int:
        """When trajectory `tid` was queued (1, 2, ...; 0 if never, or long forgotten): the
        loop plays them in that order, whatever their ids."""
        return self._orders.get(tid, 0)

    def is_held(self, tid: int) -> bool:
        """Whether an abort has stopped trajectory `tid` (it must not play)."""
        return 0 < self.order(tid) <= self.held_upto

    def queue(self, t: Trajectory, start_tick: int, handed: bool) -> None:
        """`t` queued from `start_tick`, superseding every active one; given to the loop
        (`handed`) or waiting here for its mailbox."""
        self.cancel_active()
        self._queued += 1
        t.order = self._queued
        self._orders[t.id] = t.order
        if len(self._orders) > ORDERS_KEPT:
            del self._orders[next(iter(self._orders))]
        t.state, t.start_tick, t.handed = TrajState.QUEUED, start_tick, handed
        self._active[t.id] = t
        if not handed:
            self.waiting = t

    def handoff(self, send: Callable[[Trajectory], bool]) -> Trajectory | None:
        """Offer the waiting trajectory to the loop (`send` is False while its mailbox is
        full); the one handed over, or None."""
        t = self.waiting
        if t is None or not send(t):
            return None
        t.handed, self.waiting = True, None
        return t

    def refresh(self, playing: int, done: int, withdrawn: int = 0, cut: int = 0) -> None:
        """States from the loop's progress: `playing` is the id it last switched to, `done`
        the id of the last one it finished or replaced, `withdrawn` the last it took back
        from its mailbox unplayed.  Queued -> running once it plays, or cancelled once
        withdrawn; running -> done once finished or replaced by one queued after it (by
        queue order, not id), or cancelled when `cut`, the last the loop stopped before its
        end (a fault, a hold, an enable, a shutdown)."""
        p, dn = self.order(playing), self.order(done)
        for t in list(self._active.values()):
            if t.state is TrajState.QUEUED and t.handed and t.id == withdrawn:
                t.state = TrajState.CANCELLED
                del self._active[t.id]
                continue
            if t.state is TrajState.QUEUED and t.handed and p >= t.order:
                t.state = TrajState.RUNNING
            if t.state is TrajState.RUNNING and (dn >= t.order or p > t.order):
                t.state = TrajState.CANCELLED if t.id == cut else TrajState.DONE
                del self._active[t.id]

    def cancel_active(self) -> None:
        """Queued and running ones cancelled; the waiting one is not handed over."""
        for t in self._active.values():
            t.state = TrajState.CANCELLED
        self._active.clear()
        self.waiting = None

    def abort(self) -> None:
        """As cancel_active, and none of the trajectories known so far may play any more:
        one the loop takes from its mailbox after an abort is held (`must_hold`)."""
        self.cancel_active()
        self.held_upto = self._queued

    def must_hold(self, playing: int, done: int) -> bool:
        """True when the loop plays a trajectory an abort has stopped."""
        p = self.order(playing)
        return self.order(done) < p <= self.held_upto and p > 0
