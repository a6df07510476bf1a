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


# Section 3.1's variants: h left out; the paper's law (h along the applied voltage, in the
# solve); h along the model's inverse of the reference (the default; docs/controller.md)
HYSTERESIS_VARIANTS = {"without h": {"hysteresis_compensation": False},
                       "with h (law)": {"hysteresis_mode": "law"},
                       "with h (ref)": {"hysteresis_mode": "reference"}}


def _cases() -> list[tuple[str, str, str, Any, str]]:
    smc = default_gains("smcpe")
    cases: list[tuple[str, str, str, Any, str]] = []
    # 3.1 is SMCPE on the ramp; SMCPE-PID on the sine beside it
    for kind, ref in (("smcpe", "ramp"), ("smcpe-pid", "sine")):
        for variant, kw in HYSTERESIS_VARIANTS.items():
            cases.append(("hysteresis", kind, variant, default_gains(kind).with_(**kw), ref))
    cases.append(("switching", "smcpe", "sat", smc, "ramp"))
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


def format_hysteresis(rows: list[dict[str, Any]]) -> str:
    """Section 3.1 side by side: IAE and du RMS without h, with the law's h, with the
    reference's h, and each compensation's IAE against none."""
    hy = [r for r in rows if r["experiment"] == "hysteresis"]
    names = list(HYSTERESIS_VARIANTS)
    head = "".join(f" {n + ' IAE':>17s}" for n in names)
    lines = ["Section 3.1, hysteresis compensation (IAE m s; du RMS V per tick):",
             f"  {'controller':10s} {'ref':5s}{head}   law/none  ref/none"]
    for kind in dict.fromkeys(r["controller"] for r in hy):
        got = {r["variant"]: r for r in hy if r["controller"] == kind}
        cells = "".join(f" {got[n]['iae']:10.4e} {got[n]['du_rms']:6.3f}" for n in names)
        none = got["without h"]["iae"]
        lines.append(f"  {kind:10s} {got[names[0]]['reference']:5s}{cells}   "
                     f"{got['with h (law)']['iae'] / none:8.3f}  {got['with h (ref)']['iae'] / none:8.3f}")
    worse = [f"{r['controller']} {r['variant']} ({100 * (r['iae'] / none_of[r['controller']] - 1):+.1f} %)"
             for r in hy for none_of in [{q["controller"]: q["iae"] for q in hy
                                          if q["variant"] == "without h"}]
             if r["variant"] != "without h" and r["iae"] > none_of[r["controller"]]]
    lines.append("  compensation worse than none here: " + ", ".join(worse) if worse else
                 "  every compensation here is at least as good as none")
    lines.append("  (why: docs/controller.md, \"Hysteresis compensation\": the law's h counts the "
                 "last tick's switching term as a move of h and raises the inverse's gain; the "
                 "reference's h does neither but cannot follow a Bouc-Wen plant whose loop the "
                 "command's noise erodes)")
    return "\n".join(lines)


def format_table(rows: list[dict[str, Any]]) -> str:
    lines = [f"{'experiment':11s} {'controller':10s} {'variant':16s} {'IAE (m s)':>11s} "
             f"{'paper':>11s} {'max|e| (um)':>11s} {'du rms (V)':>10s}"]
    for r in rows:
        paper = f"{r['paper_iae']:.4e}" if r["paper_iae"] else "-"
        lines.append(f"{r['experiment']:11s} {r['controller']:10s} {r['variant']:16s} "
                     f"{r['iae']:11.4e} {paper:>11s} {r['max_abs'] * 1e6:11.4f} {r['du_rms']:10.4f}")
    lines.append("")
    lines.append(format_hysteresis(rows))
    lines.append("")
    lines.append("IAE reductions (this run | paper):")
    for exp in ("ramp", "sine"):
        got = {r["controller"]: r["iae"] for r in rows if r["experiment"] == exp}
        pap = {k: PAPER_IAE[(exp, k)] for k in ("pi", "smcpe", "smcpe-pid")}
        for a, b in (("smcpe", "pi"), ("smcpe-pid", "smcpe"), ("smcpe-pid", "pi")):
            lines.append(f"  {exp:5s} {a} vs {b}: {_reduction(got[a], got[b])} | "
                         f"{_reduction(pap[a], pap[b])}")
    return "\n".join(lines)
