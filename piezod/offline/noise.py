"""Sensor noise into the command at hold, and the lever that trades it (accel_filter_hz).

At a hold the reference is still, so the command's variation is the sensor noise passed
through the law: mostly through x_f'' (the state-variable filter's second derivative,
whose noise gain grows as filter_hz^2.5), times m/k over the curve's slope.  hold_noise
runs the paper's ramp-hold (10 -> 140 V, then 7.5 s at 140 V, where the curve is flattest
and the inverse's gain highest) and measures the last `window` s of the hold; the sine's
IAE beside it is what the lever costs in tracking.  `pytest -s tests/test_hysteresis_noise.py`
prints the table docs/controller.md quotes."""

from __future__ import annotations

from typing import Any

import numpy as np

from piezod.gains import default_gains
from piezod.offline.simulate import simulate

__all__ = ["hold_noise", "noise_table", "format_noise_table"]


def hold_noise(noise: float, rate: float, accel_filter_hz: float = 0.0, kind: str = "smcpe-pid",
               plant: str = "pk4fyc2", window: float = 5.0, seed: int = 0) -> dict[str, float]:
    """du_rms (V, tick to tick) and u_rms (V, about its mean) over the last `window` s of
    the ramp-hold's hold; sine_iae (m s) and sine_du_rms (V) of the paper's sine, same gains."""
    cp = default_gains(kind).with_(accel_filter_hz=accel_filter_hz)
    r = simulate(plant, cp, "ramp-hold", rate, noise=noise, seed=seed)
    u = r.trace.u[-int(round(window * rate)):]
    du = np.diff(u)
    s = simulate(plant, cp, "sine", rate, noise=noise, seed=seed)
    return {"du_rms": float(np.sqrt(np.mean(du * du))), "u_rms": float(np.std(u)),
            "sine_iae": s.metrics["iae"], "sine_du_rms": s.metrics["du_rms"]}


def noise_table(noises=(2e-9, 5e-9, 20e-9), rates=(1000.0, 10000.0),
                accels=(0.0, 25.0, 15.0, 10.0), **kw: Any) -> list[dict[str, float]]:
    rows = []
    for rate in rates:
        for noise in noises:
            for a in accels:
                rows.append({"rate": rate, "noise": noise, "accel_filter_hz": a,
                             **hold_noise(noise, rate, a, **kw)})
    return rows


def format_noise_table(rows: list[dict[str, float]], filter_hz: float = 50.0) -> str:
    lines = ["| rate | noise (nm RMS) | accel_filter_hz | hold du RMS (V) | hold u RMS (V) "
             "| sine IAE (m s) | sine du RMS (V) |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        a = f"{r['accel_filter_hz']:g} Hz" if r["accel_filter_hz"] else f"0 (= {filter_hz:g} Hz)"
        lines.append(f"| {r['rate'] / 1000:g} kHz | {r['noise'] * 1e9:g} | {a} | {r['du_rms']:.3f} "
                     f"| {r['u_rms']:.3f} | {r['sine_iae']:.3e} | {r['sine_du_rms']:.3f} |")
    return "\n".join(lines)
