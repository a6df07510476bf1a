"""Gains from a model (issue 21): the controller's gains that do best in the worst case over a
sample of plants perturbed within a stated uncertainty, found by scipy's Nelder-Mead (or
differential evolution), every candidate's runs on all cores (core.run_many).

The objective, for gains g over the sample P (the nominal plant first, then `samples` drawn
uniformly in the uncertainty box):

    J(g) = mean over the references r of  W_p IAE_r(g, p) / IAE_r(g0, nominal)
           + sum over r of  chatter_weight * max(0, W_p du_r(g, p) / du_r(g0, nominal) - 1)
                                                                        (ramp, sine)
           + sum over r of  saturation_weight * W_p (share of ticks at a rail)
           + UNSTABLE (1000) if any run limit-cycles

W_p the worst case over p in P, the largest (quantile < 1: that quantile instead): each
reference's worst plant counts, whichever plant it is, so J falls only as the worst-case
figures the report gives fall (a maximum over the plants of the mean over the references
would let a plant bad on the sine hide behind its good step).

IAE the *true* error's (the stage against the reference at the same instant, m s), du
the command's RMS step per tick (V), g0 the kind's default gains, the references the
paper's ramp and sine and a 1 um step each way (step-1um; its du, the step's own, is not
penalised, and its limit-cycle test takes du from 0.2 s after the last edge), "limit-cycles" robustness.py's test: du RMS over CHATTER_LIMIT or the
oscillation guard would trip.  Each sampled plant has m, b, k and the hysteresis parameters
(Bouc-Wen alpha, beta, gamma; a Prandtl-Ishlinskii plant's weights) times independent
factors in [1 - u, 1 + u], and an unmodelled sensor delay in [-delay, +delay] ticks (never
below 0 in all); draws that make a model the core refuses (a non-monotonic loop) are drawn
again.  The curve (the loop's average, the best-identified part) is not perturbed unless
gain_uncertainty says.  The controller is told the link's nominal delays.

scipy is imported here only (the `identify` extra).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from piezod import core, references
from piezod.errors import PiezodError
from piezod.gains import default_gains
from piezod.params import (FILTER_MAX_FRACTION, MAX_DELAY_TICKS, ControllerParams, Hysteresis,
                           ModelParams, ParamError, PlantOptions, Preset)
from piezod.offline.robustness import CHATTER_LIMIT, perturbed, robustness

__all__ = ["TuneError", "Uncertainty", "TuneSpec", "PlantCase", "sample_plants", "evaluate",
           "tune", "verify", "TUNED_KEYS", "gains_toml", "UNSTABLE"]

UNSTABLE = 1000.0
REFERENCES = ("ramp", "sine", "step-1um")
# the searched gains, their units and default bounds (searched in log10)
TUNED_KEYS = {"lambda1": "1/s", "lambda2": "1/s^2", "eta": "V", "delta": "m/s",
              "filter_hz": "Hz"}
DEFAULT_BOUNDS = {"lambda1": (30.0, 5000.0), "lambda2": (1.0, 1.0e6), "eta": (0.1, 100.0),
                  "delta": (1e-6, 1e-2), "filter_hz": (25.0, 200.0)}
# Nelder-Mead's first round starts from the base gains with the boundary layer (eta and delta
# together, eta/delta kept) 1, 10 and 100 times thinner: inside the layer the switching term
# is (eta/delta) s whatever the layer's width, but the width sets where `reach` takes over
# and bounds lambda2 * integral(e), and J has separate minima along that ridge, which a
# simplex of +-0.3 decades from the defaults does not cross (docs/controller.md, "Tuning":
# the first round's J from each start at 390 Hz over the APT link)
LAYER_STARTS = (1.0, 10.0, 100.0)
MAXITER = {"nelder-mead": 10, "de": 30}


class TuneError(PiezodError, ValueError):
    """The tuning problem as given cannot be solved: it names what is wrong."""


@dataclass(frozen=True)
class Uncertainty:
    """rel: +- fraction on m, b, k and the hysteresis parameters; delay: +- ticks of sensor
    delay the controller is not told; gain: +- fraction on the curve (displacement per V)."""

    rel: float = 0.2
    delay: float = 0.5
    gain: float = 0.0


@dataclass(frozen=True)
class PlantCase:
    """One plant of the sample: the model, its factors (for the report), the unmodelled
    sensor delay (ticks) and its noise seed."""

    plant: ModelParams
    factors: dict[str, float]
    extra_delay: float
    seed: int


@dataclass
class TuneSpec:
    preset: Preset
    rate: float                         # Hz
    sensor_delay: float = 0.0           # ticks (the link's; told to the controller)
    actuator_delay: float = 0.0         # ticks
    noise: float = 2e-9                 # m RMS
    uncertainty: Uncertainty = field(default_factory=Uncertainty)
    kind: str = "smcpe-pid"
    samples: int = 7                    # perturbed plants beside the nominal one
    seed: int = 0
    quantile: float = 1.0               # 1: the worst case over the sample
    references: tuple[str, ...] = REFERENCES
    chatter_weight: float = 1.0
    saturation_weight: float = 10.0
    bounds: dict[str, tuple[float, float]] = field(default_factory=dict)
    method: str = "nelder-mead"         # or "de": differential evolution
    maxiter: int | None = None          # de: generations (30); nelder-mead: evaluations / 10
                                        # a run (10)
    starts: int = 3                     # nelder-mead: rounds, the first from layer_starts,
                                        # each next from the best so far
    # nelder-mead's first round: one run from the base gains with eta and delta both divided
    # by each factor (the same eta/delta, a thinner boundary layer)
    layer_starts: tuple[float, ...] = LAYER_STARTS
    popsize: int = 6                    # de: population per gain (as the CLI's)
    threads: int | None = None
    base: ControllerParams | None = None    # default: the preset's gains for kind, else piezod's


def _fail(msg: str) -> None:
    raise TuneError(msg)


def base_gains(spec: TuneSpec) -> ControllerParams:
    cp = spec.base or spec.preset.gains.get(spec.kind) or default_gains(spec.kind)
    return cp.with_(sensor_delay=spec.sensor_delay / spec.rate,
                    actuator_delay=spec.actuator_delay / spec.rate)


def bounds(spec: TuneSpec) -> dict[str, tuple[float, float]]:
    """The search box, checked: positive, lo < hi, filter below the rate's limit."""
    fmax = 0.9 * FILTER_MAX_FRACTION * spec.rate
    b = {**DEFAULT_BOUNDS, "filter_hz": (DEFAULT_BOUNDS["filter_hz"][0],
                                         min(DEFAULT_BOUNDS["filter_hz"][1], fmax))}
    for k, v in spec.bounds.items():
        if k not in TUNED_KEYS:
            _fail(f"--bound {k}: not a tuned gain (tuned: {', '.join(TUNED_KEYS)})")
        b[k] = v
    base = base_gains(spec)
    for k, (lo, hi) in b.items():
        u = TUNED_KEYS[k]
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
            _fail(f"bounds of {k}: need 0 < low < high (got {lo:g} .. {hi:g} {u})")
    lo, hi = b["filter_hz"]
    if lo >= FILTER_MAX_FRACTION * spec.rate:
        _fail(f"bounds of filter_hz: {lo:g} Hz and above cannot run at {spec.rate:g} Hz (the "
              f"filter must stay below {FILTER_MAX_FRACTION:g} x the rate, "
              f"{FILTER_MAX_FRACTION * spec.rate:g} Hz)")
    b["filter_hz"] = (lo, min(hi, fmax))
    if not lo < fmax:
        _fail(f"bounds of filter_hz: {lo:g} Hz leaves no room below {fmax:g} Hz, the highest "
              f"filter tune tries at {spec.rate:g} Hz (0.9 x {FILTER_MAX_FRACTION:g} x the rate)")
    if base.reach > 2 * math.pi * lo:
        _fail(f"bounds of filter_hz: the reaching rate {base.reach:g} 1/s needs a filter of at "
              f"least {base.reach / (2 * math.pi):.3g} Hz (reach <= 2 pi filter_hz); got "
              f"{lo:g} Hz")
    return b


def check(spec: TuneSpec) -> None:
    """Refuse a problem that cannot be solved, naming what is wrong."""
    if spec.kind not in ("smcpe", "smcpe-pid"):
        _fail(f"--kind {spec.kind}: tune searches the sliding-mode kinds (smcpe, smcpe-pid)")
    if not (spec.rate >= 100.0):
        _fail(f"--rate {spec.rate:g} Hz: the loop runs at 100 Hz or more (the daemon's bounds)")
    d, u = spec.sensor_delay + spec.actuator_delay, spec.uncertainty
    if d + u.delay > MAX_DELAY_TICKS:
        _fail(f"rate {spec.rate:g} Hz is infeasible for the delay: sensor {spec.sensor_delay:g} + "
              f"actuator {spec.actuator_delay:g} ticks (+{u.delay:g} of uncertainty) = "
              f"{(d + u.delay) / spec.rate * 1e3:.3g} ms is more than the {MAX_DELAY_TICKS} ticks "
              f"the core models at {spec.rate:g} Hz; at most "
              f"{MAX_DELAY_TICKS / ((d + u.delay) / spec.rate):.0f} Hz")
    if d / spec.rate * 2 * math.pi * DEFAULT_BOUNDS["filter_hz"][0] > math.pi:
        _fail(f"rate {spec.rate:g} Hz with {d:g} ticks ({d / spec.rate * 1e3:.3g} ms) of delay: "
              f"even the slowest filter searched ({DEFAULT_BOUNDS['filter_hz'][0]:g} Hz) lags "
              f"by more than half a cycle over that delay")
    if not 0.0 <= u.rel < 1.0:
        _fail(f"--uncertainty {u.rel:g}: a fraction in [0, 1) (0.2 = +-20 %)")
    if not 0.0 <= u.gain < 1.0:
        _fail(f"--gain-uncertainty {u.gain:g}: a fraction in [0, 1)")
    if not u.delay >= 0.0:
        _fail(f"--delay-uncertainty {u.delay:g}: ticks, >= 0")
    if not 0.0 < spec.quantile <= 1.0:
        _fail(f"--quantile {spec.quantile:g}: in (0, 1] (1: the worst case)")
    if spec.method not in ("de", "nelder-mead"):
        _fail(f"--method {spec.method}: de or nelder-mead")
    unknown = [n for n in spec.references if n not in references.NAMES]
    if unknown or not spec.references:
        _fail(f"--references {' '.join(unknown)}: known references are "
              f"{', '.join(references.NAMES)}")
    if spec.starts < 1:
        _fail(f"--starts {spec.starts}: 1 or more")
    if spec.maxiter is not None and spec.maxiter < 1:
        _fail(f"--maxiter {spec.maxiter}: 1 or more")
    if not spec.layer_starts or not all(math.isfinite(f) and f > 0 for f in spec.layer_starts):
        _fail(f"--layer-starts {','.join(f'{f:g}' for f in spec.layer_starts)}: one or more "
              f"positive factors (1: the base gains' own boundary layer)")
    if spec.samples < 0:
        _fail(f"--samples {spec.samples}: 0 or more")
    if spec.seed < 0:
        _fail(f"--seed {spec.seed}: 0 or more")
    dup = sorted(n for n, c in Counter(spec.references).items() if c > 1)
    if dup:
        _fail(f"--references: {', '.join(dup)} given more than once")
    try:
        spec.preset.plant.validate()
        spec.preset.model.validate()
    except ParamError as exc:
        _fail(f"the model {spec.preset.name!r} is not valid: {exc}")
    _reachable(spec)
    bounds(spec)
    try:
        base_gains(spec).check_rate(spec.rate)
    except ParamError as exc:
        _fail(f"the default gains cannot run at {spec.rate:g} Hz: {exc}")


def _reachable(spec: TuneSpec) -> None:
    """Every reference lies inside the plant's and the model's travel (with the loop's
    hysteresis taken off the top and added at the bottom, the worst branch)."""
    for what, m in (("plant", spec.preset.plant), ("model", spec.preset.model)):
        c = m.curve
        g = 1.0 - spec.uncertainty.gain
        lo, hi = core.curve_eval(c, c.u_min), core.curve_eval(c, c.u_max) * g
        hy = m.hysteresis
        if isinstance(hy, Hysteresis):
            lo, hi = lo + hy.bound() * g, hi - hy.bound() * g
        for name in spec.references:
            xd = references.make(name).sample(spec.rate)[1]
            if xd.min() < lo or xd.max() > hi:
                _fail(f"the {what} of {spec.preset.name!r} cannot reach the {name} reference: "
                      f"it spans {xd.min() * 1e6:.3g} .. {xd.max() * 1e6:.3g} um, the {what} "
                      f"reaches {lo * 1e6:.3g} .. {hi * 1e6:.3g} um ({c.u_min:g} .. "
                      f"{c.u_max:g} V" + (f", the curve x {g:g} by --gain-uncertainty"
                                          if g != 1.0 else "") + ", less the hysteresis loop)")


def _perturb(p: ModelParams, f: dict[str, float]) -> ModelParams:
    hy = p.hysteresis
    if isinstance(hy, Hysteresis):
        hy = dataclasses.replace(hy, alpha=hy.alpha * f["alpha"], beta=hy.beta * f["beta"],
                                 gamma=hy.gamma * f["gamma"])
    else:
        hy = hy.scaled(f["weights"])
    q = dataclasses.replace(p, m=p.m * f["m"], b=p.b * f["b"], k=p.k * f["k"], hysteresis=hy)
    return perturbed(q, "gain", f["gain"]) if f["gain"] != 1.0 else q


def sample_plants(spec: TuneSpec, n: int, seed: int, nominal: bool = True) -> list[PlantCase]:
    """The nominal plant (when `nominal`) and n drawn in the uncertainty box."""
    u = spec.uncertainty
    rng = np.random.default_rng(seed)
    p = spec.preset.plant
    keys = ["m", "b", "k", *(("alpha", "beta", "gamma") if p.bouc_wen else ("weights",))]
    out = [PlantCase(p, {}, 0.0, seed)] if nominal else []
    tries = 0
    while len(out) < n + nominal:
        tries += 1
        if tries > 50 * (n + 1):
            _fail(f"--uncertainty {u.rel:g}: almost every plant drawn within it is refused "
                  f"by the model checks (non-monotonic loop); lower it")
        f = {k: float(rng.uniform(1 - u.rel, 1 + u.rel)) for k in keys}
        f["gain"] = float(rng.uniform(1 - u.gain, 1 + u.gain)) if u.gain else 1.0
        extra = float(rng.uniform(-u.delay, u.delay))
        extra = max(extra, -spec.sensor_delay)
        q = _perturb(p, f)
        try:
            q.validate()
        except ParamError:
            continue
        out.append(PlantCase(q, f, extra, int(rng.integers(2**62))))
    return out


def _refs(spec: TuneSpec) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    return {n: references.make(n).sample(spec.rate)[1:] for n in spec.references}


def _runs(spec: TuneSpec, cp: ControllerParams, cases: list[PlantCase], refs) -> list[core.Run]:
    runs = []
    for c in cases:
        opts = PlantOptions(noise_rms=spec.noise, actuator_delay=spec.actuator_delay,
                            sensor_delay=spec.sensor_delay + c.extra_delay)
        for name, (xd, xd1, xd2) in refs.items():
            runs.append(core.Run(c.plant, spec.preset.model, cp, spec.rate, xd, xd1, xd2, opts,
                                 seed=c.seed))
    return runs


@functools.lru_cache(maxsize=None)
def _ref(name: str) -> references.Reference:
    return references.make(name)


def _figures(run: core.Run, tr: core.Trace, name: str) -> dict[str, float]:
    from piezod.loop_config import LoopConfig

    e = tr.x_true - tr.x_d
    ref = _ref(name)
    # a step's du is the step's own: on a step, the command's chatter is judged from 0.2 s
    # after the last edge
    start = (int((ref.edges()[-1][0] + 0.2) * run.rate) if isinstance(ref, references.Step)
             else 0)
    du = np.diff(tr.u[start:])
    cp = run.controller
    lc = LoopConfig()
    trip = core.oscillation_trip(tr.u, tr.e, tr.x_d, run.rate, lc.osc_u_rms, lc.osc_e_rms,
                                 lc.osc_time, lc.osc_swings, cp.u_min, cp.u_max)
    du_rms = float(np.sqrt(np.mean(du * du)))
    return {"true_iae": float(np.sum(np.abs(e)) / run.rate),
            "true_max_abs": float(np.max(np.abs(e[int(0.5 * run.rate):] if len(e) > run.rate
                                                 else e))),
            "du_rms": du_rms,
            "saturated": float(np.mean((tr.u <= cp.u_min) | (tr.u >= cp.u_max))),
            "guard_trip": None if trip is None else trip / run.rate,
            "stable": bool(du_rms < CHATTER_LIMIT and trip is None)}


def _figures_at(names: tuple[str, ...], i: int, run: core.Run, tr: core.Trace
                ) -> dict[str, float]:
    """run_many's reduce: the runs go gain set by gain set, plant by plant, reference by
    reference (names, in order)."""
    return _figures(run, tr, names[i % len(names)])


def evaluate(spec: TuneSpec, gains: list[ControllerParams], cases: list[PlantCase],
             refs=None, executor=None) -> list[list[dict[str, dict[str, float]]]]:
    """For each gain set, for each plant case, each reference's figures: true_iae (m s),
    true_max_abs (m, after 0.5 s), du_rms (V per tick), saturated (share of ticks at a rail),
    guard_trip (s or None), stable.  All the runs through core.run_many."""
    refs = refs or _refs(spec)
    runs = [r for cp in gains for r in _runs(spec, cp, cases, refs)]
    out: list[list[dict[str, dict[str, float]]]] = []
    names = list(refs)
    # each run's figures on the thread (or worker) that ran it, its trace in a block that
    # thread reuses: only the figures come back
    flat = core.run_many(runs, threads=spec.threads, executor=executor,
                         reduce=functools.partial(_figures_at, tuple(names)))
    k = 0
    for _ in gains:
        per_gain = []
        for _ in cases:
            per_gain.append({n: flat[k + j] for j, n in enumerate(names)})
            k += len(names)
        out.append(per_gain)
    return out


def _over(spec: TuneSpec, values: list[float]) -> float:
    """The quantile (1: the worst, the largest) of values over the plant cases."""
    return (float(np.quantile(values, spec.quantile, method="higher")) if spec.quantile < 1
            else float(max(values)))


def objective(spec: TuneSpec, per_case: list[dict[str, dict[str, float]]], norm) -> float:
    """J: the mean over the references of each one's worst case (or quantile) over the plant
    cases, normalised by the defaults' nominal figure, plus the penalties (module doc)."""
    names = list(per_case[0])
    j, unstable = 0.0, False
    for n in names:
        col = [c[n] for c in per_case]
        j += _over(spec, [f["true_iae"] for f in col]) / norm[n]["true_iae"] / len(names)
        if not isinstance(_ref(n), references.Step):
            j += spec.chatter_weight * max(0.0, _over(spec, [f["du_rms"] for f in col])
                                           / norm[n]["du_rms"] - 1.0)
        j += spec.saturation_weight * _over(spec, [f["saturated"] for f in col])
        unstable = unstable or not all(f["stable"] for f in col)
    return j + (UNSTABLE if unstable else 0.0)


def _gains_of(x: np.ndarray, base: ControllerParams, keys: list[str]) -> ControllerParams:
    return base.with_(**{k: float(10.0 ** v) for k, v in zip(keys, x)})


def tune(spec: TuneSpec, progress: Callable[[str], None] | None = None,
         executor=None) -> dict[str, Any]:
    """Search the gains; returns the spec's figures, the sample, the default and the tuned
    gains with their figures on every plant case, J of both, evaluations and seconds."""
    check(spec)
    t0 = time.perf_counter()
    base = base_gains(spec)
    box = bounds(spec)
    keys = list(TUNED_KEYS)
    cases = sample_plants(spec, spec.samples, spec.seed)
    refs = _refs(spec)
    d0 = evaluate(spec, [base], cases, refs, executor)[0]
    norm = d0[0]                                   # the defaults on the nominal plant
    if not all(f["stable"] for f in norm.values()):
        _fail(f"the default {spec.kind} gains limit-cycle on the nominal plant at "
              f"{spec.rate:g} Hz with these delays: nothing to normalise the objective by "
              f"(check the rate and delays)")
    count = [0]

    def f(xs: np.ndarray) -> np.ndarray:           # (dims, S) -> (S,)
        cps = [_gains_of(xs[:, i], base, keys) for i in range(xs.shape[1])]
        ev = evaluate(spec, cps, cases, refs, executor)
        count[0] += len(cps)
        return np.array([objective(spec, e, norm) for e in ev])

    x0 = np.log10([getattr(base, k) for k in keys])
    lb = np.log10([box[k][0] for k in keys])
    ub = np.log10([box[k][1] for k in keys])
    x0 = np.clip(x0, lb, ub)

    where = spec.method                 # what runs, for the progress lines
    said = -math.inf                    # when the last line went out (perf_counter, s)

    def say(j: float, final: bool = False) -> None:
        # at most a line a second, and one at the end of each run
        nonlocal said
        now = time.perf_counter()
        if progress and (final or now - said >= 1.0):
            said = now
            progress(f"  {where}: J {j:.4g}{' (run ended)' if final else ''} after "
                     f"{count[0]} gain sets, {now - t0:.1f} s")

    def cb(intermediate_result):
        say(float(intermediate_result.fun))

    maxiter = spec.maxiter or MAXITER[spec.method]
    if spec.method == "de":
        from scipy.optimize import differential_evolution

        res = differential_evolution(f, list(zip(lb, ub)), x0=x0, vectorized=True,
                                     updating="deferred", maxiter=maxiter,
                                     popsize=spec.popsize, seed=spec.seed, tol=1e-3,
                                     polish=False, callback=cb)
        say(float(res.fun), final=True)
        nit = int(res.nit)
    else:
        from scipy.optimize import minimize

        def run(start: np.ndarray):
            # a simplex of +-0.3 decades about the start (inside the box)
            simplex = [start] + [np.clip(start + 0.3 * np.eye(len(keys))[i]
                                         * (1 if start[i] + 0.3 <= ub[i] else -1), lb, ub)
                                 for i in range(len(keys))]
            return minimize(lambda x: float(f(x[:, None])[0]), start, method="Nelder-Mead",
                            bounds=list(zip(lb, ub)), callback=cb,
                            options={"maxfev": 10 * maxiter, "xatol": 0.005, "fatol": 1e-3,
                                     "initial_simplex": np.array(simplex)})

        # the first round: a run from each width of the boundary layer (LAYER_STARTS); each
        # next round one run from the best point so far, with a fresh simplex (Nelder-Mead's
        # own shrinks)
        layer = np.array([k in ("eta", "delta") for k in keys], dtype=float)
        # (clipped into the box; a factor whose start clips onto an earlier one's is run once)
        firsts: list[tuple[float, np.ndarray]] = []
        for fac in spec.layer_starts:
            s0 = np.clip(x0 - math.log10(fac) * layer, lb, ub)
            if not any(np.array_equal(s0, s1) for _, s1 in firsts):
                firsts.append((fac, s0))
        res, nit = None, 0
        for rnd in range(spec.starts):
            for fac, start in (firsts if rnd == 0 else [(None, res.x)]):
                where = (f"nelder-mead from the layer / {fac:g}" if fac is not None
                         else f"nelder-mead round {rnd + 1}")
                r = run(start)
                say(float(r.fun), final=True)
                nit += int(r.nit)
                if res is None or r.fun < res.fun:
                    res = r
    tuned = _gains_of(res.x, base, keys)
    d1 = evaluate(spec, [tuned], cases, refs, executor)[0]
    j0, j1 = objective(spec, d0, norm), objective(spec, d1, norm)
    if j1 > j0:                       # nothing better found: keep the defaults, say so
        tuned, d1, j1 = base, d0, j0
    return {"spec": describe(spec), "cases": [_case_row(c) for c in cases],
            "default": {"gains": _gains_row(base), "J": j0, "figures": d0},
            "tuned": {"gains": _gains_row(tuned), "J": j1, "figures": d1},
            "tuned_params": tuned, "default_params": base,
            "evaluations": count[0], "iterations": nit, "seconds":
                time.perf_counter() - t0}


def verify(spec: TuneSpec, gains: list[ControllerParams], n: int, seed: int,
           executor=None) -> tuple[list[dict[str, Any]], list[list[dict[str, dict[str, float]]]]]:
    """The gain sets on n plants drawn with a new seed (none of the sample)."""
    cases = sample_plants(spec, n, seed, nominal=False)
    return [_case_row(c) for c in cases], evaluate(spec, gains, cases, None, executor)


def margins(spec: TuneSpec, cp: ControllerParams) -> dict[str, Any]:
    """robustness.py's table and delay and gain margins of cp at the spec's rate and delays."""
    return robustness(spec.preset, cp, spec.rate, spec.sensor_delay, spec.actuator_delay,
                      noise=spec.noise)


def describe(spec: TuneSpec) -> dict[str, Any]:
    u = spec.uncertainty
    return {"plant": spec.preset.name, "rate": spec.rate, "sensor_delay": spec.sensor_delay,
            "actuator_delay": spec.actuator_delay, "noise": spec.noise, "kind": spec.kind,
            "uncertainty": u.rel, "delay_uncertainty": u.delay, "gain_uncertainty": u.gain,
            "samples": spec.samples, "seed": spec.seed, "quantile": spec.quantile,
            "references": list(spec.references), "chatter_weight": spec.chatter_weight,
            "saturation_weight": spec.saturation_weight, "bounds": bounds(spec),
            "method": spec.method, "starts": spec.starts,
            "layer_starts": list(spec.layer_starts),
            "maxiter": spec.maxiter or MAXITER[spec.method], "popsize": spec.popsize}


def _case_row(c: PlantCase) -> dict[str, Any]:
    return {"factors": c.factors, "extra_sensor_delay": c.extra_delay, "seed": c.seed}


def _gains_row(cp: ControllerParams) -> dict[str, float]:
    return {k: getattr(cp, k) for k in (*TUNED_KEYS, "reach")}


def worst(figs: list[dict[str, dict[str, float]]], ref: str, key: str = "true_iae") -> float:
    return max(f[ref][key] for f in figs)


def gains_toml(cp: ControllerParams, note: str) -> str:
    """A [controller] table the daemon's config takes (check-config checks it)."""
    units = {"lambda1": "1/s", "lambda2": "1/s^2", "eta": "V", "delta": "m/s", "reach": "1/s",
             "filter_hz": "Hz"}
    lines = [f"# {line}" for line in note.splitlines()]
    lines += ["[controller]", f'kind = "{cp.kind}"']
    for k, u in units.items():
        lines.append(f'{k} = "{getattr(cp, k):.6g} {u}"')
    return "\n".join(lines) + "\n"
