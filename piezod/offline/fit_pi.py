"""A Prandtl-Ishlinskii hysteresis fitted to a Bouc-Wen plant's major loop: how the preset
`pk4fyc2-pi` is made.

The PI plant keeps the source plant's m, b, k and curve; only its hysteresis changes class:
h = sum_i w_i stop_{r_i}[u] (m) in place of Bouc-Wen's eq. (2), x driven by curve(u) - h in
both (see piezod.params.PrandtlIshlinskii).  The fit:

1. The source plant's quasi-static major loop: a triangle 0 -> 150 -> 0 V in steps of
   `step` V, three cycles from rest at 0 V, through the C plant (open loop), keeping the last
   cycle.  Quasi-static means the dynamics' steady state, x = curve(u) - h, taken from the h
   the plant reports after each step (the slow pole of pk4fyc2, 5 rad/s, would leave a
   dynamic lag of tens of nm even on a 200 s triangle).
2. The stops' outputs over the same voltages (pyref.play_states: s = u - play[u]), from
   the virgin state at 0 V, on the last cycle, where the PI plant is on its major loop too
   (wiping-out: the first rise to 150 V erases the start).
3. Non-negative least squares (scipy.optimize.nnls; scipy is the optional extra
   `identify`) of the source's h on them; the offset is held at 0 m, since both loops are
   point-symmetric about h = 0 (the Bouc-Wen one for n = 1 exactly).  With non-negative
   weights their sum (the steepest rise of h, right after a reversal) stays below the curve's
   least slope, so the loop is monotonic (validated when the preset loads).

The thresholds are `n` from 0 to span (V), denser near 0: r_i = span ((i + 1) / n)^power,
where the loop bends most, right after a reversal.  Regenerate the preset with

    python -m piezod.offline.fit_pi --out piezod/presets/pk4fyc2-pi.toml
"""

from __future__ import annotations

import argparse
import sys
from importlib import resources

import numpy as np

from piezod import core
from piezod.offline import pyref
from piezod.params import ModelParams, PlantOptions, PrandtlIshlinskii, load_preset

__all__ = ["SOURCE", "OPERATORS", "major_loop", "default_thresholds", "fit_pi",
           "loop_deviation", "preset_toml", "main"]

SOURCE = "pk4fyc2"       # the Bouc-Wen preset whose plant the PI one stands in for
OPERATORS = 24           # stop operators
SPAN = 75.0              # V: the largest threshold, half the 0-150 V loop (larger never saturate)
POWER = 1.5              # threshold spacing, denser near 0
STEP = 0.05              # V per sample of the triangle
TOLERANCE = 15e-9        # m: the stored preset's loop against the source's, at most (tested)


def _triangle(u_min: float, u_max: float, step: float, cycles: int) -> tuple[np.ndarray, int]:
    """Voltages (V) from rest at u_min: `cycles` triangles to u_max and back; and the
    length of one cycle."""
    up = np.arange(u_min, u_max + 0.5 * step, step)
    up[-1] = u_max
    cyc = np.concatenate([up[1:], up[::-1][1:]])
    return np.concatenate([[u_min], np.tile(cyc, cycles)]), len(cyc)


def major_loop(plant: ModelParams, step: float = STEP, cycles: int = 3
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The plant's quasi-static major loop over its drive range through the C plant: the
    last of `cycles` triangles from rest at u_min.  (u V, x = curve(u) - h m, h m) after each
    step, ascending then descending."""
    c = plant.curve
    u, n = _triangle(c.u_min, c.u_max, step, cycles)
    pl = core.Plant(plant, PlantOptions(substeps=1), 1000.0, u0=c.u_min)
    _, _, h = core.run_open_loop(pl, u)
    h_after = np.concatenate([h[1:], [pl.h]])     # run_open_loop's h is before each step
    u, h_after = u[-n:], h_after[-n:]
    return u, c(u) - h_after, h_after


def default_thresholds(n: int = OPERATORS, span: float = SPAN, power: float = POWER
                       ) -> tuple[float, ...]:
    """n thresholds (V) in (0, span], denser near 0, rounded to 0.1 mV (as stored)."""
    return tuple(round(span * ((i + 1) / n) ** power, 4) for i in range(n))


def fit_pi(source: ModelParams, thresholds: tuple[float, ...] | None = None,
           step: float = STEP) -> PrandtlIshlinskii:
    """Non-negative weights (m/V) of stops with these thresholds (V) fitting `source`'s
    quasi-static major loop by least squares (offset 0 m).  Needs scipy."""
    try:
        from scipy.optimize import nnls
    except ImportError:      # pragma: no cover - scipy is in the test extra
        raise RuntimeError("fitting needs scipy: pip install 'piezod[identify]'") from None
    r = tuple(thresholds or default_thresholds())
    c = source.curve
    u, n = _triangle(c.u_min, c.u_max, step, 3)
    _, _, h = major_loop(source, step, 3)
    stops = u[:, None] - pyref.play_states(r, u)          # virgin at u_min
    w, _ = nnls(stops[-n:], h)
    return PrandtlIshlinskii(thresholds=r, weights=tuple(float(f"{x:.8e}") for x in w),
                             offset=0.0)


def loop_deviation(plant: ModelParams, source: ModelParams, step: float = STEP) -> float:
    """The largest distance (m) between the two plants' quasi-static major loops."""
    u1, x1, _ = major_loop(plant, step)
    u2, x2, _ = major_loop(source, step)
    if not np.array_equal(u1, u2):
        raise ValueError("the plants' drive ranges differ")
    return float(np.max(np.abs(x1 - x2)))


def _section(text: str, start: str, end: str | None) -> str:
    """The TOML text from the line `start` to the line `end` (not included), or the end."""
    i = text.index(f"\n{start}\n") + 1
    j = text.index(f"\n{end}\n", i) + 1 if end else len(text)
    return text[i:j].rstrip() + "\n"


def _array(values: tuple[float, ...], fmt: str, unit: str) -> str:
    items = [f'"{format(v, fmt)} {unit}"' for v in values]
    rows = [", ".join(items[i:i + 4]) for i in range(0, len(items), 4)]
    return "[\n    " + ",\n    ".join(rows) + ",\n]"


def preset_toml(hy: PrandtlIshlinskii, deviation: float, source: str = SOURCE) -> str:
    """The preset's text: the source's [plant] dynamics and curve and its [model] copied as
    they are written there, and the fitted [plant.hysteresis]."""
    c = load_preset(source).plant.curve
    uf = c.flattest()
    text = resources.files("piezod").joinpath(f"presets/{source}.toml").read_text()
    plant = _section(text, "[plant]", "[plant.hysteresis]")
    model = _section(text, "[model]", None)
    n = len(hy.thresholds)
    desc = f'''description = """{source}'s plant with a Prandtl-Ishlinskii hysteresis in place of its
Bouc-Wen one, and {source}'s nominal model (the controller's, unchanged).  Bouc-Wen forgets
under dither (its loop shrinks towards curve(u)); a piezo stack, and this plant, has
return-point memory.  m, b, k and the curve are {source}'s plant's; h is the sum of {n} stop
operators (thresholds {min(hy.thresholds):g}-{max(hy.thresholds):g} V, denser near 0) with non-negative weights
fitted by least squares (scipy's NNLS, offset 0 m) to the h of {source}'s plant on its
quasi-static major loop 0-150 V (the third of three {STEP:g} V-step triangles from rest at 0 V,
x = curve(u) - h through the C plant).  The two major loops differ by at most
{deviation * 1e9:.1f} nm; minor loops differ more, by the classes' nature.  The weights sum to
{hy.steepest():.4g} m/V, below the curve's least slope ({c.slope(uf):.4g} m/V at {uf:g} V): the
loop is monotonic.  Made, and remade, by

    python -m piezod.offline.fit_pi --out piezod/presets/{source}-pi.toml"""
'''
    hyst = (f'[plant.hysteresis]\nkind = "prandtl-ishlinskii"\n'
            f'offset = "{hy.offset:g} m"\n'
            f"thresholds = {_array(hy.thresholds, 'g', 'V')}\n"
            f"weights = {_array(hy.weights, '.8e', 'm/V')}\n")
    return f"{desc}\n{plant}\n{hyst}\n{model}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m piezod.offline.fit_pi",
                                 description="fit the pk4fyc2-pi preset's PI hysteresis")
    ap.add_argument("--source", default=SOURCE, help="the Bouc-Wen preset (default pk4fyc2)")
    ap.add_argument("--operators", type=int, default=OPERATORS)
    ap.add_argument("--out", help="write the preset here (default: print it)")
    a = ap.parse_args(argv)
    src = load_preset(a.source).plant
    hy = fit_pi(src, default_thresholds(a.operators))
    plant = ModelParams(name=f"{a.source}-pi-plant", m=src.m, b=src.b, k=src.k,
                        curve=src.curve, hysteresis=hy)
    plant.validate()
    dev = loop_deviation(plant, src)
    text = preset_toml(hy, dev, a.source)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text)
        print(f"{a.out}: {a.operators} stops, major loop within {dev * 1e9:.2f} nm of "
              f"{a.source}'s", file=sys.stderr)
    else:
        print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
