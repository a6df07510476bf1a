"""Trajectories: load_trajectory, start_trajectory, cancel_trajectory, trajectory_status."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from piezod import references
from piezod.daemon.commands.common import (Frames, Params, need_running, number, on_target_after,
                                           on_target_of, progress, queue, setpoint_at,
                                           start_tick)
from piezod.daemon.commands.motion import stop
from piezod.daemon.registry import TrajState, Trajectory
from piezod.protocol import Code, ProtocolError, frame_array
from piezod.trajectory import TrajectoryError, derivatives, move_profile, validate

if TYPE_CHECKING:
    from piezod.daemon.server import Daemon

__all__ = ["load_trajectory", "start_trajectory", "cancel_trajectory", "trajectory_status"]

MATCH_X = 5e-9           # m: how close the first sample must be to the setpoint it starts from
MATCH_V = 1e-6           # m/s
MAX_AHEAD = 86400.0      # s: how far after the daemon's time now `at` may ask a start for


def _named(d: Daemon, params: Params) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The samples (m, m/s, m/s^2) of a named reference with its parameters, checked and
    its length capped in closed form before any sample is made."""
    try:
        ref = references.build(params["name"], params.get("params", {}), d.rate,
                               d.cfg.limits.max_samples)
    except references.ReferenceError as exc:
        raise ProtocolError(Code.LIMIT if exc.over_limit else Code.BAD_PARAMS, str(exc)) from None
    _, x, v, a = ref.sample(d.rate)
    return x, v, a


def _uploaded(d: Daemon, params: Params, frames: Frames) -> tuple[np.ndarray, ...]:
    """The samples of an upload: x (m), and v (m/s), a (m/s^2) given or derived."""
    x = frame_array(params["x"], frames, "x")
    cap = d.cfg.limits.max_samples
    if len(x) > cap:
        raise ProtocolError(Code.LIMIT, f"{len(x)} samples is over the cap of {cap}")
    if "v" in params and "a" in params:
        return x, frame_array(params["v"], frames, "v"), frame_array(params["a"], frames, "a")
    return (x, *derivatives(x, d.rate))


def load_trajectory(d: Daemon, params: Params, frames: Frames) -> dict[str, Any]:
    """Validate and keep a trajectory; a rejected one changes nothing."""
    if "name" in params and ({"x", "v", "a"} & set(params)):
        raise ProtocolError(Code.BAD_PARAMS, "give either name (a named reference) or x "
                                             "(samples), not both")
    if "name" in params:
        x, v, a = _named(d, params)
    elif "x" in params:
        x, v, a = _uploaded(d, params, frames)
    else:
        raise ProtocolError(Code.BAD_PARAMS, "give either name (a named reference) or x (samples)")
    try:
        validate(x, v, a, d.cfg.limits, d.rate)
    except TrajectoryError as exc:
        raise ProtocolError(Code.LIMIT, str(exc)) from None
    t = d.registry.new("upload", np.array(x), np.array(v), np.array(a))
    return {"id": t.id, "samples": t.n, "duration": t.n / d.rate}


def _prepend_approach(d: Daemon, t: Trajectory, s0: tuple[float, float, float]) -> None:
    """A move from the setpoint state s0 (m, m/s, m/s^2) to t's first sample, put before it."""
    if abs(t.v[0]) > MATCH_V:
        raise ProtocolError(Code.LIMIT, "an approach move needs a trajectory that starts at rest")
    try:
        ax, av, aa = move_profile(s0, float(t.x[0]), d.cfg.limits, d.rate)
    except TrajectoryError as exc:
        raise ProtocolError(Code.LIMIT, f"no approach move: {exc}") from None
    if len(ax) + t.n > d.cfg.limits.max_samples:
        raise ProtocolError(Code.LIMIT, f"the approach move ({len(ax)} samples) and the "
                                        f"trajectory ({t.n}) are over the cap of "
                                        f"{d.cfg.limits.max_samples} samples")
    t.approach = len(ax)
    t.x, t.v, t.a = np.concatenate([ax, t.x]), np.concatenate([av, t.v]), np.concatenate([aa, t.a])


def _start_time(d: Daemon, params: Params) -> float | None:
    """Daemon time (s) from `at`, or from the host's `at_monotonic` or `at_realtime` (s);
    None when none is given; BAD_PARAMS for more than one."""
    given = [k for k in ("at", "at_monotonic", "at_realtime") if k in params]
    if len(given) > 1:
        raise ProtocolError(Code.BAD_PARAMS, f"give one of at, at_monotonic and at_realtime, "
                                             f"not {' and '.join(given)}")
    if not given:
        return None
    v = number(params, given[0])
    if given[0] == "at_monotonic":
        return d.clock.daemon_time_of(monotonic=v)
    if given[0] == "at_realtime":
        return d.clock.daemon_time_of(realtime=v)
    return v


def start_trajectory(d: Daemon, params: Params, frames: Frames) -> dict[str, Any]:
    """Play a loaded trajectory from daemon time `at` (s) or as soon as possible; its first
    sample must continue the setpoint unless `approach` asks for a move to it first; with
    `record`, its rows from its start tick to its end go to trajectory-ID-DATE.h5."""
    need_running(d)
    t = d.registry.get(params.get("id"))
    if t.state is not TrajState.LOADED:
        raise ProtocolError(Code.BUSY, f"trajectory {t.id} is {t.state.value}")
    if params.get("record", False) is not True:
        return _start(d, t, params)
    from piezod.daemon.recorder import _stamp

    res = d.recorder.reserve(None, f"trajectory-{t.id}-{_stamp()}")
    try:
        out = _start(d, t, params)
    except BaseException:              # refused: no recording, no file
        res.discard()
        raise
    first = int(t.start_tick)          # the tick its first sample (or its approach) plays at
    d.recorder.begin(res, first, first + t.n, traj=t.id, approach=t.approach)
    out["recording"] = str(res.final)
    return out


def _start(d: Daemon, t: Trajectory, params: Params) -> dict[str, Any]:
    at = _start_time(d, params)
    now = d.loop.tick / d.rate
    if at is not None and at > now + MAX_AHEAD:
        raise ProtocolError(Code.LIMIT, f"at = {at:.6g} s is more than {MAX_AHEAD:g} s after "
                                        f"the daemon's time now ({now:.3f} s)")
    start = start_tick(d, None if at is None else max(at, 0.0))    # a past time: at once
    s0 = setpoint_at(d, start)
    own = on_target_of(d, params)          # its own on target, given to the loop with it
    if abs(t.x[0] - s0[0]) > MATCH_X or abs(t.v[0] - s0[1]) > MATCH_V:
        if params.get("approach", False) is not True:
            raise ProtocolError(Code.LIMIT, (
                f"the trajectory starts at {t.x[0]:.6g} m, {t.v[0]:.3g} m/s; the setpoint "
                f"at its start will be {s0[0]:.6g} m, {s0[1]:.3g} m/s: pass approach=true "
                f"for an approach move"))
        before = t.x, t.v, t.a, t.approach
        _prepend_approach(d, t, s0)
        t.on_target = own
        try:
            out = queue(d, t, start)
        except ProtocolError:               # refused: the trajectory is as it was loaded
            t.x, t.v, t.a, t.approach = before
            t.on_target = None
            raise
    else:
        t.on_target = own
        try:
            out = queue(d, t, start)
        except ProtocolError:
            t.on_target = None
            raise
    out["approach"] = t.approach
    out["start_monotonic"] = d.clock.monotonic(out["start_time"])
    out["start_realtime"] = d.clock.realtime(out["start_time"])
    return out


def cancel_trajectory(d: Daemon, params: Params, frames: Frames) -> dict[str, Any]:
    """A queued or running trajectory ends with a smooth stop (as `stop`)."""
    t = d.registry.get(params.get("id"))
    d.refresh()
    if t.active:
        return stop(d, {}, frames)
    raise ProtocolError(Code.BUSY, f"trajectory {t.id} is {t.state.value}")


def trajectory_status(d: Daemon, params: Params, frames: Frames) -> dict[str, Any]:
    d.refresh()
    t = d.registry.get(params.get("id"))
    done = {TrajState.RUNNING: None, TrajState.DONE: 1.0}.get(t.state, 0.0)
    return {"id": t.id, "state": t.state.value,
            "progress": progress(d, t) if done is None else done, "samples": t.n,
            "start_time": None if t.start_tick is None else t.start_tick / d.rate,
            "on_target": on_target_after(d, t)}
