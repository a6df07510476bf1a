"""`Group`: several daemons (one an axis) started at one instant on the host's clock.

Each daemon's loop runs on its own absolute schedule on CLOCK_MONOTONIC (`hello`'s `clock`:
tick k at tick0_monotonic + k period), so one host instant asked of each with
`start_trajectory at_monotonic` starts each on its tick nearest to it: within half a period
of the instant, so within one period of each other.  Daemons on other hosts: `clock =
"realtime"` (their wall clocks must agree, by NTP or PTP, to what you need).
"""

from __future__ import annotations

import time
from typing import Any, Sequence

import numpy as np

from piezod.client import Client, ClientError
from piezod.errors import PiezodError

__all__ = ["Group", "GroupError"]

MIN_LEAD = 0.05          # s: the least lead a start may be asked with


class GroupError(PiezodError, RuntimeError):
    """The daemons could not be started together; what was started was cancelled."""


class Group:
    """`Group([Client(runtime_dir=a), Client(runtime_dir=b)])`: load a trajectory on each,
    then `start` them at one instant."""

    def __init__(self, clients: Sequence[Client]) -> None:
        if len(clients) < 1:
            raise ClientError("a group needs at least one client")
        self.clients = list(clients)

    def load(self, trajectories: Sequence[str | np.ndarray | dict[str, Any]]) -> list[int]:
        """One trajectory a daemon, in order: a reference name, positions x (m) at that
        daemon's rate, or a map of load_trajectory's keyword arguments.  Every one is
        checked by its daemon before any starts; their ids."""
        if len(trajectories) != len(self.clients):
            raise ClientError(f"{len(trajectories)} trajectories for {len(self.clients)} daemons")
        ids = []
        for c, t in zip(self.clients, trajectories):
            if isinstance(t, str):
                r = c.load_trajectory(t)
            elif isinstance(t, dict):
                r = c.load_trajectory(**t)
            else:
                r = c.load_trajectory(x=np.asarray(t, dtype=float))
            ids.append(r["id"])
        return ids

    def start(self, ids: Sequence[int], lead: float = 0.3, clock: str = "monotonic",
              approach: bool = False, record: bool = False) -> list[dict[str, Any]]:
        """Start trajectory ids[i] on daemon i at the host instant `lead` s from now (with
        `record`, each daemon records its own to HDF5); the replies (each with
        start_monotonic and start_realtime).  Every start must land
        within one period of the instant asked (the largest of the daemons' periods):
        else those started are cancelled and GroupError says which daemon was late (a
        longer `lead` helps)."""
        if clock not in ("monotonic", "realtime"):
            raise ClientError(f"clock must be 'monotonic' or 'realtime', not {clock!r}")
        if not (lead >= MIN_LEAD and np.isfinite(lead)):
            raise ClientError(f"lead must be at least {MIN_LEAD} s, got {lead!r}")
        if len(ids) != len(self.clients):
            raise ClientError(f"{len(ids)} ids for {len(self.clients)} daemons")
        period = max(c.hello()["clock"]["period"] for c in self.clients)      # s
        now = time.monotonic() if clock == "monotonic" else time.time()
        at, key = now + lead, f"at_{clock}"
        replies: list[dict[str, Any]] = []
        try:
            for c, tid in zip(self.clients, ids):
                p = {"id": tid, key: at, "approach": approach}
                if record:
                    p["record"] = True
                replies.append(c.call("start_trajectory", p))
            late = [(i, r[f"start_{clock}"] - at) for i, r in enumerate(replies)
                    if abs(r[f"start_{clock}"] - at) > period]
            if late:
                i, off = late[0]
                raise GroupError(f"daemon {i} ({self.clients[i].endpoint}) starts "
                                 f"{off * 1e3:.3f} ms from the instant asked, more than a "
                                 f"period ({period * 1e3:g} ms): lead {lead:g} s was too short")
        except BaseException:
            for c, r in zip(self.clients, replies):
                try:
                    c.call("cancel_trajectory", {"id": r["id"]})
                except PiezodError:
                    pass
            raise
        return replies

    def wait(self, ids: Sequence[int], timeout: float = 60.0) -> list[dict[str, Any]]:
        """Until each trajectory is done or cancelled: their trajectory_status."""
        return [c.wait_trajectory(tid, timeout) for c, tid in zip(self.clients, ids)]
