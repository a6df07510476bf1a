"""The paper's figure set for a run: position vs reference, error, loop, control signal."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_run", "plot_identification"]


def _plt():
    try:
        import matplotlib
    except ImportError:
        raise RuntimeError("plots need matplotlib: pip install 'piezod[plot]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_identification(fit, records, verify, out_dir: str | Path) -> list[Path]:
    """Figure 3 style: measured and modelled loops for the identification and verification
    records; Figure 2 style: the fitted curve against the loop average."""
    from piezod.offline.identify import _simulate

    plt = _plt()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    um = 1e6
    paths = []
    for kind, recs in (("identification", records), ("verification", verify)):
        if not recs:
            continue
        fig, axes = plt.subplots(1, len(recs), figsize=(5 * len(recs), 4.2), squeeze=False,
                                 constrained_layout=True)
        for a, r in zip(axes[0], recs):
            q = fit.fit.get(r.name) or fit.verify.get(r.name) or {}
            xs = _simulate(fit.model, r, q.get("h0_m", 0.0))
            a.plot(r.u, r.x * um, lw=1.6, label="measured")
            a.plot(r.u, xs * um, "--", lw=1, label="model")
            a.set(xlabel="voltage (V)", ylabel="position (µm)",
                  title=f"{r.name}: NRMSE {q.get('nrmse_pct', float('nan')):.3g} %")
            a.grid(alpha=0.3)
            a.legend()
        p = out / f"{kind}-loops.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    fig, a = plt.subplots(figsize=(6, 4.2), constrained_layout=True)
    u = np.linspace(fit.model.curve.u_min, fit.model.curve.u_max, 300)
    slow = records[0]
    a.plot(slow.u, slow.x * um, lw=0.6, color="0.6", label=f"{slow.name} (measured)")
    a.plot(u, fit.curve0(u) * um, "k:", label="loop average fit (2.2.1)")
    a.plot(u, fit.model.curve(u) * um, lw=1.4, label="identified curve")
    a.set(xlabel="voltage (V)", ylabel="position (µm)", title="voltage–displacement curve")
    a.grid(alpha=0.3)
    a.legend()
    p = out / "curve.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


def plot_run(t: np.ndarray, x: np.ndarray, x_d: np.ndarray, u: np.ndarray, path: str | Path,
             title: str = "") -> Path:
    """Write a PNG with four panels; positions in um on the axes (SI in the data)."""
    plt = _plt()

    fig, ax = plt.subplots(2, 2, figsize=(11, 7), constrained_layout=True)
    um = 1e6
    ax[0, 0].plot(t, x_d * um, "k--", lw=1, label="reference")
    ax[0, 0].plot(t, x * um, lw=1, label="position")
    ax[0, 0].set(xlabel="time (s)", ylabel="position (µm)", title="(a) position")
    ax[0, 0].legend()
    ax[0, 1].plot(t, (x - x_d) * um, lw=0.8)
    ax[0, 1].set(xlabel="time (s)", ylabel="error (µm)", title="(b) position error")
    ax[1, 0].plot(x_d * um, x * um, lw=0.8)
    ax[1, 0].set(xlabel="reference (µm)", ylabel="position (µm)", title="(c) position–reference")
    ax[1, 1].plot(t, u, lw=0.8)
    ax[1, 1].set(xlabel="time (s)", ylabel="voltage (V)", title="(d) control signal")
    for a in ax.flat:
        a.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
