"""Recording commands: record_start, record_stop, record_status (piezod.daemon.recorder).

None of them waits for file I/O: record_start reserves the file (an empty NAME.h5.part,
made exclusively) and starts the writer thread; record_stop only moves the recording's end.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from piezod.daemon.commands.common import Frames, Params
from piezod.daemon.recorder import MAX_SECONDS, _stamp, check_name

if TYPE_CHECKING:
    from piezod.daemon.server import Daemon

__all__ = ["record_start", "record_stop", "record_status", "MAX_SECONDS"]


def record_start(d: Daemon, params: Params, frames: Frames) -> dict[str, Any]:
    """Record every row from now: `seconds` (s) of them, or until record_stop (at most
    MAX_SECONDS).  Refused, with nothing made, for a bad name (BAD_PARAMS), without h5py
    (BAD_PARAMS), with a directory that cannot be written (BAD_PARAMS), while another
    recording runs (BUSY)."""
    name = check_name(params["name"]) if "name" in params else None
    seconds = params.get("seconds")
    res = d.recorder.reserve(name, f"piezod-{_stamp()}")
    first = d.loop.seq
    n = max(1, round((MAX_SECONDS if seconds is None else seconds) * d.rate))
    r = d.recorder.begin(res, first, first + n)
    return {"path": str(r.path), "part": str(res.part), "name": res.name,
            "started_seq": first, "started_time": first / d.rate, "seconds": seconds,
            "stop_seq": r.stop_seq}


def record_stop(d: Daemon, params: Params, frames: Frames) -> dict[str, Any]:
    """End the recording at the row now; BUSY when none runs.  The reply comes at once: the
    writer still writes what is queued and renames NAME.h5.part to NAME.h5
    (record_status.last says `closed` then)."""
    r = d.recorder.stop()
    return {"path": str(r.path), "rows": r.stop_seq - r.first_seq - r.gap_rows,
            "gap_rows": r.gap_rows, "seconds": (r.stop_seq - r.first_seq) / d.rate,
            "started_seq": r.first_seq, "stop_seq": r.stop_seq,
            "state": "closing"}


def record_status(d: Daemon, params: Params, frames: Frames) -> dict[str, Any]:
    return d.recorder.report()
