"""`piezod excite` through a running daemon: the paper's identification signals applied in
open loop, and the applied voltage and measured position recorded at the loop rate."""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from piezod.client import Client, DaemonTimeout
from piezod.identify import Record

__all__ = ["excite_daemon"]


def excite_daemon(c: Client, signal: str, settle: float = 1.0,
                  progress: Callable[[str], None] | None = None) -> Record:
    """Run `signal` on the daemon `c` talks to; Ctrl-C disables the output (it ramps down)."""
    say = progress or (lambda s: None)
    hello = c.hello()
    if c.status()["state"] != "running":
        c.enable()
    sub = c.subscribe(timeout=max(2.0, c.timeout))
    info = c.call("excite", {"signal": signal, "settle": settle})
    tid, n_pre, total = info["id"], info["prefix"], info["samples"]
    rows, fields = [], None
    got = 0
    next_say = time.monotonic()
    deadline = time.monotonic() + info["duration"] + 30.0
    try:
        for block in sub:
            fields = block.fields
            if block.gap:
                raise DaemonTimeout(f"telemetry lost {block.gap} samples: the record would have "
                                    f"a hole (is the machine overloaded?)")
            mine = block.data[block["traj"] == tid]
            rows.append(mine)
            got += len(mine)
            if time.monotonic() >= next_say:
                say(f"{signal}: {100.0 * got / total:5.1f} % ({got / hello['rate_hz']:.1f} of "
                    f"{total / hello['rate_hz']:.1f} s)")
                next_say = time.monotonic() + 1.0
            if got >= total:
                break
            if time.monotonic() > deadline:
                raise DaemonTimeout(f"excitation {tid} did not finish in time")
    except KeyboardInterrupt:
        c.disable()                       # ramps the output to the safe voltage
        say("interrupted: output disabled, ramping down")
        raise
    finally:
        sub.close()
    data = np.concatenate(rows)[n_pre:]
    f = fields or []
    t = data[:, f.index("t")]
    return Record(t - t[0], data[:, f.index("u")].copy(), data[:, f.index("x")].copy(),
                  {"signal": signal, "rate_hz": float(hello["rate_hz"]), "source": "daemon",
                   "backend": hello["backend"], "plant": hello.get("plant"),
                   "daemon": {k: hello[k] for k in ("version", "protocol", "limits", "units")
                              if k in hello},
                   "controller_during_run": "open loop, no hysteresis compensation"})
