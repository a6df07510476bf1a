"""`piezod excite` through a running daemon: the paper's identification signals applied in
open loop, and the applied voltage and measured position recorded at the loop rate."""

from __future__ import annotations

from typing import Callable

from piezod.client import Client, DaemonTimeout
from piezod.errors import PiezodError
from piezod.offline.identify import Record

__all__ = ["ExciteError", "excite_daemon"]


class ExciteError(PiezodError):
    """The excitation did not run to its end (cancelled, or the loop faulted)."""


def excite_daemon(c: Client, signal: str, settle: float = 1.0,
                  progress: Callable[[str], None] | None = None) -> Record:
    """Run `signal` on the daemon `c` talks to; Ctrl-C disables the output (it ramps down)."""
    say = progress or (lambda s: None)
    hello = c.hello()
    if c.status()["state"] != "running":
        c.enable()
    sub = c.subscribe(timeout=max(2.0, c.timeout))
    try:
        info = c.call("excite", {"signal": signal, "settle": settle})
        data, f, state, gaps = c.collect(sub, info["id"], info["samples"], info["duration"],
                                         30.0, say, signal)
    except KeyboardInterrupt:
        c.disable()                       # ramps the output to the safe voltage
        say("interrupted: output disabled, ramping down")
        raise
    finally:
        sub.close()
    if state != "done" or len(data) < info["samples"]:
        st = c.status()
        why = f" (the loop is in fault: {st['fault']})" if st.get("fault") else ""
        raise ExciteError(f"the excitation was {state} after {len(data)} of {info['samples']} "
                          f"samples{why}: no record written")
    if gaps:
        raise DaemonTimeout(f"telemetry lost {gaps} samples: the record would have a hole "
                            f"(is the machine overloaded?)")
    data = data[info["prefix"]:]
    t = data[:, f.index("t")]
    return Record(t - t[0], data[:, f.index("u")].copy(), data[:, f.index("x")].copy(),
                  {"signal": signal, "rate_hz": float(hello["rate_hz"]), "source": "daemon",
                   "backend": hello["backend"], "plant": hello.get("plant"),
                   "daemon": {k: hello[k] for k in ("version", "protocol", "limits", "units")
                              if k in hello},
                   "controller_during_run": "open loop, no hysteresis compensation"})
