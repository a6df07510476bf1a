"""The daemon itself: shutdown, and the test suite's fault injection (debug_stall)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from piezod.daemon.commands.common import Frames, Params, number
from piezod.protocol import Code, ProtocolError

if TYPE_CHECKING:
    from piezod.daemon.server import Daemon

__all__ = ["shutdown", "debug_stall"]

MAX_STALL = 30.0         # s


def shutdown(d: Daemon, params: Params, frames: Frames) -> dict[str, Any]:
    """Stop serving: the serve loop ramps the output to the safe voltage and exits 0."""
    d.stopping = True
    return {"shutting_down": True}


def debug_stall(d: Daemon, params: Params, frames: Frames) -> dict[str, Any]:
    """Test hook (PIEZOD_TEST_HOOKS=1 only): the loop's next tick sleeps `seconds` (s)."""
    secs = number(params, "seconds")
    if not 0 < secs <= MAX_STALL:
        raise ProtocolError(Code.BAD_PARAMS, f"seconds must be in (0, {MAX_STALL:g}]")
    d.loop.stall(secs)
    return {"stalling": secs}
