"""`piezod bench identify`: parameter recovery on synthetic records, the time it takes, and
the closed-loop check of the identified model."""

from __future__ import annotations

import dataclasses
import time
from typing import Any

from piezod.offline.identify import NAMES, excite_offline, identify
from piezod.params import load_preset
from piezod.offline.simulate import simulate

__all__ = ["bench_identify"]

ID_SIGNALS = ("ramp", "sine", "stepped-sine")
VERIFY = ("verify-ramp", "verify-sine")


def _truth(plant) -> dict[str, float]:
    h, c = plant.hysteresis, plant.curve
    return {"m/k": plant.m / plant.k, "b/k": plant.b / plant.k, "alpha": h.alpha,
            "beta": h.beta, "gamma": h.gamma, "p1": c.p1, "p2": c.p2, "p3": c.p3, "p4": c.p4}


def recovery(preset: str, rate: float = 1000.0, noise: float = 2e-9, passive: bool = True,
             starts: int = 3) -> dict[str, Any]:
    true = load_preset(preset).plant
    recs = [excite_offline(preset, s, rate, noise, seed=i) for i, s in enumerate(ID_SIGNALS)]
    ver = [excite_offline(preset, s, rate, noise, seed=10 + i) for i, s in enumerate(VERIFY)]
    t0 = time.perf_counter()
    fit = identify(recs, ver, k=true.k, starts=starts, passive=passive)
    seconds = time.perf_counter() - t0
    truth = _truth(true)
    err = {n: 100.0 * (fit.parameters[n]["value"] - v) / v for n, v in truth.items()}
    s = fit.summary()
    return {"preset": preset, "passive": passive, "seconds": seconds, "error_pct": err,
            "max_error_pct": max(abs(e) for e in err.values()),
            "fit_nrmse_pct": s["fit"]["nrmse_pct"], "verify_nrmse_pct": s["verify"]["nrmse_pct"],
            "fit": fit}


def closed_loop(fit, rate: float, noise: float = 2e-9) -> dict[str, float]:
    """SMCPE-PID on the pk4fyc2 plant, the paper's sine: nominal model vs identified."""
    pre = load_preset("pk4fyc2")
    ident = dataclasses.replace(pre, model=fit.model)
    nom = simulate(pre, "smcpe-pid", "sine", rate, noise=noise).metrics["iae"]
    idn = simulate(ident, "smcpe-pid", "sine", rate, noise=noise).metrics["iae"]
    return {"rate_hz": rate, "iae_nominal": nom, "iae_identified": idn, "ratio": idn / nom}


def bench_identify() -> dict[str, Any]:
    pk = recovery("pk4fyc2")
    pa = recovery("paper")
    pa_np = recovery("paper", passive=False)
    cl = [closed_loop(pk["fit"], r) for r in (1000.0, 10000.0)]
    strip = lambda d: {k: v for k, v in d.items() if k != "fit"}   # noqa: E731
    return {"pk4fyc2": strip(pk), "paper_passive": strip(pa), "paper_non_passive": strip(pa_np),
            "closed_loop": cl, "parameters": list(NAMES)}
