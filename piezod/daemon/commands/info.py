"""Read-only commands: hello, status, get_controller, snapshot.  None of them changes the
loop, the controller or the trajectories."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np

from piezod import __version__, references
from piezod.daemon.commands.common import Frames, Params, number, progress
from piezod.daemon.commands.params import describe
from piezod.daemon.registry import TrajState
from piezod.params import CONTROLLER_KINDS
from piezod.protocol import PROTOCOL_VERSION, array_frame
from piezod.records import RECORD_FIELDS

if TYPE_CHECKING:
    from piezod.daemon.server import Daemon

__all__ = ["hello", "status", "get_controller", "snapshot", "build_status"]

MAX_SNAPSHOT = 3600.0    # s asked for at most (clamped to what the ring holds)
UNITS = {"position": "m", "velocity": "m/s", "acceleration": "m/s^2", "voltage": "V",
         "time": "s"}


def hello(d: Daemon, params: Params, frames: Frames) -> dict[str, Any]:
    lim, cp = d.cfg.limits, d.cp
    return {"protocol": PROTOCOL_VERSION, "version": __version__, "rate_hz": d.rate,
            "backend": d.backend.name, "plant": d.preset.name, "commands": sorted(d.commands),
            "controllers": list(CONTROLLER_KINDS), "references": list(references.NAMES),
            "units": UNITS,
            "limits": {"x_min": lim.x_min, "x_max": lim.x_max, "v_max": lim.v_max,
                       "a_max": lim.a_max, "j_max": lim.j_max, "max_samples": lim.max_samples,
                       "u_min": cp.u_min, "u_max": cp.u_max, "slew": cp.slew},
            "telemetry": {"fields": [f for f, _ in RECORD_FIELDS],
                          "units": [u for _, u in RECORD_FIELDS]},
            "params": {n: describe(c.params, d) for n, c in sorted(d.commands.items())},
            "reference_params": {n: references.describe(n) for n in references.NAMES},
            "clock": d.clock.info()}


def build_status(d: Daemon) -> dict[str, Any]:
    """The status map (docs/protocol.md), also published on status/."""
    loop = d.loop
    d.refresh()
    seq = loop.seq
    last = loop.records(seq - 1, seq)[0] if seq else np.full(len(RECORD_FIELDS), np.nan)
    active = d.registry.active()
    run = next((t for t in active if t.state is TrajState.RUNNING), None)
    traj = None if run is None else {"id": run.id, "state": run.state.value,
                                     "progress": progress(d, run)}
    fault = loop.fault
    if fault and d.backend.fault_reason():
        fault = f"{fault}: {d.backend.fault_reason()}"
    return {"state": loop.state, "fault": fault, "backend": d.backend.status(),
            "output_enabled": loop.state == "running", "enable_refused": loop.enable_refused,
            "time": float(loop.tick / d.rate), "seq": int(seq), "rate_hz": d.rate,
            "controller": d.cp.kind, "controller_refused": d.controller_refused,
            "position": float(last[1]), "setpoint": float(last[2]), "error": float(last[3]),
            "voltage": float(last[5]), "trajectory": traj, "envelope": loop.envelope_cuts(),
            "on_target": loop.on_target, "on_target_tolerance": loop.on_target_limits[0],
            "on_target_settle": loop.on_target_limits[1],
            "queued": [t.id for t in active if t.state is TrajState.QUEUED],
            "timing": loop.timing(), "clock": d.clock.info(),
            "clients": d.dispatch.recent_clients(time.monotonic()),
            "server": dict(d.stats),
            "recording": d.recorder.status()}


def status(d: Daemon, params: Params, frames: Frames) -> dict[str, Any]:
    return build_status(d)


def get_controller(d: Daemon, params: Params, frames: Frames) -> dict[str, Any]:
    return d.cp.to_dict()


def snapshot(d: Daemon, params: Params, frames: Frames) -> dict[str, Any]:
    secs = min(number(params, "seconds", 1.0), MAX_SNAPSHOT)
    loop = d.loop
    seq = loop.seq
    n = int(min(max(secs, 0.0) * d.rate, loop.capacity - 1, seq))
    head, buf = array_frame(loop.records(seq - n, seq))
    return {"seq": seq - n, "fields": [f for f, _ in RECORD_FIELDS],
            "units": [u for _, u in RECORD_FIELDS], **head, "data": buf}
