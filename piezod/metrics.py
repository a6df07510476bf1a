"""Tracking metrics of a run: all errors in metres, IAE in metre-seconds."""

from __future__ import annotations

import numpy as np

__all__ = ["metrics"]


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
