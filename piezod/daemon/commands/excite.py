"""excite: an open-loop identification signal (the paper's 2.2.3) in volts.

The controller switches to open loop without hysteresis compensation, whose law inverts the
model curve exactly, and is given positions curve(u).  The serve loop restores the gains
once the run has ended (`restore_after_excite`); reading status does not.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from piezod import core, references
from piezod.daemon.commands.common import (Frames, Params, Start, need_running, number,
                                           queue, setpoint_at, start_tick)
from piezod.daemon.commands.controller import apply_gains
from piezod.daemon.registry import FINISHED, Trajectory
from piezod.params import OPEN_OFFSET_RATE, ControllerParams
from piezod.protocol import Code, ProtocolError

if TYPE_CHECKING:
    from piezod.daemon.server import Daemon

__all__ = ["excite", "ExciteRun", "restore_after_excite", "SIGNALS"]

# the paper's identification ("id-...", named without the prefix) and verification signals,
SIGNALS = references.ID_SIGNALS
APPROACH_RATE = 50.0     # V/s from the held voltage to the signal's first
OFFSET_MARGIN = 1.0      # V: the loop's drift between the request and the switch, at most
MAX_SETTLE = 10.0        # s


@dataclass(frozen=True)
class ExciteRun:
    """An excitation that plays, and the gains to restore after it."""

    trajectory: Trajectory
    restore: ControllerParams


def restore_after_excite(d: Daemon) -> None:
    """The gains from before the excitation back, once it is done or cancelled (retried on
    the next call while the loop has not applied a previous change)."""
    run = d.excite
    if run is None or run.trajectory.state not in FINISHED:
        return
    try:
        apply_gains(d, run.restore)
    except ProtocolError:
        return
    d.excite = None


def _volts(d: Daemon, sig: str, settle: float, start: Start) -> tuple[np.ndarray, int]:
    """The voltages a tick (V) from `start`: a ramp from the held voltage, `settle` s
    there, the signal; and the length of that prefix.

    The open kind starts from the voltage applied and takes its offset to the model inverse
    of the held setpoint to 0 at OPEN_OFFSET_RATE: the rest is at least as long as that
    takes (from the offset now, plus a margin for the loop's drift until the switch), so
    the signal is applied exactly."""
    cp = d.cp
    ref = references.make(SIGNALS[sig])
    n = ref.samples(d.rate)
    # the longest prefix: a ramp over the whole voltage range, then `settle` or the offset's
    # way to 0 from the whole range (closed form)
    span = cp.u_max - cp.u_min
    rest = max(int(settle * d.rate), int((span + OFFSET_MARGIN) / OPEN_OFFSET_RATE * d.rate) + 1)
    most = n + int(span / APPROACH_RATE * d.rate) + 1 + rest
    if most > d.cfg.limits.max_samples:
        raise ProtocolError(Code.LIMIT, f"{sig} with its approach and settle would be up to "
                                        f"{most} samples: over the cap of "
                                        f"{d.cfg.limits.max_samples}")
    u = ref.volts(np.arange(n) / d.rate)[0]
    if u.min() < cp.u_min - 1e-9 or u.max() > cp.u_max + 1e-9:
        raise ProtocolError(Code.LIMIT, f"{sig} spans {u.min():g}-{u.max():g} V, outside the "
                                        f"voltage limits {cp.u_min:g}-{cp.u_max:g} V")
    u = np.clip(u, cp.u_min, cp.u_max)      # the signals' ends round to 1e-17 V
    # from the voltage the open law's feedforward holds (the model inverse of the held
    # setpoint); the offset the open kind starts with goes to 0 meanwhile
    s0 = setpoint_at(d, start)
    u_hold = core.curve_inverse(d.ctrl.model.curve, float(s0[0]), strict=False)
    offset = min(abs(d.loop.voltage - u_hold), span) + OFFSET_MARGIN
    n_ramp = max(1, int(min(abs(u[0] - u_hold), cp.u_max - cp.u_min) / APPROACH_RATE * d.rate))
    n_rest = max(int(settle * d.rate), int(offset / OPEN_OFFSET_RATE * d.rate) + 1 - n_ramp)
    pre = np.concatenate([np.linspace(u_hold, u[0], n_ramp), np.full(n_rest, u[0])])
    return np.concatenate([pre, u]), len(pre)


def _within_envelope(d: Daemon, sig: str, x: np.ndarray) -> None:
    """LIMIT unless the signal's setpoints (m, on the model's curve) keep the position limits
    and the setpoint speed limit, which the loop's envelope would otherwise cut."""
    env = d.cfg.loop.envelope
    lo, hi = float(x.min()), float(x.max())
    if lo < env.x_min or hi > env.x_max:
        need_lo, need_hi = math.floor(lo * 1e8) / 100, math.ceil(hi * 1e8) / 100    # um
        raise ProtocolError(Code.LIMIT, f"{sig} moves the stage over {need_lo:.2f} to "
                                        f"{need_hi:.2f} um (the model's curve of its voltages), "
                                        f"outside the position limits {env.x_min * 1e6:.4g} to "
                                        f"{env.x_max * 1e6:.4g} um: to identify over the whole "
                                        f"voltage range, run the daemon with limits.x_min <= "
                                        f"{need_lo:.2f} um and limits.x_max >= {need_hi:.2f} um "
                                        f"(docs/identification.md)")
    v = float(np.abs(np.diff(x)).max() * d.rate) if len(x) > 1 else 0.0
    if v > env.v_max:
        raise ProtocolError(Code.LIMIT, f"{sig} moves the setpoint at {v:.3g} m/s, over the "
                                        f"limit of {env.v_max:.3g} m/s (limits.v_max)")


def excite(d: Daemon, params: Params, frames: Frames) -> dict[str, Any]:
    """Voltage, slew and position limits hold: the signal's positions on the model's curve
    must keep the position limits (0 V is below the default ones)."""
    need_running(d)
    d.refresh()
    restore_after_excite(d)
    if d.registry.active():
        raise ProtocolError(Code.BUSY, "a trajectory is running: stop it first")
    if d.excite is not None:
        raise ProtocolError(Code.BUSY, "the last excitation's gains are not restored yet")
    sig = params.get("signal")
    if not isinstance(sig, str) or sig not in SIGNALS:
        raise ProtocolError(Code.BAD_PARAMS, f"signal must be one of {', '.join(SIGNALS)}")
    settle = number(params, "settle", 1.0)
    if not 0.0 <= settle <= MAX_SETTLE:
        raise ProtocolError(Code.BAD_PARAMS, f"settle must be 0-{MAX_SETTLE:g} s")
    start = start_tick(d)
    volts, prefix = _volts(d, sig, settle, start)
    x = d.ctrl.model.curve(volts)           # the cubic, evaluated on the whole array
    _within_envelope(d, sig, x)
    zeros = np.zeros_like(x)
    old = d.cp
    # kept first (the registry may refuse it, LIMIT), so the open loop is never left on
    # without the excitation that restores the gains after it
    t = d.registry.new("excite", x, zeros, zeros)
    apply_gains(d, dataclasses.replace(old, kind="open", hysteresis_compensation=False))
    d.excite = ExciteRun(t, old)
    out = queue(d, t, start)    # nothing is active (checked above): nothing to supersede
    out.update(prefix=prefix, signal=sig)
    return out
