"""What several command handlers share: parameter checks, state checks, start ticks, queueing."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from piezod.protocol import Code, ProtocolError

if TYPE_CHECKING:
    from piezod.daemon.registry import Trajectory
    from piezod.daemon.server import Daemon

__all__ = ["START_LEAD", "Start", "number", "need_running", "start_tick", "setpoint_at", "queue",
           "progress", "on_target_of", "on_target_after", "Params",
           "Frames"]

Params = dict[str, Any]
Frames = list[bytes]

START_LEAD = 0.02        # s from a command to the tick its trajectory starts at


def number(params: Params, key: str, default: float | None = None) -> float:
    """params[key] as a finite float (or `default`); BAD_PARAMS otherwise."""
    v = params.get(key, default)
    if v is None:
        raise ProtocolError(Code.BAD_PARAMS, f"missing parameter {key!r}")
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise ProtocolError(Code.BAD_PARAMS, f"{key} must be a finite number")
    return float(v)


def need_running(d: Daemon) -> None:
    """FAULT or NOT_ENABLED unless the loop runs closed loop."""
    loop = d.loop
    st = loop.state
    if st == "fault":
        raise ProtocolError(Code.FAULT, f"the loop is in fault ({loop.fault}): clear_fault first")
    if st != "running":
        why = (": the controller refused the last enable_output" if loop.enable_refused else
               ": enable_output first")
        raise ProtocolError(Code.NOT_ENABLED, f"the output is {st}{why}")


class Start(NamedTuple):
    """Where a trajectory asked for now starts: its tick, and the trajectory waiting in the
    loop's mailbox that it supersedes (None: none, or one about to start, which plays
    first)."""

    tick: int
    supersedes: int | None = None


def start_tick(d: Daemon, at: float | None = None) -> Start:
    """Where a trajectory asked for now starts: START_LEAD ahead; not before daemon time
    `at` (s).  A trajectory waiting in the loop's mailbox that starts more than START_LEAD
    from now is superseded (the new one is planned without it, and `queue` withdraws it);
    one about to start is not (the new one starts START_LEAD after it).  BUSY while the
    mailbox holds one an abort stopped (the loop takes it back at its next tick)."""
    lead = max(2, int(START_LEAD * d.rate))
    tick = d.loop.tick + lead
    box = d.loop.mailbox()
    supersedes = None
    if box is not None:
        if d.registry.is_held(box[0]):
            raise ProtocolError(Code.BUSY, f"aborted trajectory {box[0]} waits in the loop's "
                                           f"mailbox until {box[1] / d.rate:.3f} s")
        if box[1] > tick:
            supersedes = box[0]
        else:
            tick = box[1] + lead
    if at is not None:
        tick = max(tick, int(round(at * d.rate)))
    return Start(tick, supersedes)


def setpoint_at(d: Daemon, start: Start) -> tuple[float, float, float]:
    """The setpoint state (m, m/s, m/s^2) a trajectory starting at `start` continues: without
    the mailbox's trajectory when it supersedes that one."""
    return d.loop.setpoint_state(start.tick, skip_mailbox=start.supersedes is not None)


def queue(d: Daemon, t: Trajectory, start: Start) -> dict[str, Any]:
    """Queue `t` from `start` (it supersedes what is active): to the loop now when its
    mailbox is free, else it waits in the registry for the serve loop to hand it over.  A
    superseded trajectory in the mailbox is withdrawn first: BUSY, before anything changes,
    if it is about to start meanwhile."""
    if start.supersedes is not None:
        box = d.loop.mailbox()
        if box is not None and box[0] == start.supersedes:
            if box[1] <= d.loop.tick + 2:
                raise ProtocolError(Code.BUSY, f"trajectory {box[0]} in the loop's mailbox is "
                                               f"about to start: ask again")
            d.loop.withdraw()
    handed = d.loop.queue(t.x, t.v, t.a, start.tick, t.id, t.on_target)
    d.registry.queue(t, start.tick, handed)
    return {"id": t.id, "start_time": start.tick / d.rate, "duration": t.n / d.rate,
            "samples": t.n}


def on_target_of(d: Daemon, params: Params) -> tuple[float, float] | None:
    """A move's or trajectory's own on-target (tolerance m, settle s) from its `tolerance`
    and `settle` parameters, the configured value for the one not given; None if neither."""
    if "tolerance" not in params and "settle" not in params:
        return None
    cfg = d.cfg.loop
    return (number(params, "tolerance", cfg.on_target_tolerance),
            number(params, "settle", cfg.on_target_settle))


def on_target_after(d: Daemon, t: Trajectory) -> bool:
    """Whether the axis is on target after `t`: it played to its end, it is the last one
    the loop finished, nothing plays or waits since, and the loop says on target."""
    from piezod.daemon.registry import TrajState

    done = d.loop.progress()[2]
    return (t.state is TrajState.DONE and done == t.id and d.loop.cut_id != t.id
            and d.loop.mailbox() is None and d.loop.on_target)


def progress(d: Daemon, t: Trajectory) -> float:
    """How much of a running trajectory has played, 0-1."""
    return min(1.0, d.loop.progress()[1] / t.n) if t.n else 1.0
