"""Controller gains: set_controller, and the loop's verdict on each retune.

The loop applies new gains at its next tick, and the C controller may refuse them
(`RtLoop.params_refused`); then the previous gains stay in force.  The daemon learns the
verdict in its serve loop (`check_retune`): a refusal puts the previous gains back as
`Daemon.cp` and is reported in status as `controller_refused`.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from piezod import core
from piezod.daemon.commands.common import Frames, Params
from piezod.gains import default_gains
from piezod.params import CONTROLLER_KINDS, ControllerParams, ParamError
from piezod.protocol import Code, ProtocolError

if TYPE_CHECKING:
    from piezod.daemon.server import Daemon

__all__ = ["set_controller", "Retune", "apply_gains", "check_retune"]

log = logging.getLogger("piezod")


@dataclass(frozen=True)
class Retune:
    """Gains handed to the loop whose verdict is not known yet."""

    old: ControllerParams
    new: ControllerParams


def apply_gains(d: Daemon, new: ControllerParams, struct: Any = None) -> None:
    """Hand `new` (its `pz_ctrl_params` if already built) to the loop; BUSY while the
    previous change is not applied yet."""
    check_retune(d)
    struct = d.ctrl.params_struct(new) if struct is None else struct
    if not d.loop.set_params(struct):
        raise ProtocolError(Code.BUSY, "the previous controller change is not applied yet")
    d.retune = Retune(d.cp, new)
    d.cp = new


def check_retune(d: Daemon) -> None:
    """Once the loop has applied the last gains: keep them, or, refused, go back to the old."""
    r = d.retune
    if r is None or d.loop.params_pending:
        return
    d.retune = None
    if not d.loop.params_refused:
        d.controller_refused = None
        return
    d.cp = r.old
    d.controller_refused = (f"the controller refused the {r.new.kind} gains; the previous "
                            f"{r.old.kind} gains stay in force")
    log.warning(d.controller_refused)
    if d.excite is not None and d.excite.restore is r.old:   # the excitation's open loop
        d.loop.hold()
        d.registry.abort()
        d.excite = None


def _gains(d: Daemon, params: Params) -> ControllerParams:
    """The gains asked for: the present ones (or a new kind's defaults) with params over them."""
    cp = d.cp
    extra = sorted(set(params) - set(cp.to_dict()))
    if extra:
        raise ProtocolError(Code.BAD_PARAMS, f"unknown parameter {extra[0]!r}")
    kw = {}
    for k, v in params.items():
        want = type(getattr(cp, k))
        if want is float and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if not isinstance(v, want) or (want is float and not np.isfinite(v)):
            raise ProtocolError(Code.BAD_PARAMS, f"{k} must be {want.__name__}")
        kw[k] = v
    kind = kw.get("kind", cp.kind)
    if kind not in CONTROLLER_KINDS:
        raise ProtocolError(Code.BAD_PARAMS, f"kind must be one of {', '.join(CONTROLLER_KINDS)} "
                                             f"(got {kind!r})")
    # a new kind starts from its defaults (the link's on apt), but the output limits stay
    # the present ones (the built-in 150 V, 10 kV/s would widen a configuration's), and so
    # do the loop's delays and the predictor: they are the link's, not the kind's
    base = cp if kind == cp.kind else dataclasses.replace(
        default_gains(kind, link=d.cfg.backend == "apt"), u_min=cp.u_min, u_max=cp.u_max,
        slew=cp.slew, sensor_delay=cp.sensor_delay, actuator_delay=cp.actuator_delay,
        predictor=cp.predictor)
    new = dataclasses.replace(base, **kw)
    wide = d.cfg.loop.envelope.widened(new.u_min, new.u_max, new.slew)
    if wide:
        raise ProtocolError(Code.LIMIT, f"{wide}: a client may tighten the configured limits, "
                                        f"never widen them")
    return new


def set_controller(d: Daemon, params: Params, frames: Frames) -> dict[str, Any]:
    """New gains, applied bumplessly at the next tick; only while no trajectory is active."""
    from piezod.daemon.commands.excite import restore_after_excite

    d.refresh()
    restore_after_excite(d)
    busy = d.registry.active()
    if busy:
        raise ProtocolError(Code.BUSY, f"trajectory {busy[0].id} is {busy[0].state.value}: "
                                       f"change the controller while holding")
    new = _gains(d, params)
    try:
        struct = d.ctrl.params_struct(new)
    except (ParamError, core.CoreError) as exc:
        raise ProtocolError(Code.BAD_PARAMS, str(exc)) from None
    apply_gains(d, new, struct)
    return new.to_dict()
