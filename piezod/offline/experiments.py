"""Section 3 of the paper rerun in simulation, beside its reported IAE (Tables 3 and 4)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from piezod.gains import default_gains
from piezod.params import PlantOptions
from piezod.offline.simulate import simulate

__all__ = ["PAPER_IAE", "run_experiments", "format_table"]

# metre-seconds; Table 3 (ramp) and Table 4 (sine)
PAPER_IAE = {
    ("ramp", "pi"): 1.9734e-6, ("ramp", "smcpe"): 8.7837e-7, ("ramp", "smcpe-pid"): 5.4097e-7,
    ("sine", "pi"): 6.0586e-6, ("sine", "smcpe"): 2.6139e-6, ("sine", "smcpe-pid"): 1.5441e-6,
}


def _cases() -> list[tuple[str, str, str, Any, str]]:
    smc = default_gains("smcpe")
    cases: list[tuple[str, str, str, Any, str]] = [
        ("hysteresis", "smcpe", "with h", smc, "ramp"),
        ("hysteresis", "smcpe", "without h", smc.with_(hysteresis_compensation=False), "ramp"),
        ("switching", "smcpe", "sat", smc, "ramp"),
    ]
    for eta in (25.0, 3.0, 0.2):
        cases.append(("switching", "smcpe", f"sgn eta={eta:g} V",
                      smc.with_(switching="sgn", eta=eta), "ramp"))
    for exp in ("ramp", "ramp-hold", "sine"):
        for kind in ("pi", "smcpe", "smcpe-pid"):
            cases.append((exp, kind, "", default_gains(kind), exp))
    return cases


def run_experiments(plant: str = "pk4fyc2", rate: float = 10000.0, noise: float = 2e-9,
                    seed: int = 0, plot_dir: str | Path | None = None,
                    options: PlantOptions | None = None, predictor: bool = True
                    ) -> list[dict[str, Any]]:
    """One row per run: experiment, controller, variant, iae (m s), metrics, paper_iae.
    options: the plant's delays etc. (told to the controller, as simulate does)."""
    rows = []
    for exp, kind, variant, cp, ref in _cases():
        r = simulate(plant, cp, ref, rate, noise=noise, seed=seed,
                     options=options or PlantOptions(), predictor=predictor)
        row: dict[str, Any] = {"experiment": exp, "controller": kind, "variant": variant,
                               "reference": ref, **r.metrics,
                               "paper_iae": PAPER_IAE.get((exp, kind)) if not variant else None}
        rows.append(row)
        if plot_dir is not None:
            from piezod.offline.plots import plot_run

            Path(plot_dir).mkdir(parents=True, exist_ok=True)
            tag = f"{exp}-{kind}" + (f"-{variant.replace(' ', '_').replace('=', '')}" if variant else "")
            tr = r.trace
            plot_run(tr.t, tr.x, tr.x_d, tr.u, Path(plot_dir) / f"{tag}.png",
                     title=f"{exp}: {kind} {variant} on {plant} at {rate:g} Hz")
    return rows


def _reduction(a: float, b: float) -> str:
    return f"{100 * (1 - a / b):5.1f} %"


def format_table(rows: list[dict[str, Any]]) -> str:
    lines = [f"{'experiment':11s} {'controller':10s} {'variant':16s} {'IAE (m s)':>11s} "
             f"{'paper':>11s} {'max|e| (um)':>11s} {'du rms (V)':>10s}"]
    for r in rows:
        paper = f"{r['paper_iae']:.4e}" if r["paper_iae"] else "-"
        lines.append(f"{r['experiment']:11s} {r['controller']:10s} {r['variant']:16s} "
                     f"{r['iae']:11.4e} {paper:>11s} {r['max_abs'] * 1e6:11.4f} {r['du_rms']:10.4f}")
    lines.append("")
    lines.append("IAE reductions (this run | paper):")
    for exp in ("ramp", "sine"):
        got = {r["controller"]: r["iae"] for r in rows if r["experiment"] == exp}
        pap = {k: PAPER_IAE[(exp, k)] for k in ("pi", "smcpe", "smcpe-pid")}
        for a, b in (("smcpe", "pi"), ("smcpe-pid", "smcpe"), ("smcpe-pid", "pi")):
            lines.append(f"  {exp:5s} {a} vs {b}: {_reduction(got[a], got[b])} | "
                         f"{_reduction(pap[a], pap[b])}")
    return "\n".join(lines)
