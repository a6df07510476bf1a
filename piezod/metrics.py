"""Tracking metrics of a run: all errors in metres, IAE in metre-seconds."""

from __future__ import annotations

import numpy as np

__all__ = ["metrics", "step_metrics", "recovery_metrics", "SETTLE_BAND", "RECOVERY_BAND"]

SETTLE_BAND = 0.02        # settled: within 2 % of the step of its final value
RECOVERY_BAND = 20e-9     # m: recovered from saturation: |error| below it
RECOVERY_WINDOW = 0.5     # s after the reference's return that recovery is judged over


def metrics(t: np.ndarray, e: np.ndarray, u: np.ndarray, rate: float,
            settle: float = 0.5) -> dict[str, float]:
    """IAE (m s), RMS error (m), max |e| after `settle` s (m), peak-to-peak error (m),
    RMS of the per-tick control increment (V, the chattering figure), duration (s)."""
    dt = 1.0 / rate
    after = t >= t[0] + settle
    ea = e[after] if after.any() else e
    du = np.diff(u)
    return {
        "iae": float(np.sum(np.abs(e)) * dt),
        "rms": float(np.sqrt(np.mean(e * e))),
        "max_abs": float(np.max(np.abs(ea))),
        "p2p": float(np.ptp(ea)),
        "du_rms": float(np.sqrt(np.mean(du * du))) if len(du) else 0.0,
        "u_min": float(np.min(u)),
        "u_max": float(np.max(u)),
        "duration": float(len(e) * dt),
        "settle": float(settle),
    }


def step_metrics(t: np.ndarray, x: np.ndarray, edges: list[tuple[float, float, float]],
                 band: float = SETTLE_BAND) -> dict[str, object]:
    """The response x (m) at times t (s) to steps `edges` ((instant s, from m, to m), in
    order; each step's window ends at the next): per step, t90 (s from the step to 90 % of
    it), overshoot (the fraction of the step beyond its end) and settle (s from the step
    until x stays within `band` of the step of its end to the window's end); None where a
    step never gets there.  Then the worst of each over the steps."""
    out = []
    for i, (t0, lo, hi) in enumerate(edges):
        t1 = edges[i + 1][0] if i + 1 < len(edges) else np.inf
        w = (t >= t0) & (t < t1)
        tt, y = t[w] - t0, (x[w] - lo) / (hi - lo)
        up = np.nonzero(y >= 0.9)[0]
        off = np.nonzero(np.abs(y - 1.0) > band)[0]
        settled = len(off) == 0 or off[-1] + 1 < len(y)
        out.append({"t90": float(tt[up[0]]) if len(up) else None,
                    "overshoot": float(max(0.0, y.max() - 1.0)) if len(y) else 0.0,
                    "settle": (float(tt[off[-1] + 1]) if len(off) else 0.0) if settled else None,
                    "height": float(hi - lo)})

    def worst(key: str) -> float | None:
        vals = [s[key] for s in out]
        return None if any(v is None for v in vals) else max(vals)   # type: ignore[type-var]
    return {"steps": out, "step_t90": worst("t90"), "step_overshoot": worst("overshoot"),
            "step_settle": worst("settle")}


def recovery_metrics(t: np.ndarray, x: np.ndarray, xd: np.ndarray, u: np.ndarray,
                     u_min: float, u_max: float, band: float = RECOVERY_BAND,
                     window: float = RECOVERY_WINDOW) -> dict[str, object] | None:
    """How the true position x (m) comes back to a reference xd (m) that left the stage's
    reach: reach is [the lowest x held with the output u (V) at u_min, the highest with it at
    u_max]; each return of xd into it starts a window (`window` s, or to its next exit or
    the end if sooner), with
    its peak |x - xd| (m) and the time from the return until |x - xd| stays below `band`
    (s, None if never in the window).  None if the reference never left the reach."""
    at_hi, at_lo = u >= u_max, u <= u_min
    hi = x[at_hi].max() if at_hi.any() else np.inf
    lo = x[at_lo].min() if at_lo.any() else -np.inf
    out = (xd > hi) | (xd < lo)
    back = np.nonzero(out[:-1] & ~out[1:])[0] + 1
    if not len(back):
        return None
    e = np.abs(x - xd)
    dt = t[1] - t[0]
    res = []
    for k in back:
        nxt = np.nonzero(out[k:])[0]
        n = min(int(round(window / dt)), nxt[0] if len(nxt) else len(e) - k)
        w = e[k:k + n]
        over = np.nonzero(w >= band)[0]
        settled = len(over) == 0 or over[-1] + 1 < len(w)
        res.append({"t": float(t[k]), "side": "high" if xd[k - 1] > hi else "low",
                    "peak": float(w.max()),
                    "recover": (float((over[-1] + 1) * dt) if len(over) else 0.0)
                    if settled else None})
    worst = [r["recover"] for r in res]
    return {"returns": res, "recovery_peak": max(r["peak"] for r in res),
            "recovery_time": None if None in worst else max(worst)}   # type: ignore[type-var]
