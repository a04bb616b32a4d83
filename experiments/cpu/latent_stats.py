"""Spread of a set of primitives' latents over a dataset's windows (CPU, ~2 min for 20 000):
    python -m experiments.cpu.latent_stats PRIMITIVES_DIR DATASET [--windows N] [--out FILE.json]
Per dimension: the encoder's posterior means (mean, std, quantiles of |mu|), the posterior and
prior standard deviations, and |mu - prior mean| / prior std. The CQL+OPAL task policy's default
box is the 99.9 % quantile of |mu| over all dimensions (experiments/offline.relabel_all); this
shows how much of that box the data's latents fill (docs/notes/offline.md, "A BC term").
`--by-flips` (AntMaze data) splits the windows at their episode's first upside-down state: wholly
before it, running into it, and starting at or after it. `offline --flip-terminal` drops the
last kind and masks the second's tails (docs/notes/offline.md, "Flips as terminals")."""

from __future__ import annotations

import argparse

import jax
import numpy as np

from opal_jax.data.loaders import load_dataset
from opal_jax.data.windows import all_windows, window_starts
from opal_jax.envs.antmaze import flip_rows
from opal_jax.primitives import Primitives
from opal_jax.train.logging import report_json


def _split_by_flips(mu: np.ndarray, first_row_flipped: np.ndarray, last_row_flipped: np.ndarray,
                    beyond: float) -> dict:
    """The box quantile and the share of |mu| beyond `beyond` in three parts of the windows:
    wholly before the episode's first flip, running into it, and starting at or after it."""
    big = np.abs(mu) > beyond
    part = lambda m: {"windows": int(m.sum()),  # noqa: E731
                      "abs_posterior_mean_q0.999_all_dims": round(float(np.quantile(np.abs(mu[m]), 0.999)), 3)
                      if m.any() else None,
                      f"fraction_abs_beyond_{beyond:g}": round(float(big[m].mean()), 6) if m.any() else None,
                      f"share_of_all_abs_beyond_{beyond:g}": round(float(big[m].sum() / max(big.sum(), 1)), 4)}
    return {"upright": part(~last_row_flipped), "into_flip": part(last_row_flipped & ~first_row_flipped),
            "after_flip": part(first_row_flipped)}


def latent_stats(prim: Primitives, dataset, num_windows: int = 20_000, seed: int = 0, chunk: int = 2_000,
                 by_flips: bool = False, beyond: float = 3.0) -> dict:
    # rows at or after the episode's first flip (its error before the encoder runs)
    after_flip = flip_rows(dataset, "--by-flips") if by_flips else None
    starts = window_starts(dataset, prim.c)
    rng = np.random.default_rng(seed)
    starts = np.sort(rng.choice(starts, min(num_windows, starts.size), replace=False))
    w = all_windows(dataset, prim.c, starts=starts)
    # the primitives an argument, not constants folded into the program (slow to compile)
    enc, pri = jax.jit(lambda p, o, a: p.encode(o, a)), jax.jit(lambda p, s: p.prior(s))
    mu, sd = [], []
    for i in range(0, starts.size, chunk):
        m, ls = enc(prim, w.observations[i:i + chunk], w.actions[i:i + chunk])
        mu.append(np.asarray(m))
        sd.append(np.exp(np.asarray(ls)))
    mu, sd = np.concatenate(mu), np.concatenate(sd)
    pm, pls = pri(prim, w.observations[:, 0])
    pm, ps = np.asarray(pm), np.exp(np.asarray(pls))
    r = lambda x: [round(float(v), 3) for v in np.atleast_1d(x)]  # noqa: E731
    extra = {}
    if by_flips:  # within an episode the flag only turns on: a window's first and last rows tell
        extra["by_flips"] = _split_by_flips(mu, after_flip[starts], after_flip[starts + prim.c - 1], beyond)
    return {
        "windows": int(starts.size),
        "posterior_mean_mean": r(mu.mean(0)), "posterior_mean_std": r(mu.std(0)),
        **{f"abs_posterior_mean_q{q:g}": r(np.quantile(np.abs(mu), q, axis=0)) for q in (0.5, 0.9, 0.99, 0.999)},
        "abs_posterior_mean_q0.999_all_dims": r(np.quantile(np.abs(mu), 0.999)),
        "posterior_std_mean": r(sd.mean(0)), "prior_std_mean": r(ps.mean(0)),
        "prior_z_distance_q50_q90_q99": r(np.quantile(np.abs(mu - pm) / ps, [0.5, 0.9, 0.99])),
        **extra,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("primitives")
    p.add_argument("dataset")
    p.add_argument("--windows", type=int, default=20_000)
    p.add_argument("--out", default=None)
    p.add_argument("--by-flips", action="store_true", help="split the windows at their episode's first flip (AntMaze)")
    a = p.parse_args(argv)
    out = latent_stats(Primitives.load(a.primitives), load_dataset(a.dataset), a.windows, by_flips=a.by_flips)
    report_json(out, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
