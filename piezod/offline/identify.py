"""Model identification from open-loop records (the paper's Section 2.2, without Matlab).

A record is an npz file with `t` (s), `u` (V, the voltage applied) and `x` (m, the measured
position) at a fixed rate, plus `meta` (JSON: signal, rate, source, units).

1. The cubic curve (2.2.1): the ascending and descending branches of the slowest record's
   loop, averaged on a voltage grid, fitted by numpy's polynomial least squares and checked
   strictly increasing on the drive range.
2. The dynamics and the hysteresis (2.2.2) by nonlinear least squares with scipy's
   trust-region-reflective method, residuals computed by the C batch simulator.
   - What the records can tell: eq. (1) divided by k reads
     (m/k) x'' + (b/k) x' + x = curve(u) - h, so only m/k and b/k are identifiable, not k.
     k is held at a given value (the nominal model's, or --k), and m, b follow from the ratios.
   - The parameters are log(m/k), log(b/k), alpha, q = beta + gamma and r = beta - gamma.
     The bounds q > 0, r >= 0 are the passive Bouc-Wen region (beta >= |gamma|).
   - The curve's four coefficients are refined with them, starting from step 1.
   - Several starts; the best is kept.
3. Fit quality per record (NRMSE % of the record's range, max error) and 95 % confidence
   intervals from the Jacobian at the optimum.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from piezod import core, references
from piezod.params import (Curve, Hysteresis, ModelParams, ParamError, PlantOptions,
                           load_preset)
from piezod.errors import PiezodError

__all__ = ["Record", "IdentifyError", "excite_offline", "load_record", "save_record",
           "fit_curve", "identify", "model_toml", "SIGNALS"]

SIGNALS = references.ID_SIGNALS


class IdentifyError(PiezodError, ValueError):
    """Records that cannot be identified from, and why."""


@dataclass
class Record:
    t: np.ndarray            # s
    u: np.ndarray            # V
    x: np.ndarray            # m
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def rate(self) -> float:
        return float(self.meta.get("rate_hz") or 1.0 / np.median(np.diff(self.t)))

    @property
    def name(self) -> str:
        return str(self.meta.get("signal", self.meta.get("path", "record")))


def save_record(rec: Record, path: str | Path) -> Path:
    path = Path(path)
    meta = {**rec.meta, "units": {"t": "s", "u": "V", "x": "m"}}
    np.savez(path, t=rec.t, u=rec.u, x=rec.x, meta=json.dumps(meta))
    return path if path.suffix == ".npz" else path.with_suffix(path.suffix + ".npz")


def load_record(path: str | Path) -> Record:
    """A record, checked: channels present, units SI, long enough, finite, not saturated.
    Any record piezod.records.load reads will do (excite's npz, the daemon's HDF5
    recordings, `piezod record`'s npz), if it has t (s), u (V) and x (m)."""
    from piezod.records import BadRecord, load

    path = Path(path)
    if not path.exists():
        raise IdentifyError(f"{path}: no such file")
    try:
        r = load(path)
    except BadRecord as exc:
        if exc.reason.startswith("not a record"):
            raise IdentifyError(f"{path}: not a readable npz record ({exc.reason})") from None
        raise IdentifyError(str(exc)) from None
    missing = [k for k in ("t", "u", "x") if k not in r.fields]
    if missing:
        raise IdentifyError(f"{path}: missing channel(s) {', '.join(missing)} "
                            f"(a record has t in s, u in V, x in m)")
    t, u, x = (np.asarray(r.fields[k], dtype=float) for k in ("t", "u", "x"))
    meta = dict(r.attrs) if r.layout == "columns-npz" else {"rate_hz": r.rate, **r.attrs}
    meta["path"] = str(path)
    if r.gaps:
        raise IdentifyError(f"{path}: {r.gaps} rows are missing (gaps): a record with a hole "
                            f"cannot be identified from")
    units = r.units
    for k, want in (("t", "s"), ("u", "V"), ("x", "m")):
        if units.get(k, want) != want:
            raise IdentifyError(f"{path}: channel {k} is in {units[k]!r}; records are SI ({k} in {want})")
    rec = Record(t, u, x, meta)
    check_record(rec, str(path))
    return rec


def check_record(rec: Record, where: str) -> None:
    n = len(rec.t)
    if not (len(rec.u) == n and len(rec.x) == n):
        raise IdentifyError(f"{where}: channels of different lengths (t {n}, u {len(rec.u)}, x {len(rec.x)})")
    if n < 1000:
        raise IdentifyError(f"{where}: {n} samples is too short (at least 1000, e.g. 1 s at 1 kHz)")
    for k, a in (("t", rec.t), ("u", rec.u), ("x", rec.x)):
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            raise IdentifyError(f"{where}: {k} is not finite at sample {bad[0]}")
    dt = np.diff(rec.t)
    if not (np.all(dt > 0) and np.ptp(dt) <= 1e-6 * np.median(dt) + 1e-12):
        raise IdentifyError(f"{where}: t is not sampled at a fixed rate")
    if np.ptp(rec.u) < 10.0:
        raise IdentifyError(f"{where}: the voltage spans only {np.ptp(rec.u):.3g} V: no excitation")
    if np.ptp(rec.x) < 1e-7:
        raise IdentifyError(f"{where}: the position spans only {np.ptp(rec.x) * 1e9:.3g} nm: "
                            f"constant, or not connected")
    # a saturated sensor shows as a flat run at its extreme
    for end in (rec.x.max(), rec.x.min()):
        run = _longest_run(np.abs(rec.x - end) < 1e-12)
        if run > 0.05 * n:
            raise IdentifyError(f"{where}: x sits at {end * 1e6:.4g} um for {run} samples "
                                f"({100 * run / n:.0f} %): the sensor is saturated there")


def _longest_run(mask: np.ndarray) -> int:
    if not mask.any():
        return 0
    d = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    return int((ends - starts).max())


# ---------------------------------------------------------------- excitation

def excite_offline(plant: str, signal: str, rate: float = 1000.0, noise: float = 2e-9,
                   seed: int = 0) -> Record:
    """The paper's open-loop signal (2.2.3) applied to a simulated plant by the C core."""
    if signal not in SIGNALS:
        raise IdentifyError(f"signal {signal!r} is not one of {', '.join(SIGNALS)}")
    preset = load_preset(plant)
    ref = references.make(SIGNALS[signal])
    n = int(round(ref.duration * rate))
    t = np.arange(n) / rate
    u = ref.volts(t)[0]
    x0 = core.curve_eval(preset.plant.curve, float(u[0]))
    pl = core.Plant(preset.plant, PlantOptions(noise_rms=noise), rate, x0=x0, seed=seed)
    xm, _, _ = core.run_open_loop(pl, u)
    return Record(t, u, xm, {"signal": signal, "rate_hz": rate, "source": "offline",
                             "plant": preset.name, "noise_m": noise, "seed": seed})


# ---------------------------------------------------------------- the curve

def fit_curve(rec: Record, u_min: float = 0.0, u_max: float = 150.0) -> Curve:
    """Cubic through the average of the loop's ascending and descending branches (2.2.1)."""
    du = np.gradient(rec.u)
    grid = np.linspace(max(u_min, rec.u.min()) + 2.0, min(u_max, rec.u.max()) - 2.0, 100)
    branches = []
    for sign in (1, -1):
        sel = du * sign > 1e-9
        if sel.sum() < 50:
            raise IdentifyError(f"{rec.name}: no {'ascending' if sign > 0 else 'descending'} "
                                f"branch to fit the curve on")
        uu, xx = rec.u[sel], rec.x[sel]
        order = np.argsort(uu)
        # bin means on the grid (several passes average out)
        idx = np.clip(np.searchsorted(grid, uu[order]), 0, len(grid) - 1)
        cnt = np.bincount(idx, None, len(grid))
        ok = cnt > 0
        mu = np.bincount(idx, uu[order], len(grid))[ok] / cnt[ok]     # bin means of u and x
        mx = np.bincount(idx, xx[order], len(grid))[ok] / cnt[ok]
        branches.append(np.interp(grid, mu, mx))
    avg = 0.5 * (branches[0] + branches[1])
    p = np.polynomial.polynomial.Polynomial.fit(grid, avg, 3).convert().coef
    c = Curve(p1=float(p[3]), p2=float(p[2]), p3=float(p[1]), p4=float(p[0]),
              u_min=u_min, u_max=u_max)
    try:
        c.validate()
    except ParamError as exc:
        raise IdentifyError(f"the fitted curve is not strictly increasing on {u_min:g}-"
                            f"{u_max:g} V ({exc})") from None
    return c


# ---------------------------------------------------------------- the fit

NAMES = ("m/k", "b/k", "alpha", "beta", "gamma", "p1", "p2", "p3", "p4")
UNITS = {"m/k": "s^2", "b/k": "s", "alpha": "1", "beta": "1/V", "gamma": "1/V",
         "p1": "m/V^3", "p2": "m/V^2", "p3": "m/V", "p4": "m"}


def _model(theta: np.ndarray, k: float, d: float, curve0: Curve,
           refine_curve: bool = True) -> ModelParams:
    lt2, lt1, alpha, q, r = theta[:5]
    c = curve0
    if refine_curve:
        s = _curve_scales(curve0)
        p = theta[5:9] * s
        c = Curve(p1=p[0], p2=p[1], p3=p[2], p4=p[3], u_min=curve0.u_min, u_max=curve0.u_max)
    return ModelParams(name="identified", m=math.exp(lt2) * k, b=math.exp(lt1) * k, k=k,
                       curve=c, hysteresis=Hysteresis(alpha=alpha, beta=0.5 * (q + r),
                                                      gamma=0.5 * (q - r), n=1.0, d=d))


def _curve_scales(c: Curve) -> np.ndarray:
    """Each coefficient's size over the drive range, so the fit sees numbers near 1."""
    um = c.u_max
    return np.array([1e-6 / um ** 3, 1e-6 / um ** 2, 1e-6 / um, 1e-6])


def _simulate(model: ModelParams, rec: Record, h0: float = 0.0) -> np.ndarray:
    """The model's response to the record's voltages from rest, with h = h0 (m) at the start:
    what came before a record (a real device's history) leaves h unknown there."""
    pl = core.Plant(model, PlantOptions(), rec.rate, x0=core.curve_eval(model.curve, float(rec.u[0])))
    if h0:
        pl.struct.h = h0
        pl.struct.x -= h0
    _, xt, _ = core.run_open_loop(pl, rec.u)
    return xt


def nrmse_pct(x: np.ndarray, xs: np.ndarray) -> float:
    return float(100.0 * np.sqrt(np.mean((xs - x) ** 2)) / np.ptp(x))


@dataclass
class Fit:
    model: ModelParams
    parameters: dict[str, dict[str, float]]     # value, ci95, unit
    fit: dict[str, dict[str, float]]            # per record: nrmse_pct, max_abs_m
    verify: dict[str, dict[str, float]]
    seconds: float
    notes: list[str]
    curve0: Curve

    def summary(self) -> dict[str, Any]:
        def mean(d):
            return float(np.mean([v["nrmse_pct"] for v in d.values()])) if d else None
        return {"parameters": self.parameters,
                "fit": {"nrmse_pct": mean(self.fit), "records": self.fit},
                "verify": {"nrmse_pct": mean(self.verify), "records": self.verify},
                "seconds": self.seconds, "notes": self.notes}


def identify(records: list[Record], verify: list[Record] | None = None, k: float | None = None,
             d: float = references.D_LINEAR, starts: int = 3, refine_curve: bool = True,
             progress: Callable[[str], None] | None = None, seed: int = 0,
             passive: bool = True) -> Fit:
    """Fit the model to `records`; report its quality on them and on `verify`."""
    from scipy.optimize import least_squares

    if not records:
        raise IdentifyError("no records to identify from")
    t_start = time.perf_counter()
    say = progress or (lambda s: None)
    nominal = load_preset("paper").model
    k = float(k if k is not None else nominal.k)
    if not (k > 0 and math.isfinite(k)):
        raise IdentifyError(f"k must be a positive stiffness in N/m (got {k})")
    slow = min(records, key=lambda r: np.max(np.abs(np.gradient(r.u) * r.rate)))
    curve0 = fit_curve(slow)
    say(f"curve from the loop average of {slow.name}: "
        f"p1..p4 = {curve0.p1:.4g}, {curve0.p2:.4g}, {curve0.p3:.4g}, {curve0.p4:.4g}")
    # decimate each record to at most ~3000 residual points: the C simulation runs at the
    # record's rate, the residuals need not all be kept
    w = [slice(None, None, max(1, len(r.t) // 3000)) for r in records]
    scale = max(float(np.ptp(r.x)) for r in records)
    n_fixed = 5 + (4 if refine_curve else 0)

    def resid(theta: np.ndarray) -> np.ndarray:
        # no model check here: the C plant refuses only what it cannot integrate (a curve
        # that is not increasing); the loop-monotonic condition is checked on the result
        try:
            m = _model(theta, k, d, curve0, refine_curve)
            h0 = theta[n_fixed:] * 1e-6
            out = [(_simulate(m, r, h) - r.x)[s] / scale for r, s, h in zip(records, w, h0)]
        except (ParamError, ValueError, RuntimeError):
            return np.full(sum(len(r.t[s]) for r, s in zip(records, w)), 10.0)
        return np.concatenate(out)

    # passive Bouc-Wen (beta >= |gamma|): r >= 0; otherwise only beta + gamma > 0 and beta >= 0
    lo = [math.log(1e-6), math.log(1e-4), 0.0, 1e-4, 0.0 if passive else -1.0]
    hi = [math.log(1.0), math.log(10.0), 1.5, 1.0, 1.0]
    rng = np.random.default_rng(seed)
    base = np.array([math.log(nominal.m / nominal.k), math.log(nominal.b / nominal.k),
                     0.3, 0.04, 0.0])
    cands = [base] + [np.array([base[0] + rng.normal(0, 0.7), base[1] + rng.normal(0, 0.7),
                                rng.uniform(0.05, 1.0), 10 ** rng.uniform(-2.5, -0.7),
                                rng.uniform(0, 0.02)]) for _ in range(max(0, starts - 1))]
    c0 = np.array([curve0.p1, curve0.p2, curve0.p3, curve0.p4]) / _curve_scales(curve0)
    # and each record's initial h, in um (what came before a record is unknown)
    lo_all = lo + ([-np.inf] * 4 if refine_curve else []) + [-10.0] * len(records)
    hi_all = hi + ([np.inf] * 4 if refine_curve else []) + [10.0] * len(records)
    best = None
    for i, th0 in enumerate(cands):
        th0 = np.clip(th0, np.array(lo) + 1e-9, np.array(hi) - 1e-9)
        th0[4] = min(th0[4], th0[3]) if passive else th0[4]
        if refine_curve:                    # the curve's coefficients fit with the rest
            th0 = np.concatenate([th0, c0])
        th0 = np.concatenate([th0, [np.clip(_rest_h(curve0, r) * 1e6, -9.9, 9.9) for r in records]])
        r = least_squares(resid, th0, bounds=(lo_all, hi_all), method="trf", x_scale="jac",
                          diff_step=1e-4, max_nfev=300)
        say(f"start {i + 1}/{len(cands)}: cost {r.cost:.4g} after {r.nfev} evaluations")
        if best is None or r.cost < best.cost:
            best = r
    assert best is not None
    theta = best.x
    model = _model(theta, k, d, curve0, refine_curve)
    h0_fit = theta[n_fixed:] * 1e-6
    params = _parameters(best, model, k, curve0, refine_curve)
    fit = {r.name: _quality(model, r, h) for r, h in zip(records, h0_fit)}
    ver = {r.name: _quality(model, r) for r in (verify or [])}
    notes = [f"k is not identifiable from position records (only m/k and b/k are): held at "
             f"{k:g} N/m; m and b follow from the ratios"]
    return Fit(model=model, parameters=params, fit=fit, verify=ver,
               seconds=time.perf_counter() - t_start, notes=notes, curve0=curve0)


def _parameters(best: Any, model: ModelParams, k: float, curve0: Curve,
                refine_curve: bool) -> dict[str, dict[str, Any]]:
    """The fitted physical parameters with their 95 % intervals, from the least-squares
    result `best` (its Jacobian) by the delta method."""
    # 95 % intervals from the Jacobian: cov = s^2 (J^T J)^-1 in the fitted coordinates
    J = best.jac
    dof = max(1, J.shape[0] - J.shape[1])
    s2 = 2.0 * best.cost / dof
    try:
        cov = np.linalg.pinv(J.T @ J) * s2
    except np.linalg.LinAlgError:
        cov = np.full((len(best.x), len(best.x)), np.nan)
    sd = np.sqrt(np.abs(np.diag(cov)))
    # to the physical parameters (delta method)
    hy = model.hysteresis
    vals = {"m/k": model.m / k, "b/k": model.b / k, "alpha": hy.alpha, "beta": hy.beta,
            "gamma": hy.gamma}
    # beta = (q + r)/2, gamma = (q - r)/2: their variances carry the covariance of q and r
    vq, vr, cqr = cov[3, 3], cov[4, 4], cov[3, 4]
    sds = {"m/k": vals["m/k"] * sd[0], "b/k": vals["b/k"] * sd[1], "alpha": sd[2],
           "beta": 0.5 * math.sqrt(abs(vq + vr + 2 * cqr)),
           "gamma": 0.5 * math.sqrt(abs(vq + vr - 2 * cqr))}
    sc = _curve_scales(curve0)
    for j, name in enumerate(("p1", "p2", "p3", "p4")):
        vals[name] = getattr(model.curve, name)
        sds[name] = sd[5 + j] * sc[j] if refine_curve else float("nan")
    params = {n: {"value": float(vals[n]), "ci95": float(1.96 * sds[n]), "unit": UNITS[n]}
              for n in NAMES}
    params.update({"m": {"value": model.m, "ci95": 1.96 * sds["m/k"] * k, "unit": "kg"},
                   "b": {"value": model.b, "ci95": 1.96 * sds["b/k"] * k, "unit": "N s/m"},
                   "k": {"value": k, "ci95": float("nan"), "unit": "N/m"}})
    return params

def _rest_h(curve: Curve, rec: Record) -> float:
    """The h (m) that puts a plant at rest at the record's first sample: curve(u0) - x0,
    from the first 10 ms (the start of every signal is at rest)."""
    n = max(1, int(0.01 * rec.rate))
    return float(curve(float(rec.u[0])) - np.mean(rec.x[:n]))


def _quality(model: ModelParams, rec: Record, h0: float | None = None) -> dict[str, float]:
    """NRMSE and max error of the model on a record; a verification record's unknown
    initial h (the only thing not taken from the fit) is fitted alone."""
    if h0 is None:
        from scipy.optimize import least_squares

        g = float(np.clip(_rest_h(model.curve, rec) * 1e6, -9.9, 9.9))
        r = least_squares(lambda v: _simulate(model, rec, v[0] * 1e-6)[::10] - rec.x[::10],
                          [g], bounds=([-10.0], [10.0]), method="trf", diff_step=1e-3)
        h0 = float(r.x[0]) * 1e-6
    xs = _simulate(model, rec, h0)
    return {"nrmse_pct": nrmse_pct(rec.x, xs), "max_abs_m": float(np.max(np.abs(xs - rec.x))),
            "h0_m": float(h0)}


def model_toml(model: ModelParams, fit: Fit | None = None) -> str:
    """A model file the daemon and `piezod simulate --plant FILE` load directly."""
    c, h = model.curve, model.hysteresis
    desc = "Identified by piezod identify."
    if fit is not None:
        s = fit.summary()
        desc += (f" Fit NRMSE {s['fit']['nrmse_pct']:.3g} %"
                 + (f", verification NRMSE {s['verify']['nrmse_pct']:.3g} %"
                    if s["verify"]["nrmse_pct"] is not None else "")
                 + f". {fit.notes[0]}.")
    return f'''description = """{desc}"""

[plant]
m = "{model.m:.8g} kg"
b = "{model.b:.8g} N s/m"
k = "{model.k:.8g} N/m"

[plant.curve]
p1 = "{c.p1:.8g} m/V^3"
p2 = "{c.p2:.8g} m/V^2"
p3 = "{c.p3:.8g} m/V"
p4 = "{c.p4:.8g} m"
u_min = "{c.u_min:g} V"
u_max = "{c.u_max:g} V"

[plant.hysteresis]
n = 1
alpha = {h.alpha:.8g}
beta = "{h.beta:.8g} 1/V"
gamma = "{h.gamma:.8g} 1/V"
d = "{h.d:.8g} m/V"
'''
