"""The trajectories the daemon knows: loaded, queued, playing and finished ones, by id.

The C loop plays one trajectory and keeps one more in its mailbox until that one's start
tick.  A trajectory asked for while the mailbox is full waits here (`waiting`) and the
serve loop hands it over once the mailbox frees (`handoff`), so no handler has to wait.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Callable, Iterator, Literal

import numpy as np

from piezod.protocol import Code, ProtocolError

__all__ = ["TrajState", "Trajectory", "Registry", "Kind"]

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

    @property
    def n(self) -> int:
        """Samples (ticks) long."""
        return len(self.x)

    @property
    def active(self) -> bool:
        return self.state in ACTIVE


class Registry:
    """Trajectories by id (ids only grow); finished and loaded ones beyond the newest `keep`
    are forgotten."""

    def __init__(self, keep: int = 100) -> None:
        self.keep = keep
        self._items: dict[int, Trajectory] = {}
        self._active: dict[int, Trajectory] = {}   # queued and running (at most one: each
                                                   # queued one supersedes the others)
        self._next_id = 1
        self.waiting: Trajectory | None = None   # queued, for the loop's mailbox to free
        self.held_upto = 0                       # ids up to this one must not play (abort)

    def __iter__(self) -> Iterator[Trajectory]:
        return iter(self._items.values())

    def __len__(self) -> int:
        return len(self._items)

    def new(self, kind: Kind, x: np.ndarray, v: np.ndarray, a: np.ndarray) -> Trajectory:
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

    def active(self) -> list[Trajectory]:
        """The queued and running ones, oldest first."""
        return list(self._active.values())

    def running(self) -> Trajectory | None:
        return next((t for t in self._active.values() if t.state is TrajState.RUNNING), None)

    def queue(self, t: Trajectory, start_tick: int, handed: bool) -> None:
        """`t` queued from `start_tick`, superseding every active one; given to the loop
        (`handed`) or waiting here for its mailbox."""
        self.cancel_active()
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

    def refresh(self, playing: int, done: int, withdrawn: int = 0) -> None:
        """States from the loop's progress: `playing` is the id it last switched to, `done`
        the id of the last one it finished or replaced, `withdrawn` the last it took back
        from its mailbox unplayed.  Queued -> running once it plays, or cancelled once
        withdrawn; running -> done once finished or replaced by a newer one."""
        for t in list(self._active.values()):
            if t.state is TrajState.QUEUED and t.handed and t.id == withdrawn:
                t.state = TrajState.CANCELLED
                del self._active[t.id]
                continue
            if t.state is TrajState.QUEUED and t.handed and playing >= t.id:
                t.state = TrajState.RUNNING
            if t.state is TrajState.RUNNING and (done >= t.id or playing > t.id):
                t.state = TrajState.DONE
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
        self.held_upto = self._next_id - 1

    def must_hold(self, playing: int, done: int) -> bool:
        """True when the loop plays a trajectory an abort has stopped."""
        return done < playing <= self.held_upto
