"""How much a delayed loop's gains can take, by simulation: the paper's sine on plants that
differ from the controller's model, and the delay and gain margins.

A run is *stable* when the command's per-tick RMS increment stays under CHATTER_LIMIT and the
daemon's oscillation guard would not fault it: a limit cycle of the delayed loop drives the
increment to 3-20 V a tick at 1 kHz, a loop that holds keeps it near 0.1-0.4 V (2 nm of sensor
noise through the law); at 10 kHz the same limit cycle moves the command less in a tick, and
the guard (output and error swinging together) is what sees it.  Margins are found on a grid: the delay margin is the
extra unmodelled sensor delay (ticks, beyond what the controller is told) at which the loop
first is not stable, the gain margin the factor on the plant's displacement per volt (curve and
Bouc-Wen d, or a Prandtl-Ishlinskii plant's weights) at which it first is not.  Every figure is
the true error: the stage against the reference at the same instant.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from piezod import core
from piezod.loop_config import LoopConfig
from piezod.params import MAX_DELAY_TICKS, ControllerParams, ModelParams, PlantOptions, Preset
from piezod.offline.simulate import SimResult, simulate

__all__ = ["CHATTER_LIMIT", "PERTURBATIONS", "perturbed", "guard_trip", "robustness",
           "format_robustness"]

CHATTER_LIMIT = 1.0           # V per tick, RMS: above it the loop is limit-cycling
# extra sensor delay, ticks: tenths to 8, then whole ticks to what the core models
DELAY_GRID = np.round(np.concatenate([np.arange(0.0, 8.0, 0.1), np.arange(8.0, 60.5, 1.0)]), 10)
GAIN_GRID = np.round(np.arange(1.0, 4.01, 0.05), 10)     # factor on the plant's gain

# the plants the issue names, against the controller's model: (label, field, factor)
PERTURBATIONS = (("nominal", None, 1.0), ("k x 2", "k", 2.0), ("k x 0.5", "k", 0.5),
                 ("b x 0.7", "b", 0.7), ("gain x 1.3", "gain", 1.3))


def perturbed(plant: ModelParams, what: str | None, factor: float) -> ModelParams:
    """The plant with m, b or k times factor, or ("gain") its displacement per volt."""
    if what is None:
        return plant
    if what == "gain":
        c = plant.curve
        curve = dataclasses.replace(c, p1=c.p1 * factor, p2=c.p2 * factor, p3=c.p3 * factor,
                                    p4=c.p4 * factor)
        # Bouc-Wen's d, or a Prandtl-Ishlinskii plant's weights and offset
        return dataclasses.replace(plant, curve=curve, hysteresis=plant.hysteresis.scaled(factor))
    return dataclasses.replace(plant, **{what: getattr(plant, what) * factor})


def _sim(preset: Preset, plant: ModelParams, cp: ControllerParams, rate: float,
         opts: PlantOptions, noise: float, reference: str = "sine") -> SimResult:
    # cp carries the delays the controller is told; the rest of opts' is unmodelled
    return simulate(dataclasses.replace(preset, plant=plant), cp, reference, rate, noise=noise,
                    options=opts, tell_delay=False)


def guard_trip(r: SimResult, loop: LoopConfig | None = None) -> float | None:
    """When (s) the daemon's oscillation guard, at the loop's default limits, would fault
    this run (the loop's own C code over its output, error and setpoint), or None."""
    lc = loop or LoopConfig()
    tr, cp = r.trace, r.controller
    i = core.oscillation_trip(tr.u, tr.e, tr.x_d, r.rate, lc.osc_u_rms, lc.osc_e_rms,
                              lc.osc_time, lc.osc_swings, cp.u_min, cp.u_max)
    return None if i is None else i / r.rate


def _stable(r: SimResult, trip: float | None | bool = False) -> bool:
    """The run holds: its command's per-tick RMS step is under CHATTER_LIMIT and the guard
    would not fault it (`trip`: guard_trip(r) when known)."""
    if trip is False:
        trip = guard_trip(r)
    return r.metrics["du_rms"] < CHATTER_LIMIT and trip is None


def _first(grid: np.ndarray, unstable) -> float | None:
    """The first grid value that is not stable (None: stable over the whole grid)."""
    return next((float(g) for g in grid if unstable(g)), None)


def robustness(preset: Preset, cp: ControllerParams, rate: float, sensor_delay: float,
               actuator_delay: float, noise: float = 2e-9) -> dict[str, Any]:
    """The table and margins of gains `cp` at `rate` (Hz) with the link's sensor and
    actuator delays (ticks), told to the controller.  Rows: label, true_iae (m s),
    true_max_abs (m), du_rms (V), stable, guard_trip (s or None); margins: delay_margin
    (ticks), gain_margin (1), None when the nominal plant is already unstable (rows[0])
    or when stable over the whole grid (delay_grid_max, gain_grid_max)."""
    cp = cp.with_(sensor_delay=sensor_delay / rate, actuator_delay=actuator_delay / rate)
    opts = PlantOptions(sensor_delay=sensor_delay, actuator_delay=actuator_delay)
    rows = []
    for label, what, factor in PERTURBATIONS:
        r = _sim(preset, perturbed(preset.plant, what, factor), cp, rate, opts, noise)
        m = r.metrics
        g = guard_trip(r)
        rows.append({"plant": label, "true_iae": m["true_iae"], "true_max_abs": m["true_max_abs"],
                     "du_rms": m["du_rms"], "stable": _stable(r, g), "guard_trip": g})

    def late(extra: float) -> bool:
        o = dataclasses.replace(opts, sensor_delay=sensor_delay + extra)
        return not _stable(_sim(preset, preset.plant, cp, rate, o, noise))

    def strong(g: float) -> bool:
        pl = perturbed(preset.plant, "gain", g)
        return not _stable(_sim(preset, pl, cp, rate, opts, noise))

    room = MAX_DELAY_TICKS - sensor_delay - actuator_delay      # what the plant can model
    grid = DELAY_GRID[DELAY_GRID <= room]
    dm, gm = _first(grid, late), _first(GAIN_GRID, strong)
    if not rows[0]["stable"]:
        dm = gm = None                   # no margin to speak of: it is unstable as it is
    return {"rate": rate, "sensor_delay": sensor_delay, "actuator_delay": actuator_delay,
            "noise": noise, "controller": cp.to_dict(), "rows": rows,
            "delay_margin": dm, "gain_margin": gm,
            "delay_grid_max": float(grid[-1]), "gain_grid_max": float(GAIN_GRID[-1])}


def format_robustness(r: dict[str, Any]) -> str:
    c = r["controller"]
    out = [f"{c['kind']} (lambda1 {c['lambda1']:g} 1/s, lambda2 {c['lambda2']:g} 1/s^2, eta "
           f"{c['eta']:g} V, filter {c['filter_hz']:g} Hz, predictor "
           f"{'on' if c['predictor'] else 'off'}) at {r['rate']:g} Hz, delays sensor "
           f"{r['sensor_delay']:.3g} + actuator {r['actuator_delay']:.3g} ticks, noise "
           f"{r['noise']:g} m RMS; the paper's sine, true error",
           f"{'plant':12s} {'IAE (m s)':>11s} {'max |e| (nm)':>13s} {'du RMS (V)':>11s}  stable"
           f"  guard"]
    for row in r["rows"]:
        g = row["guard_trip"]
        out.append(f"{row['plant']:12s} {row['true_iae']:11.3e} {row['true_max_abs'] * 1e9:13.1f} "
                   f"{row['du_rms']:11.3f}  {'yes' if row['stable'] else 'NO ':6s}"
                   + ("  -" if g is None else f"  trips at {g:.2f} s"))
    dm = r["delay_margin"]
    gm = r["gain_margin"]
    if not r["rows"][0]["stable"]:
        out.append("no margins: the loop is not stable on the nominal plant")
    else:
        out.append("delay margin: " + (f"+{dm:g} ticks ({dm / r['rate'] * 1e3:.2f} ms) of "
                                       f"unmodelled sensor delay" if dm is not None else
                                       f"more than +{r['delay_grid_max']:g} ticks "
                                       f"({r['delay_grid_max'] / r['rate'] * 1e3:.2f} ms)"))
        out.append("gain margin:  " + (f"x {gm:g} on the plant's displacement per volt"
                                       if gm is not None else
                                       f"more than x {r['gain_grid_max']:g}"))
    out.append(f"(stable: the command's RMS step per tick under {CHATTER_LIMIT:g} V and no guard "
               f"trip; guard: when the daemon's oscillation guard would fault the run, '-' never)")
    return "\n".join(out)
