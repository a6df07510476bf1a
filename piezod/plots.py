"""The paper's figure set for a run: position vs reference, error, loop, control signal."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_run"]


def plot_run(t: np.ndarray, x: np.ndarray, x_d: np.ndarray, u: np.ndarray, path: str | Path,
             title: str = "") -> Path:
    """Write a PNG with four panels; positions in um on the axes (SI in the data)."""
    try:
        import matplotlib
    except ImportError:
        raise RuntimeError("plots need matplotlib: pip install 'piezod[plot]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
