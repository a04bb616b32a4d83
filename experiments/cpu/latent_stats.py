"""Spread of a set of primitives' latents over a dataset's windows (CPU, ~2 min for 20 000):
    python -m experiments.cpu.latent_stats PRIMITIVES_DIR DATASET [--windows N] [--out FILE.json]
Per dimension: the encoder's posterior means (mean, std, quantiles of |mu|), the posterior and
prior standard deviations, and |mu - prior mean| / prior std. The CQL+OPAL task policy's default
box is the 99.9 % quantile of |mu| over all dimensions (experiments/offline.relabel_all); this
shows how much of that box the data's latents fill (docs/notes/offline.md, "A BC term")."""

from __future__ import annotations

import argparse

import jax
import numpy as np

from opal_jax.data.loaders import load_dataset
from opal_jax.data.windows import all_windows, window_starts
from opal_jax.primitives import Primitives
from opal_jax.train.logging import report_json


def latent_stats(prim: Primitives, dataset, num_windows: int = 20_000, seed: int = 0, chunk: int = 2_000) -> dict:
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
    return {
        "windows": int(starts.size),
        "posterior_mean_mean": r(mu.mean(0)), "posterior_mean_std": r(mu.std(0)),
        **{f"abs_posterior_mean_q{q:g}": r(np.quantile(np.abs(mu), q, axis=0)) for q in (0.5, 0.9, 0.99, 0.999)},
        "abs_posterior_mean_q0.999_all_dims": r(np.quantile(np.abs(mu), 0.999)),
        "posterior_std_mean": r(sd.mean(0)), "prior_std_mean": r(ps.mean(0)),
        "prior_z_distance_q50_q90_q99": r(np.quantile(np.abs(mu - pm) / ps, [0.5, 0.9, 0.99])),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("primitives")
    p.add_argument("dataset")
    p.add_argument("--windows", type=int, default=20_000)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    out = latent_stats(Primitives.load(a.primitives), load_dataset(a.dataset), a.windows)
    report_json(out, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
