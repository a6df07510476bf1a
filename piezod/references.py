"""Reference trajectories with analytic first and second derivatives.

Each reference is defined in drive volts as in the paper and turned into positions with the
linear coefficient d (m/V), as the paper does (10-140 V -> 2.57-35.93 um).  Corners of ramps
are smoothed: every change of velocity dv is spread over `corner` seconds by a raised-sine
blend, v(t) = v0 + dv (1 + sin(pi s)) / 2 for s = (t - tc)/corner in [-1/2, 1/2], so that
x_d'' is bounded by pi |dv| / (2 corner).  A ramp's first blend occupies [0, corner] and its
last ends at the end (the ramp lasts one corner longer than its segments), so a ramp starts
and ends at rest on its first and last level; interior corners are cut by slope*corner/4.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from piezod.params import D_LINEAR

__all__ = ["Reference", "Ramp", "Sine", "SteppedSine", "NAMES", "ID_SIGNALS", "make", "D_LINEAR"]



class Reference:
    """A trajectory in volts; positions via `d`.  Subclasses give volts(t) and derivatives."""

    duration: float = 15.0   # s
    d: float = D_LINEAR      # m/V

    def volts(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError

    def positions(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x_d (m), x_d' (m/s), x_d'' (m/s^2) at times t (s)."""
        v, v1, v2 = self.volts(np.asarray(t, dtype=float))
        return self.d * v, self.d * v1, self.d * v2

    def sample(self, rate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """t (s) and x_d, x_d', x_d'' at `rate` Hz over the duration."""
        n = int(round(self.duration * rate))
        t = np.arange(n) / rate
        return (t, *self.positions(t))


def _blend(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raised-sine step B(s), its integral J(s) and dB/ds, for s in units of the width."""
    inside = np.abs(s) <= 0.5
    B = np.where(s > 0.5, 1.0, 0.0)
    J = np.where(s > 0.5, s, 0.0)
    dB = np.zeros_like(s)
    si = s[inside]
    B[inside] = 0.5 * (1 + np.sin(np.pi * si))
    J[inside] = 0.5 * (si + 0.5) - np.cos(np.pi * si) / (2 * np.pi)
    dB[inside] = 0.5 * np.pi * np.cos(np.pi * si)
    return B, J, dB


@dataclass
class Ramp(Reference):
    """Piecewise-constant-velocity voltage through `levels` (V) at `slope` (V/s), optional
    `hold` (s) at the end; corners smoothed over `corner` (s)."""

    levels: tuple[float, ...] = (10.0, 140.0, 10.0)
    slope: float = 17.33
    hold: float = 0.0
    corner: float = 0.1
    d: float = D_LINEAR

    def __post_init__(self) -> None:
        if len(self.levels) < 2 or not self.slope > 0 or not self.corner > 0 or self.hold < 0:
            raise ValueError("a ramp needs two levels or more, slope > 0 V/s, corner > 0 s, hold >= 0 s")
        seg = [abs(b - a) / self.slope for a, b in zip(self.levels, self.levels[1:])]
        if min(seg) < self.corner:
            raise ValueError(f"every ramp segment must last longer than the corner ({self.corner} s)")
        # the first blend occupies [0, corner], which starts the whole path corner/2 late
        self.duration = sum(seg) + self.corner + self.hold
        knots, t, v = [], 0.5 * self.corner, 0.0
        for i, (a, b) in enumerate(zip(self.levels, self.levels[1:])):
            vn = math.copysign(self.slope, b - a)
            knots.append((t, vn - v))
            t += seg[i]
            v = vn
        knots.append((t, -v))
        self._knots = knots
        self._v0 = self.levels[0]

    def volts(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x = np.full_like(t, self._v0)
        v = np.zeros_like(t)
        a = np.zeros_like(t)
        c = self.corner
        for tc, dv in self._knots:
            B, J, dB = _blend((t - tc) / c)
            x += dv * c * J
            v += dv * B
            a += dv * dB / c
        return x, v, a


@dataclass
class Sine(Reference):
    """offset + amplitude sin(2 pi f t + phase) in volts (defaults: the paper's 3.5 sine,
    0.2 Hz, 130 V peak to peak from 10 V, three cycles)."""

    offset: float = 75.0
    amplitude: float = 65.0
    freq: float = 0.2
    phase: float = -math.pi / 2
    cycles: float = 3.0
    d: float = D_LINEAR

    def __post_init__(self) -> None:
        if not (self.freq > 0 and self.cycles > 0 and self.amplitude >= 0):
            raise ValueError("a sine needs freq > 0 Hz, cycles > 0, amplitude >= 0 V")
        self.duration = self.cycles / self.freq

    def volts(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        w = 2 * math.pi * self.freq
        ph = w * t + self.phase
        return (self.offset + self.amplitude * np.sin(ph), self.amplitude * w * np.cos(ph),
                -self.amplitude * w * w * np.sin(ph))


@dataclass
class SteppedSine(Reference):
    """A sine from its minimum whose frequency starts at f0 and rises by df after each whole
    cycle (paper 2.2.3), cut at `duration` seconds."""

    offset: float = 75.0
    amplitude: float = 75.0
    f0: float = 0.2
    df: float = 0.2
    duration: float = 15.0
    d: float = D_LINEAR

    def __post_init__(self) -> None:
        if not (self.f0 > 0 and self.df >= 0 and self.duration > 0):
            raise ValueError("a stepped sine needs f0 > 0 Hz, df >= 0 Hz, duration > 0 s")
        starts, f, t = [], self.f0, 0.0
        while t < self.duration:
            starts.append((t, f))
            t += 1.0 / f
            f += self.df
        self._starts = starts

    def volts(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t0 = np.array([s for s, _ in self._starts])
        fr = np.array([f for _, f in self._starts])
        idx = np.clip(np.searchsorted(t0, t, side="right") - 1, 0, len(t0) - 1)
        w = 2 * math.pi * fr[idx]
        ph = w * (t - t0[idx]) - math.pi / 2
        return (self.offset + self.amplitude * np.sin(ph), self.amplitude * w * np.cos(ph),
                -self.amplitude * w * w * np.sin(ph))


def _paper_refs() -> dict[str, Reference]:
    return {
        # Section 3 experiment references (10-140 V)
        "ramp": Ramp(levels=(10.0, 140.0, 10.0), slope=17.33),
        "ramp-hold": Ramp(levels=(10.0, 140.0), slope=17.33, hold=7.5),
        "sine": Sine(),
        "stepped-sine": SteppedSine(offset=75.0, amplitude=65.0),
        # Section 2.2.3 identification and verification signals (0-150 V)
        "id-ramp": Ramp(levels=(0.0, 150.0, 0.0), slope=20.0),
        "verify-ramp": Ramp(levels=(0.0, 150.0, 0.0, 150.0, 0.0), slope=40.0),
        "id-sine": Sine(offset=75.0, amplitude=75.0, freq=0.2),
        "verify-sine": Sine(offset=75.0, amplitude=75.0, freq=0.4, cycles=6.0),
        "id-stepped-sine": SteppedSine(),
    }


NAMES = tuple(_paper_refs())
# the identification signals (docs/identification.md) by their short names: the references
# excite plays in open loop and offline identification simulates
ID_SIGNALS = {**{n.removeprefix("id-"): n for n in NAMES if n.startswith("id-")},
              **{n: n for n in NAMES if n.startswith("verify-")}}


def make(name: str) -> Reference:
    """A named reference of the paper."""
    refs = _paper_refs()
    if name not in refs:
        raise ValueError(f"unknown reference {name!r} (known: {', '.join(refs)})")
    return refs[name]
