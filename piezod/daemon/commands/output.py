"""The output: enable_output, disable_output, clear_fault, zero_sensor.

The state changes are requests the loop takes at its next tick.  The replies do not wait
for that: they carry the state asked for (`requested`), the state now (`state`) and whether
it is already reached (`reached`).  A command that depends on the loop's state and comes
after one of these runs only once the loop has taken it (piezod.daemon.dispatch), so
`enable_output` then `move_to` works; a client that wants the outcome polls status
(`state`, and `enable_refused` when the controller refused to enable).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from piezod.daemon.commands.common import Frames, Params
from piezod.hw.apt.devices import AptDeviceError
from piezod.protocol import Code, ProtocolError

if TYPE_CHECKING:
    from piezod.daemon.server import Daemon

__all__ = ["enable_output", "disable_output", "clear_fault", "zero_sensor"]


def _reply(d: Daemon, requested: str | None) -> dict[str, Any]:
    st = d.loop.state
    return {"requested": requested, "state": st, "reached": requested in (None, st)}


def enable_output(d: Daemon, params: Params, frames: Frames) -> dict[str, Any]:
    """Close the loop at rest where the actuator is (bumpless)."""
    loop = d.loop
    if loop.state == "fault":
        raise ProtocolError(Code.FAULT, f"the loop is in fault ({loop.fault}): clear_fault first")
    if loop.state != "running":
        loop.enable()
    return _reply(d, "running")


def disable_output(d: Daemon, params: Params, frames: Frames) -> dict[str, Any]:
    """Hold the setpoint, then ramp the output to the safe voltage."""
    d.loop.disable()
    d.registry.abort()
    return _reply(d, "idle")


def clear_fault(d: Daemon, params: Params, frames: Frames) -> dict[str, Any]:
    """Fault -> idle (the output stays disabled); outside a fault nothing is asked for."""
    if d.loop.state != "fault":
        return _reply(d, None)
    d.loop.clear_fault()
    return _reply(d, "idle")


def zero_sensor(d: Daemon, params: Params, frames: Frames) -> dict[str, Any]:
    """The sensor (KSG101) zeroes its reading at the present position; output disabled."""
    if not d.backend.has_zero:
        raise ProtocolError(Code.BAD_PARAMS, f"the {d.backend.name} backend has no sensor to zero")
    if d.loop.state == "running":
        raise ProtocolError(Code.BUSY, "disable the output before zeroing the sensor")
    try:
        d.backend.request_zero()
    except AptDeviceError as exc:                 # the sensor is not connected
        raise ProtocolError(Code.FAULT, str(exc)) from None
    return {"zeroing": True}
