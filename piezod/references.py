"""Reference trajectories with analytic first and second derivatives.

Each reference is defined in drive volts as in the paper and turned into positions with the
linear coefficient d (m/V), as the paper does (10-140 V -> 2.57-35.93 um).  Corners of ramps
are smoothed: every change of velocity dv is spread over `corner` seconds by a raised-sine
blend, v(t) = v0 + dv (1 + sin(pi s)) / 2 for s = (t - tc)/corner in [-1/2, 1/2], so that
x_d'' is bounded by pi |dv| / (2 corner).  A ramp's first blend occupies [0, corner] and its
last ends at the end (the ramp lasts one corner longer than its segments), so a ramp starts
and ends at rest on its first and last level; interior corners are cut by slope*corner/4.

A reference's parameters come from clients (`load_trajectory`), so each class declares its
fields (`FIELDS`: unit and range) and checks them when it is made; its duration and its
number of samples follow from them in closed form (`build` checks both against the caps)
before any sample is generated, and no generation loops over anything unbounded.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from piezod.errors import PiezodError
from piezod.params import D_LINEAR

__all__ = ["Reference", "Ramp", "Sine", "SteppedSine", "Step", "NAMES", "PAPER_NAMES", "ID_SIGNALS", "make", "build",
           "describe", "Field", "ReferenceError", "D_LINEAR", "MAX_DURATION", "MAX_CYCLES"]

MAX_DURATION = 3600.0    # s: the longest reference
MAX_FREQ = 1e3           # Hz
MAX_VOLTS = 1e3          # V: |levels|, |offset|, amplitude
MAX_LEVELS = 1000        # levels of a ramp
MAX_CYCLES = 100_000     # cycles of a stepped sine


class ReferenceError(PiezodError, ValueError):
    """Parameters a reference refuses; `over_limit` when only the daemon's max_samples is
    broken (the wire's LIMIT), else they are wrong in themselves (BAD_PARAMS)."""

    def __init__(self, message: str, over_limit: bool = False) -> None:
        super().__init__(message)
        self.over_limit = over_limit


@dataclass(frozen=True)
class Field:
    """A reference parameter: a `number`, or `levels` (a list of 2-MAX_LEVELS numbers), each
    in [min, max] (above min when `above_min`), in `unit`."""

    name: str
    unit: str
    min: float
    max: float
    above_min: bool = False
    kind: str = "number"

    def check(self, v: Any) -> Any:
        if self.kind == "levels":
            if not isinstance(v, (list, tuple)) or not 2 <= len(v) <= MAX_LEVELS:
                raise ReferenceError(f"{self.name} must be a list of 2-{MAX_LEVELS} numbers "
                                     f"({self.unit}) (got {_what(v)})")
            return tuple(self._one(x, f"{self.name}[{i}]") for i, x in enumerate(v))
        return self._one(v, self.name)

    def _one(self, v: Any, name: str) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ReferenceError(f"{name} must be a finite number ({self.unit}) (got {_what(v)})")
        if v > self.max or v < self.min or (self.above_min and v == self.min):
            lo = "(" if self.above_min else "["
            raise ReferenceError(f"{name} must be in {lo}{self.min:g}, {self.max:g}] "
                                 f"{self.unit} (got {v!r})")
        return float(v)

    def describe(self, default: Any) -> dict[str, Any]:
        return {"name": self.name, "type": "list" if self.kind == "levels" else "number",
                "unit": self.unit, "min": self.min, "max": self.max,
                "above_min": self.above_min, "default": default}


def _what(v: Any) -> str:
    if isinstance(v, (bool, type(None))):
        return repr(v)
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return f"the string {v[:40]!r}"
    return f"a {type(v).__name__} of {len(v)}" if hasattr(v, "__len__") else type(v).__name__


_D = Field("d", "m/V", 0.0, 1e-3, above_min=True)


class Reference:
    """A trajectory in volts; positions via `d`.  Subclasses give volts(t) and derivatives."""

    FIELDS: ClassVar[tuple[Field, ...]] = ()
    duration: float = 15.0   # s
    d: float = D_LINEAR      # m/V

    def _check_fields(self) -> None:
        """Every field finite and in its range (before anything is computed from them)."""
        for f in self.FIELDS:
            object.__setattr__(self, f.name, f.check(getattr(self, f.name)))

    def _check_duration(self) -> None:
        if not 0 < self.duration <= MAX_DURATION:
            raise ReferenceError(f"it would last {self.duration:.6g} s; a reference lasts "
                                 f"more than 0 s and at most {MAX_DURATION:g} s")

    def samples(self, rate: float) -> int:
        """Samples at `rate` Hz over the duration (closed form)."""
        return int(round(self.duration * rate))

    def volts(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError

    def positions(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x_d (m), x_d' (m/s), x_d'' (m/s^2) at times t (s)."""
        v, v1, v2 = self.volts(np.asarray(t, dtype=float))
        return self.d * v, self.d * v1, self.d * v2

    def sample(self, rate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """t (s) and x_d, x_d', x_d'' at `rate` Hz over the duration."""
        t = np.arange(self.samples(rate)) / rate
        return (t, *self.positions(t))


def _blend(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raised-sine step B(s), its integral J(s) and dB/ds, for s in [-1/2, 1/2] (units of
    the width)."""
    return (0.5 * (1 + np.sin(np.pi * s)), 0.5 * (s + 0.5) - np.cos(np.pi * s) / (2 * np.pi),
            0.5 * np.pi * np.cos(np.pi * s))


@dataclass
class Ramp(Reference):
    """Piecewise-constant-velocity voltage through `levels` (V) at `slope` (V/s), optional
    `hold` (s) at the end; corners smoothed over `corner` (s)."""

    FIELDS: ClassVar[tuple[Field, ...]] = (
        Field("levels", "V", -MAX_VOLTS, MAX_VOLTS, kind="levels"),
        Field("slope", "V/s", 0.0, 1e6, above_min=True),
        Field("hold", "s", 0.0, MAX_DURATION),
        Field("corner", "s", 0.0, 10.0, above_min=True), _D)
    levels: tuple[float, ...] = (10.0, 140.0, 10.0)
    slope: float = 17.33
    hold: float = 0.0
    corner: float = 0.1
    d: float = D_LINEAR

    def __post_init__(self) -> None:
        self._check_fields()
        seg = [abs(b - a) / self.slope for a, b in zip(self.levels, self.levels[1:])]
        if min(seg) < self.corner:
            raise ReferenceError(f"every ramp segment must last longer than the corner "
                                 f"({self.corner} s)")
        # the first blend occupies [0, corner], which starts the whole path corner/2 late
        self.duration = sum(seg) + self.corner + self.hold
        self._check_duration()
        tc, dv, t, v = [], [], 0.5 * self.corner, 0.0
        for i, (a, b) in enumerate(zip(self.levels, self.levels[1:])):
            vn = math.copysign(self.slope, b - a)
            tc.append(t)
            dv.append(vn - v)
            t += seg[i]
            v = vn
        tc.append(t)
        dv.append(-v)
        self._tc, self._dv = np.array(tc), np.array(dv)
        self._v0 = self.levels[0]

    def volts(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """O(len(t) log(corners)): the corners wholly behind t by cumulative sums; those
        around it (at most two: corners are at least one corner width apart) blended."""
        tc, dv, c = self._tc, self._dv, self.corner
        past = np.searchsorted(tc + 0.5 * c, t, side="left")    # corners with s > 1/2
        s1 = np.concatenate([[0.0], np.cumsum(dv)])
        s2 = np.concatenate([[0.0], np.cumsum(dv * tc)])
        x = self._v0 + s1[past] * t - s2[past]
        v = s1[past].copy()
        a = np.zeros_like(t)
        for j in range(3):
            i = past + j
            ok = i < len(tc)
            ii = np.where(ok, i, 0)
            s = (t - tc[ii]) / c
            m = ok & (np.abs(s) <= 0.5)
            if not m.any():
                continue
            B, J, dB = _blend(s[m])
            k = dv[ii[m]]
            x[m] += k * c * J
            v[m] += k * B
            a[m] += k * dB / c
        return x, v, a


@dataclass
class Sine(Reference):
    """offset + amplitude sin(2 pi f t + phase) in volts (defaults: the paper's 3.5 sine,
    0.2 Hz, 130 V peak to peak from 10 V, three cycles)."""

    FIELDS: ClassVar[tuple[Field, ...]] = (
        Field("offset", "V", -MAX_VOLTS, MAX_VOLTS), Field("amplitude", "V", 0.0, MAX_VOLTS),
        Field("freq", "Hz", 0.0, MAX_FREQ, above_min=True), Field("phase", "rad", -1e3, 1e3),
        Field("cycles", "cycles", 0.0, MAX_DURATION * MAX_FREQ, above_min=True), _D)
    offset: float = 75.0
    amplitude: float = 65.0
    freq: float = 0.2
    phase: float = -math.pi / 2
    cycles: float = 3.0
    d: float = D_LINEAR

    def __post_init__(self) -> None:
        self._check_fields()
        self.duration = self.cycles / self.freq
        self._check_duration()

    def volts(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        w = 2 * math.pi * self.freq
        ph = w * t + self.phase
        return (self.offset + self.amplitude * np.sin(ph), self.amplitude * w * np.cos(ph),
                -self.amplitude * w * w * np.sin(ph))


def _cycle_bound(f0: float, df: float, duration: float) -> float:
    """An upper bound on the cycles of a stepped sine (closed form): cycle j lasts
    1/(f0 + j df), and sum_{j<K} 1/(f0 + j df) >= ln(1 + K df/f0)/df, so K cycles reach
    `duration` once K >= (f0/df) expm1(duration df) (duration f0 when df = 0)."""
    if df == 0:
        return duration * f0
    x = duration * df
    if x > 700:                          # exp overflows: far beyond any cap
        return math.inf
    return f0 / df * math.expm1(x)


@dataclass
class SteppedSine(Reference):
    """A sine from its minimum whose frequency starts at f0 and rises by df after each whole
    cycle (paper 2.2.3), cut at `duration` seconds."""

    FIELDS: ClassVar[tuple[Field, ...]] = (
        Field("offset", "V", -MAX_VOLTS, MAX_VOLTS), Field("amplitude", "V", 0.0, MAX_VOLTS),
        Field("f0", "Hz", 0.0, MAX_FREQ, above_min=True), Field("df", "Hz", 0.0, MAX_FREQ),
        Field("duration", "s", 0.0, MAX_DURATION, above_min=True), _D)
    offset: float = 75.0
    amplitude: float = 75.0
    f0: float = 0.2
    df: float = 0.2
    duration: float = 15.0
    d: float = D_LINEAR

    def __post_init__(self) -> None:
        self._check_fields()
        self._check_duration()
        bound = _cycle_bound(self.f0, self.df, self.duration)
        if not bound <= MAX_CYCLES:
            raise ReferenceError(
                f"a stepped sine from {self.f0:g} Hz rising {self.df:g} Hz a cycle over "
                f"{self.duration:g} s runs to about {min(bound, 1e300):.3g} cycles: at most "
                f"{MAX_CYCLES} (lower df or duration)")
        k = int(math.ceil(bound)) + 2
        # the same sums as stepping cycle by cycle: f += df, t += 1/f
        fr = np.add.accumulate(np.concatenate([[self.f0], np.full(k - 1, self.df)]))
        t0 = np.add.accumulate(np.concatenate([[0.0], 1.0 / fr[:-1]]))
        keep = t0 < self.duration
        self._t0, self._fr = t0[keep], fr[keep]
        if self._fr[-1] > MAX_FREQ:
            raise ReferenceError(f"a stepped sine's frequency rises to {self._fr[-1]:.6g} Hz: "
                                 f"at most {MAX_FREQ:g} Hz")

    def volts(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t0, fr = self._t0, self._fr
        idx = np.clip(np.searchsorted(t0, t, side="right") - 1, 0, len(t0) - 1)
        w = 2 * math.pi * fr[idx]
        ph = w * (t - t0[idx]) - math.pi / 2
        return (self.offset + self.amplitude * np.sin(ph), self.amplitude * w * np.cos(ph),
                -self.amplitude * w * w * np.sin(ph))


@dataclass
class Step(Reference):
    """From `offset` (V) a step of `height` (V) at `at` (s), back to `offset` `hold` s later,
    then `hold` s at rest: a step each way.  With `rise` = 0 (s) each step is ideal (x_d
    jumps; x_d', x_d'' are 0: the step response of control texts); with `rise` > 0 it is the
    quintic 10 s^3 - 15 s^4 + 6 s^5 over `rise` s (x_d' <= 1.875 height/rise, x_d'' <=
    5.774 height/rise^2), which a daemon's trajectory limits may ask for."""

    FIELDS: ClassVar[tuple[Field, ...]] = (
        Field("offset", "V", -MAX_VOLTS, MAX_VOLTS), Field("height", "V", -MAX_VOLTS, MAX_VOLTS),
        Field("at", "s", 0.0, MAX_DURATION), Field("hold", "s", 0.0, MAX_DURATION, above_min=True),
        Field("rise", "s", 0.0, 10.0), _D)
    offset: float = 75.0
    height: float = 1e-6 / D_LINEAR
    at: float = 0.05
    hold: float = 0.4
    rise: float = 0.0
    d: float = D_LINEAR

    def __post_init__(self) -> None:
        self._check_fields()
        if self.rise > self.hold:
            raise ReferenceError(f"rise ({self.rise:g} s) must not exceed hold ({self.hold:g} s)")
        self.duration = self.at + 2 * self.hold
        self._check_duration()

    def edges(self) -> list[tuple[float, float, float]]:
        """(instant s, from V, to V) of each step."""
        top = self.offset + self.height
        return [(self.at, self.offset, top), (self.at + self.hold, top, self.offset)]

    def volts(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x = np.full_like(t, self.offset)
        v, a = np.zeros_like(t), np.zeros_like(t)
        for t0, lo, hi in self.edges():
            h = hi - lo
            if self.rise == 0.0:
                x += np.where(t >= t0, h, 0.0)
                continue
            s = np.clip((t - t0) / self.rise, 0.0, 1.0)
            x += h * s**3 * (10 - 15 * s + 6 * s * s)
            v += h * 30 * s * s * (1 - s) ** 2 / self.rise
            a += h * 60 * s * (1 - s) * (1 - 2 * s) / self.rise**2
        return x, v, a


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


def _other_refs() -> dict[str, Reference]:
    """Not the paper's: for the step response and saturation (docs/controller.md)."""
    return {
        # steps of 1 um and 10 um each way from mid-range; ideal steps
        "step-1um": Step(height=1e-6 / D_LINEAR),
        "step-10um": Step(height=10e-6 / D_LINEAR),
        # -10..160 V: the stage's reach is left at both ends and come back into (saturation)
        "sine-overrange": Sine(offset=75.0, amplitude=85.0, freq=0.1, phase=0.0, cycles=2.0),
    }


PAPER_NAMES = tuple(_paper_refs())
NAMES = PAPER_NAMES + tuple(_other_refs())
# the identification signals (docs/identification.md) by their short names: the references
# excite plays in open loop and offline identification simulates
ID_SIGNALS = {**{n.removeprefix("id-"): n for n in NAMES if n.startswith("id-")},
              **{n: n for n in NAMES if n.startswith("verify-")}}


def make(name: str) -> Reference:
    """A named reference (NAMES: the paper's, PAPER_NAMES, and the others)."""
    refs = {**_paper_refs(), **_other_refs()}
    if name not in refs:
        raise ValueError(f"unknown reference {name!r} (known: {', '.join(refs)})")
    return refs[name]


def describe(name: str) -> list[dict[str, Any]]:
    """The fields of the named reference: unit, range, and its value in `name`."""
    ref = make(name)
    return [f.describe(list(v) if isinstance(v := getattr(ref, f.name), tuple) else v)
            for f in ref.FIELDS]


def build(name: str, args: Any, rate: float, max_samples: int) -> Reference:
    """The named reference with the fields `args` (a map from a client) over its defaults,
    every field checked, then its duration and its samples at `rate` Hz (closed form)
    against MAX_DURATION and `max_samples`, before a sample is made; ReferenceError if not."""
    if not isinstance(name, str) or name not in NAMES:
        raise ReferenceError(f"name must be one of {', '.join(NAMES)} (got {_what(name)})")
    if not isinstance(args, dict):
        raise ReferenceError(f"params must be a map (got {_what(args)})")
    ref = make(name)
    fields = {f.name: f for f in ref.FIELDS}
    for k in args:
        if k not in fields:
            near = difflib.get_close_matches(str(k), list(fields), n=1)
            raise ReferenceError(
                f"{name} has no parameter {str(k)[:40]!r}"
                + (f" (did you mean {near[0]!r}?)" if near else "") + f"; it has "
                f"{', '.join(fields)}")
    checked = {k: fields[k].check(v) for k, v in args.items()}   # before any arithmetic
    try:
        ref = dataclasses.replace(ref, **checked)
    except ReferenceError as exc:
        raise ReferenceError(f"{name}: {exc}") from None
    n = ref.samples(rate)
    if n < 1:
        raise ReferenceError(f"{name} lasts {ref.duration:.6g} s: not one sample at {rate:g} Hz")
    if n > max_samples:
        raise ReferenceError(f"{name} lasts {ref.duration:.6g} s, {n} samples at {rate:g} Hz: "
                             f"over the cap of {max_samples} samples", over_limit=True)
    return ref
