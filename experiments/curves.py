"""`python -m opal_jax curves FILE [FILE ...] --out PNG`: the success curves of several results
files on one plot, e.g. CQL+OPAL against flat CQL trained on one draw of the data.

Each file is one line: the mean over its seeds against its own evaluation points, with +- std
shaded and each seed drawn thin, so runs that stopped at different budgets still share the
axes. The x axis is each file's `curves.step`, in the unit its `curves.x` names: environment
steps for online RL (`"x": "env_steps"`, the mean over seeds), updates otherwise (offline RL,
imitation); files of the two kinds do not mix. The label
of a line is the file's tag, or `--labels` in file order. Prints one line per file (label, the
last point's mean +- std, its step).
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass

import numpy as np

from opal_jax.errors import ConfigError


@dataclass(frozen=True)
class Curve:
    label: str
    x: np.ndarray  # (T,) updates or environment steps
    success: np.ndarray  # (S, T) success rate in [0, 1] per seed
    x_unit: str  # "updates" or "env_steps" (the file's curves.x)

    @property
    def mean(self) -> np.ndarray:
        return self.success.mean(0)

    @property
    def std(self) -> np.ndarray:
        return self.success.std(0)  # over seeds, as the results files' final_success_std


def load_curve(path: str, label: str | None = None) -> Curve:
    """One results file's curve: `curves.step` against `curves.success` (seeds x points)."""
    try:
        with open(path) as f:
            r = json.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such results file") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path}: not a JSON results file ({e})") from None
    curves = r.get("curves") if isinstance(r, dict) else None
    if not isinstance(curves, dict) or "success" not in curves:
        raise ConfigError(f"{path}: no 'curves' with 'success' (a results file of offline, imitation or online)")
    unit = curves.get("x", "updates")  # online files: step = mean env steps, x = "env_steps"
    if "step" not in curves:
        raise ConfigError(f"{path}: its curves have no 'step'")
    x = np.asarray(curves["step"], float)
    try:
        success = np.asarray(curves["success"], float)
    except ValueError:
        raise ConfigError(f"{path}: 'success' rows differ in length (one row per seed, one value per point)") from None
    if success.ndim == 1:
        success = success[None]
    if x.ndim != 1 or x.size == 0:
        raise ConfigError(f"{path}: 'step' must be a non-empty list of numbers, got shape {x.shape}")
    if success.ndim != 2 or success.shape[1] != x.size:
        raise ConfigError(f"{path}: 'success' has shape {success.shape}; expected (seeds, {x.size}), "
                          "one value per point of 'step'")
    bad = np.argwhere(~np.isfinite(success))
    if bad.size:
        s, t = bad[0]
        raise ConfigError(f"{path}: 'success' is not finite at seed row {s}, point {t} (step {x[t]:g})")
    if not np.isfinite(x).all() or np.any(np.diff(x) <= 0):
        raise ConfigError(f"{path}: 'step' must increase strictly")
    name = label or r.get("tag") or os.path.splitext(os.path.basename(path))[0]
    return Curve(str(name), x, success, str(unit))


def load_curves(paths: list[str], labels: list[str] | None = None) -> list[Curve]:
    if not paths:
        raise ConfigError("give at least one results file")
    if labels is not None and len(labels) != len(paths):
        raise ConfigError(f"--labels has {len(labels)} names for {len(paths)} files")
    curves = [load_curve(p, None if labels is None else labels[i]) for i, p in enumerate(paths)]
    if len({c.x_unit for c in curves}) > 1:
        online = [p for p, c in zip(paths, curves, strict=True) if c.x_unit == "env_steps"]
        raise ConfigError(f"the files mix environment steps (online RL: {', '.join(online)}) with "
                          "updates: plot them apart")
    return curves


def _unit(c: Curve) -> str:
    return "environment steps" if c.x_unit == "env_steps" else "updates"


def plot(curves: list[Curve], path: str, title: str = "") -> str:
    from opal_jax.viz.curves import draw_seeds, save, short_steps, success_axes

    fig, ax = success_axes(_unit(curves[0]), title)
    for i, c in enumerate(curves):
        m = 100 * c.mean
        draw_seeds(ax, c.x, c.success, color=f"C{i % 10}", marker="o",
                   label=f"{c.label} ({c.success.shape[0]} seeds; {m[-1]:.1f} % at {short_steps(c.x[-1])})")
    return save(fig, ax, path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m opal_jax curves", description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="+", help="results files (results/<env>/<tag>.json)")
    ap.add_argument("--out", required=True, help="the PNG to write")
    ap.add_argument("--labels", default=None, help="comma-separated line labels, in file order (default: each file's tag)")
    ap.add_argument("--title", default="", help="plot title")
    a = ap.parse_args(argv)
    if not a.out.lower().endswith(".png"):
        raise ConfigError(f"--out {a.out}: give a .png path")
    curves = load_curves(a.files, None if a.labels is None else [s.strip() for s in a.labels.split(",")])
    for c in curves:
        print(f"{c.label}: {100 * c.mean[-1]:.1f} +- {100 * c.std[-1]:.1f} % at {c.x[-1]:.0f} {_unit(c)} "
              f"({c.success.shape[0]} seeds)")
    print(f"wrote {plot(curves, a.out, a.title)}")
    return 0
