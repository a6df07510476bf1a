"""Setpoint moves: move_to, stop, abort."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from piezod.daemon.commands.common import (Frames, Params, need_running, number, on_target_of,
                                           queue, setpoint_at, start_tick)
from piezod.protocol import Code, ProtocolError
from piezod.trajectory import TrajectoryError, move_profile, stop_profile

if TYPE_CHECKING:
    from piezod.daemon.server import Daemon

__all__ = ["move_to", "stop", "abort"]


def move_to(d: Daemon, params: Params, frames: Frames) -> dict[str, Any]:
    """A quintic move from the setpoint state at its start tick to x (m), within the limits;
    its own on-target `tolerance` (m) and `settle` (s) for the hold after it, if given."""
    need_running(d)
    x = number(params, "x")
    lim = d.cfg.limits
    if not lim.x_min <= x <= lim.x_max:
        raise ProtocolError(Code.LIMIT, f"x = {x:.6g} m is outside the position limits "
                                        f"[{lim.x_min:g}, {lim.x_max:g}] m")
    start = start_tick(d)
    try:
        prof = move_profile(setpoint_at(d, start), x, lim, d.rate)
    except TrajectoryError as exc:
        raise ProtocolError(Code.LIMIT, str(exc)) from None
    t = d.registry.new("move", *prof)
    t.on_target = on_target_of(d, params)
    return queue(d, t, start)


def stop(d: Daemon, params: Params, frames: Frames) -> dict[str, Any]:
    """Decelerate smoothly to rest from the setpoint state at the start tick."""
    need_running(d)
    start = start_tick(d)
    try:
        prof = stop_profile(setpoint_at(d, start), d.cfg.limits, d.rate)
    except TrajectoryError as exc:
        raise ProtocolError(Code.LIMIT, str(exc)) from None
    return queue(d, d.registry.new("stop", *prof), start)


def abort(d: Daemon, params: Params, frames: Frames) -> dict[str, Any]:
    """Hold the present setpoint now; nothing queued so far plays."""
    d.loop.hold()
    d.registry.abort()
    return {"held": True}
