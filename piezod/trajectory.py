"""Setpoint trajectories for the loop: smooth moves and validation of uploaded samples.

A trajectory is three float64 arrays x, x', x'' (m, m/s, m/s^2), one sample per tick.
Moves are quintic polynomials between two states (position, velocity, acceleration), so
x'' is continuous and the jerk bounded; their duration is the shortest that respects the
velocity, acceleration and jerk limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from piezod.errors import PiezodError

__all__ = ["Limits", "TrajectoryError", "quintic", "move_profile", "stop_profile",
           "validate", "derivatives"]


class TrajectoryError(PiezodError, ValueError):
    """A trajectory breaks a limit; the message names the first offending sample."""

    def __init__(self, message: str, index: int | None = None) -> None:
        super().__init__(message)
        self.index = index


@dataclass(frozen=True)
class Limits:
    """What a trajectory may do: position range (m), speed (m/s), acceleration (m/s^2),
    jerk (m/s^3), length (samples); and the gentler speed, acceleration and jerk that the
    daemon's own moves (move_to, stop, approach) are planned with.

    The move defaults suit the PK4FYC2 model: its slow pole (~5 rad/s) bounds how fast the
    stack falls at 0 V, so faster moves downwards saturate the drive (and then overshoot)."""

    x_min: float = 0.5e-6
    x_max: float = 37.5e-6
    v_max: float = 1e-3
    a_max: float = 0.1
    j_max: float = 1e3
    max_samples: int = 2_000_000
    move_v: float = 2e-5
    move_a: float = 1e-4
    move_j: float = 1e-2

    def for_moves(self) -> "Limits":
        return replace(self, v_max=self.move_v, a_max=self.move_a, j_max=self.move_j)


def quintic(s0: tuple[float, float, float], s1: tuple[float, float, float], duration: float,
            rate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Samples at `rate` Hz of the quintic from state s0 to s1 (m, m/s, m/s^2) in
    `duration` s; the last sample is s1."""
    T = duration
    x0, v0, a0 = s0
    x1, v1, a1 = s1
    # coefficients of x(t) = sum c_i t^i with the six boundary conditions
    c0, c1, c2 = x0, v0, a0 / 2
    A = np.array([[T**3, T**4, T**5], [3 * T**2, 4 * T**3, 5 * T**4], [6 * T, 12 * T**2, 20 * T**3]])
    b = np.array([x1 - (c0 + c1 * T + c2 * T * T), v1 - (c1 + 2 * c2 * T), a1 - 2 * c2])
    c3, c4, c5 = np.linalg.solve(A, b)
    n = max(1, int(math.ceil(T * rate)))
    t = np.arange(1, n + 1) / rate
    t[-1] = T
    x = c0 + t * (c1 + t * (c2 + t * (c3 + t * (c4 + t * c5))))
    v = c1 + t * (2 * c2 + t * (3 * c3 + t * (4 * c4 + t * 5 * c5)))
    a = 2 * c2 + t * (6 * c3 + t * (12 * c4 + t * 20 * c5))
    return x, v, a


def move_profile(s0: tuple[float, float, float], target: float, lim: Limits,
                 rate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """From state s0 to rest at `target` (m) within the limits: the gentle move limits
    where the start allows, else (a start moving faster than they allow, taken from a
    trajectory) the trajectory limits; never beyond the position limits (a start outside
    them only comes back).  TrajectoryError if no duration tried meets them."""
    gentle = lim.for_moves()
    d = abs(target - s0[0])
    # rest-to-rest quintic peaks: v 1.875 d/T, a 5.774 d/T^2, jerk 60 d/T^3; add margin for
    # a moving start
    T = max(1.875 * d / gentle.v_max, math.sqrt(5.774 * d / gentle.a_max),
            (60 * d / gentle.j_max) ** (1 / 3), 4.0 / rate, 2 * abs(s0[1]) / gentle.a_max)
    return _search(lambda T: quintic(s0, (target, 0.0, 0.0), T, rate), T, s0, lim, rate,
                   f"a move from {s0[0]:.6g} m at {s0[1]:.3g} m/s to {target:.6g} m")


def stop_profile(s0: tuple[float, float, float], lim: Limits,
                 rate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decelerate from state s0 to rest (m) as a constant deceleration would, smoothly;
    the limits as for move_profile."""
    gentle = lim.for_moves()
    v = s0[1]
    T = max(2 * abs(v) / gentle.a_max, 4.0 / rate, math.sqrt(abs(s0[2]) / gentle.j_max) * 4)

    def prof(T: float):
        target = min(max(s0[0] + v * T / 2, lim.x_min), lim.x_max)
        return quintic(s0, (target, 0.0, 0.0), T, rate)

    return _search(prof, T, s0, lim, rate, f"a stop from {s0[0]:.6g} m at {v:.3g} m/s")


TRIES = 20          # durations a move or stop tries, each 1.25 times the last


def _search(make, T: float, s0: tuple[float, float, float], lim: Limits, rate: float,
            what: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The first of make(T), make(1.25 T), ... within the move limits and the position
    range; else the first of them within the trajectory limits; else, shorter, the first of
    make(T / 1.25), make(T / 1.25^2), ... within those (a start heading for a position limit
    must stop sooner than the move limits allow); else TrajectoryError."""
    gentle, fallback = lim.for_moves(), None
    for k in range(TRIES):
        prof = make(T * 1.25 ** k)
        if _in_range(prof[0], s0[0], lim):
            if _within(prof, gentle, rate):
                return prof
            if fallback is None and _within(prof, lim, rate):
                fallback = prof
    if fallback is not None:
        return fallback
    for k in range(1, 2 * TRIES):
        if T / 1.25 ** k < 2.0 / rate:
            break
        prof = make(T / 1.25 ** k)
        if _in_range(prof[0], s0[0], lim) and _within(prof, lim, rate):
            return prof
    raise TrajectoryError(f"no duration keeps {what} within the limits")


def _in_range(x: np.ndarray, x0: float, lim: Limits) -> bool:
    """Inside the position limits, or (a start outside them) no farther out than the start."""
    return bool(x.min() >= min(lim.x_min, x0) - 1e-15 and x.max() <= max(lim.x_max, x0) + 1e-15)


def _within(prof, lim: Limits, rate: float) -> bool:
    # dynamic limits only (the positions are _in_range's): a move may start outside the
    # position limits (e.g. from rest at 0 V before the first move)
    try:
        validate(*prof, lim, rate, positions=False)
        return True
    except TrajectoryError:
        return False


def validate(x: np.ndarray, v: np.ndarray, a: np.ndarray, lim: Limits, rate: float,
             positions: bool = True) -> None:
    """Raise TrajectoryError naming the first sample that is not finite or breaks a limit
    (the position limits too unless positions=False)."""
    if not (x.shape == v.shape == a.shape and x.ndim == 1):
        raise TrajectoryError("x, x' and x'' must be one-dimensional and of equal length")
    if len(x) == 0:
        raise TrajectoryError("the trajectory is empty")
    if len(x) > lim.max_samples:
        raise TrajectoryError(f"{len(x)} samples is over the cap of {lim.max_samples}")
    checks = [
        (~np.isfinite(x), "is not finite", None),   # before x' and x'' derived from it
        (~np.isfinite(v) | ~np.isfinite(a), "is not finite", None),
        (((x < lim.x_min) | (x > lim.x_max)) & positions, "is outside the position limits",
         f"[{lim.x_min:g}, {lim.x_max:g}] m"),
        (np.abs(v) > lim.v_max * (1 + 1e-9), "exceeds the velocity limit", f"{lim.v_max:g} m/s"),
        (np.abs(a) > lim.a_max * (1 + 1e-9), "exceeds the acceleration limit",
         f"{lim.a_max:g} m/s^2"),
    ]
    if len(x) > 1:
        # x' and x'' are the sender's word; the positions themselves must not step faster
        jump = np.abs(np.diff(x)) * rate
        checks.append((np.concatenate([[False], jump > lim.v_max * (1 + 1e-9)]),
                       "is further from the sample before than a tick allows at the velocity "
                       "limit", f"{lim.v_max:g} m/s"))
    if len(a) > 1:
        jerk = np.abs(np.diff(a)) * rate
        checks.append((np.concatenate([[False], jerk > lim.j_max * (1 + 1e-6)]),
                       "exceeds the jerk limit", f"{lim.j_max:g} m/s^3"))
    for bad, what, limit in checks:
        if bad.any():
            i = int(np.argmax(bad))
            lim_txt = f" {limit}" if limit else ""
            raise TrajectoryError(
                f"sample {i} (x = {x[i]:.6g} m, x' = {v[i]:.6g} m/s, x'' = {a[i]:.6g} m/s^2) "
                f"{what}{lim_txt}", index=i)


def derivatives(x: np.ndarray, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """x' and x'' of sampled positions (central differences), for uploads without them."""
    if len(x) < 3:
        return np.zeros_like(x), np.zeros_like(x)
    v = np.gradient(x) * rate
    a = np.gradient(v) * rate
    return v, a
