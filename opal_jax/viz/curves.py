"""Success-rate curves over seeds, the one drawing that `offline`, `online` and `curves` share.

`success_axes` opens a figure with the axes every such plot has (success in %, 0-100, x in
engineering units: 50k, 2M); `draw_seeds` adds one group of runs (each seed thin, the mean thick,
a band of +- std or of min-max); `save` writes the PNG and closes the figure.
"""

from __future__ import annotations

import os

import numpy as np


def short_steps(x: float) -> str:
    """573000 -> '573k', 2553597 -> '2.55M' (three significant digits), for legends and tables."""
    for div, unit in ((1e6, "M"), (1e3, "k")):
        if abs(x) >= div:
            return f"{x / div:.3g}{unit}"
    return f"{x:.3g}"


def success_axes(xlabel: str, title: str = "", *, size=(6, 4), title_size=9):
    """A new (figure, axes) for success % against `xlabel`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import EngFormatter

    fig, ax = plt.subplots(figsize=size)
    ax.set_xlabel(xlabel)
    ax.xaxis.set_major_formatter(EngFormatter(sep=""))  # 50k, 1M: six-digit ticks run together
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-2, 102)
    if title:
        ax.set_title(title, fontsize=title_size)
    return fig, ax


def draw_seeds(ax, x, rows, *, color: str, label: str | None, band: str = "std", seeds: bool = True,
               band_label: str | None = None, marker: str | None = None, ls: str = "-") -> tuple[np.ndarray, np.ndarray]:
    """Draw one group of runs, `rows` (S, T) success fractions at `x` (T,), in percent: each seed
    thin (if `seeds`), the mean thick, and a band of +- std (`band="std"`), min-max (`"minmax"`) or
    none. One point gets an error bar instead of a band. Returns the mean and std in percent."""
    if band not in ("std", "minmax", "none"):
        raise ValueError(f"band must be 'std', 'minmax' or 'none', got {band!r}")
    x, y = np.asarray(x, float), 100 * np.asarray(rows, float)
    if y.ndim != 2 or y.shape[1] != x.shape[0]:
        raise ValueError(f"rows must be (seeds, {x.shape[0]}) to match x, got {y.shape}")
    m, s = y.mean(0), y.std(0)
    if seeds:
        for row in y:
            ax.plot(x, row, lw=0.6, alpha=0.35, color=color)
    ax.plot(x, m, color=color, lw=2 if seeds else 1.5, ls=ls, marker=marker, ms=3, label=label)
    if band != "none":
        lo, hi = (m - s, m + s) if band == "std" else (y.min(0), y.max(0))
        if x.size == 1:  # a band needs two points
            ax.errorbar(x, m, yerr=[m - lo, hi - m], color=color, capsize=3, lw=1.2)
        else:
            ax.fill_between(x, lo, hi, color=color, alpha=0.2, label=band_label)
    return m, s


def save(fig, ax, path: str, legend_size=8) -> str:
    """Legend, tight layout, write `path` (its folder made), close the figure; returns `path`."""
    import matplotlib.pyplot as plt

    ax.grid(alpha=0.3)
    ax.legend(fontsize=legend_size, loc="best")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
