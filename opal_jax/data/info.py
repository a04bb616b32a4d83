"""`python -m opal_jax data info PATH [--c 10]`: what is in a dataset file, at a glance."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import warnings
from typing import Any

import numpy as np

from opal_jax.data.dataset import Dataset
from opal_jax.errors import OpalError


@dataclasses.dataclass(frozen=True)
class InfoConfig:
    path: str
    """dataset file or Minari directory"""
    c: int = 10
    """window length whose valid windows are counted"""
    bins: int = 10
    """bars in the episode-length histogram"""
    max_episode_steps: int = 1000
    """for files without timeouts: episode length D4RL assumes when inferring ends"""
    layout: str | None = None
    """force a layout: d4rl | minari | ogbench | npz (default: detect)"""
    json: bool = False
    """print the summary as JSON instead of text"""


def length_histogram(lengths: np.ndarray, bins: int = 10) -> list[tuple[int, int, int]]:
    """[(lo, hi, count)] over integer episode lengths, lo..hi inclusive, empty bins kept."""
    lo, hi = int(lengths.min()), int(lengths.max())
    if lo == hi:
        return [(lo, hi, int(lengths.size))]
    edges = np.unique(np.linspace(lo, hi + 1, min(bins, hi - lo + 1) + 1).astype(np.int64))
    counts, _ = np.histogram(lengths, bins=edges)
    return [(int(a), int(b) - 1, int(n)) for a, b, n in zip(edges[:-1], edges[1:], counts, strict=True)]


def summarize(dataset: Dataset, c: int = 10, bins: int = 10) -> dict[str, Any]:
    """Plain-Python summary of a dataset (the numbers `data info` prints)."""
    from opal_jax.data.windows import window_starts
    from opal_jax.errors import DatasetError

    lengths = dataset.episode_lengths
    try:
        n_windows = int(window_starts(dataset, c).size)
    except DatasetError:
        n_windows = 0
    try:
        n_windows_tail = int(window_starts(dataset, c, allow_terminal_tail=True).size)
    except DatasetError:
        n_windows_tail = 0
    ends_by_timeout = dataset.dones & ~dataset.terminals

    def ranges(arr: np.ndarray) -> dict[str, list[float]]:
        return {"min": arr.min(axis=0).tolist(), "max": arr.max(axis=0).tolist()}

    return {
        "source": dataset.source,
        "transitions": len(dataset),
        "episodes": dataset.num_episodes,
        "terminals": int(dataset.terminals.sum()),
        "timeouts": int(ends_by_timeout.sum()),
        "episode_length": {"min": int(lengths.min()), "max": int(lengths.max()),
                           "mean": float(lengths.mean()), "median": float(np.median(lengths))},
        "episode_length_histogram": length_histogram(lengths, bins),
        "obs_dim": dataset.obs_dim,
        "action_dim": dataset.action_dim,
        "observations": ranges(dataset.observations),
        "actions": ranges(dataset.actions),
        "action_bounds": None if dataset.action_low is None else
        {"low": dataset.action_low.tolist(), "high": dataset.action_high.tolist()},
        "rewards": {"min": float(dataset.rewards.min()), "max": float(dataset.rewards.max()),
                    "mean": float(dataset.rewards.mean()), "std": float(dataset.rewards.std()),
                    "nonzero": int(np.count_nonzero(dataset.rewards)),
                    "sum": float(dataset.rewards.sum())},
        "infos": {k: list(v.shape[1:]) for k, v in sorted(dataset.infos.items())},
        "has_next_observations": dataset.next_observations is not None,
        "c": int(c),
        "windows": n_windows,
        "windows_with_terminal_tail": n_windows_tail,
    }


def _fmt_vec(values: list[float], limit: int = 6) -> str:
    shown = ", ".join(f"{v:.3g}" for v in values[:limit])
    return f"[{shown}{', ...' if len(values) > limit else ''}]"


def format_summary(s: dict[str, Any]) -> str:
    el = s["episode_length"]
    rew = s["rewards"]
    lines = [
        f"dataset      {s['source']}",
        f"transitions  {s['transitions']}",
        f"episodes     {s['episodes']} (ending in a terminal: {s['terminals']}, "
        f"in a time-out: {s['timeouts']})",
        f"episode len  min {el['min']}  median {el['median']:g}  mean {el['mean']:.1f}  max {el['max']}",
    ]
    hist = s["episode_length_histogram"]
    peak = max(n for _, _, n in hist) or 1
    for lo, hi, n in hist:
        label = f"{lo}" if lo == hi else f"{lo}-{hi}"
        lines.append(f"  {label:>13} | {'#' * max(int(round(40 * n / peak)), 1 if n else 0):<40} {n}")
    lines += [
        f"obs dim      {s['obs_dim']}   min {_fmt_vec(s['observations']['min'])}",
        f"             {'':>{len(str(s['obs_dim']))}}   max {_fmt_vec(s['observations']['max'])}",
        f"action dim   {s['action_dim']}   min {_fmt_vec(s['actions']['min'])}",
        f"             {'':>{len(str(s['action_dim']))}}   max {_fmt_vec(s['actions']['max'])}",
    ]
    if s["action_bounds"] is not None:
        lines.append(f"action bounds  low {_fmt_vec(s['action_bounds']['low'])}  "
                     f"high {_fmt_vec(s['action_bounds']['high'])}")
    lines += [
        f"rewards      min {rew['min']:.4g}  max {rew['max']:.4g}  mean {rew['mean']:.4g}  "
        f"std {rew['std']:.4g}  nonzero {rew['nonzero']}  sum {rew['sum']:.4g}",
        f"infos        {', '.join(f'{k} {tuple(v)}' for k, v in s['infos'].items()) or '-'}",
        f"next obs     {'stored' if s['has_next_observations'] else 'derived from the next row'}",
        f"windows c={s['c']}  {s['windows']} inside one episode, "
        f"{s['windows_with_terminal_tail']} with terminal tails allowed",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m opal_jax data info",
                                     description="Summarise a dataset file.")
    parser.add_argument("path", help="dataset file (D4RL .hdf5, OGBench/plain .npz) or Minari directory")
    parser.add_argument("--c", type=int, default=InfoConfig.c, help="window length (default 10)")
    parser.add_argument("--bins", type=int, default=InfoConfig.bins, help="histogram bars")
    parser.add_argument("--max-episode-steps", type=int, default=InfoConfig.max_episode_steps,
                        help="episode length assumed when a file has no timeouts")
    parser.add_argument("--layout", choices=["d4rl", "minari", "ogbench", "npz"], default=None,
                        help="force a layout (default: detect)")
    parser.add_argument("--json", action="store_true", help="print JSON")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    cfg = InfoConfig(path=args.path, c=args.c, bins=args.bins,
                     max_episode_steps=args.max_episode_steps, layout=args.layout, json=args.json)
    from opal_jax.data.loaders import load_dataset
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            dataset = load_dataset(cfg.path, layout=cfg.layout, max_episode_steps=cfg.max_episode_steps)
        for w in caught:  # loader notes (inferred time-outs, missing rewards) without a traceback line
            print(f"warning: {w.message}", file=sys.stderr)
        summary = summarize(dataset, cfg.c, cfg.bins)
    except OpalError as err:  # the one-line form and exit code of every command (opal_jax/cli.py)
        print(f"data info: {type(err).__name__}: {err}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=1) if cfg.json else format_summary(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
