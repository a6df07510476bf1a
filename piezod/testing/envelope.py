"""Random command sequences against a running daemon, and the envelope checked from its
telemetry: for the property tests (tests/test_envelope_property.py) on any backend.

`Recorder` subscribes to the daemon's telemetry in a thread and keeps every block;
`play(client, actions, rng)` sends the actions (any order, any state, errors allowed);
`violations(blocks, rate, v_max, slew, u_min, u_max)` lists every pair of consecutive ticks
at which the setpoint moved faster than v_max while running, or the output faster than the
slew limit or outside its range.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable

import numpy as np

from piezod.client import Client, DaemonError, DaemonTimeout, TelemetryBlock

__all__ = ["ACTIONS", "Recorder", "play", "violations"]

RUNNING = 1                         # the state code in the flags column (records)
STATE_SHIFT, STATE_MASK = 8, 15


class Recorder:
    """Every telemetry block the daemon publishes, from a thread of its own."""

    def __init__(self, c: Client) -> None:
        self.blocks: list[TelemetryBlock] = []
        self._stop = threading.Event()
        self._sub = c.subscribe(timeout=None)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        for b in self._sub:
            self.blocks.append(b)
            if self._stop.is_set():
                return

    def stop(self) -> list[TelemetryBlock]:
        self._stop.set()
        self._thread.join(10.0)
        return self.blocks


def _smooth_upload(rng: np.random.Generator, rate: float) -> np.ndarray:
    """0.2-1 s of a slow sine (m) inside the default limits, at the loop rate."""
    n = int(rng.uniform(0.2, 1.0) * rate)
    t = np.arange(n) / rate
    return rng.uniform(12e-6, 25e-6) + rng.uniform(0.1e-6, 2e-6) * np.sin(2 * np.pi * 1.0 * t)


def _call(c: Client, cmd: str, params: dict[str, Any] | None = None) -> Any:
    try:
        return c.call(cmd, params)
    except DaemonError:
        return None                     # refused in this state: part of the property


def _start(c: Client, rng: np.random.Generator, rate: float, ids: list[int]) -> None:
    """An upload (now and then a refused one), then one of the uploads started: often an
    older one than the last (trajectories play in the order they are started, not by id),
    now or at a daemon time a little ahead."""
    if rng.random() < 0.1:
        _call(c, "load_trajectory", {"x": None})
    else:
        ids.append(c.load_trajectory(x=_smooth_upload(rng, rate))["id"])
    if ids:
        at = {"at": float(rng.uniform(0.05, 0.5)) + c.status()["time"]} \
            if rng.random() < 0.3 else {}
        _call(c, "start_trajectory", {"id": int(rng.choice(ids)), "approach": True, **at})


ACTIONS: dict[str, Callable[..., None]] = {
    "enable": lambda c, rng, rate, ids: _call(c, "enable_output"),
    "disable": lambda c, rng, rate, ids: _call(c, "disable_output"),
    "move": lambda c, rng, rate, ids: _call(c, "move_to", {"x": float(rng.uniform(5e-6, 30e-6))}),
    "stop": lambda c, rng, rate, ids: _call(c, "stop"),
    "abort": lambda c, rng, rate, ids: _call(c, "abort"),
    "start": _start,
    "cancel": lambda c, rng, rate, ids: ids and _call(c, "cancel_trajectory", {"id": ids[-1]}),
    "fault": lambda c, rng, rate, ids: _call(c, "debug_stall", {"seconds": 0.3}),
    "clear": lambda c, rng, rate, ids: _call(c, "clear_fault"),
    "kind": lambda c, rng, rate, ids: _call(c, "set_controller", {
        "kind": str(rng.choice(["pi", "smcpe", "smcpe-pid"]))}),
}


def play(c: Client, actions: list[str], rng: np.random.Generator, rate: float,
         extra: dict[str, Callable[..., None]] | None = None) -> None:
    """Each action, then 20-300 ms of the loop running on it."""
    table = {**ACTIONS, **(extra or {})}
    ids: list[int] = []
    for a in actions:
        try:
            table[a](c, rng, rate, ids)
        except DaemonTimeout:
            raise
        time.sleep(float(rng.uniform(0.02, 0.3)))


def violations(blocks: list[TelemetryBlock], rate: float, v_max: float, slew: float,
               u_min: float, u_max: float, readback: bool = False) -> list[str]:
    """Where consecutive ticks break the envelope (rows across a telemetry gap are not
    compared).  The setpoint is compared only between two running ticks: outside closed
    loop it is not used, and enabling sets it to the measured position (bumpless).  With
    `readback` (a backend that reports the voltage its device is at, which the loop takes
    outside closed loop), so is the output: a device found at another voltage is news to
    the loop, not a step of the device, whose own log is where its steps are seen."""
    out: list[str] = []
    prev: np.ndarray | None = None
    for b in blocks:
        f = {n: i for i, n in enumerate(b.fields)}
        rows = b.data if prev is None or b.gap else np.vstack([prev[-1:], b.data])
        t, xd, u = rows[:, f["t"]], rows[:, f["x_d"]], rows[:, f["u"]]
        state = (rows[:, f["flags"]].astype(np.int64) >> STATE_SHIFT) & STATE_MASK
        run2 = (state[1:] == RUNNING) & (state[:-1] == RUNNING)
        dx = np.abs(np.diff(xd)) * rate
        du = np.abs(np.diff(u)) * rate
        for i in np.flatnonzero(run2 & (dx > v_max * (1 + 1e-9))):
            out.append(f"t={t[i + 1]:.4f} s: the setpoint moved at {dx[i]:.3g} m/s "
                       f"({xd[i] * 1e6:.4f} -> {xd[i + 1] * 1e6:.4f} um)")
        checked = run2 if readback else np.ones_like(run2)
        for i in np.flatnonzero(checked & (du > slew * (1 + 1e-9) + 1e-9 * rate)):
            out.append(f"t={t[i + 1]:.4f} s: the output moved at {du[i]:.3g} V/s "
                       f"({u[i]:.4f} -> {u[i + 1]:.4f} V)")
        for i in np.flatnonzero((u < u_min - 1e-9) | (u > u_max + 1e-9)):
            out.append(f"t={t[i]:.4f} s: the output {u[i]:.4f} V is outside "
                       f"{u_min:g}-{u_max:g} V")
        prev = b.data
    return out
