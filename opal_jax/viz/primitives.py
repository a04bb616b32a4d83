"""Two pictures of a set of primitives.

* `plot_latents`: posterior means of held-out windows, projected to 2-D by PCA and coloured by
  the direction of the window's xy displacement (hue = angle). If the encoder captured
  behaviour, nearby hues (similar headings) lie together.
* `plot_decoded_rollouts`: a few latents (prior samples at one start state, plus the prior mean)
  decoded from that state. Without an environment there are no dynamics: the state is held at the
  start state and the c decoded actions are plotted per dimension (an open-loop, dynamics-free
  proxy). With `env` (brax-style `reset`/`step`, see docs/DESIGN.md) the decoder acts closed-loop
  in the environment from its reset state and the xy paths are drawn.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from opal_jax import primitives as P


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def pca_2d(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, d) -> (N, 2) projection on the two leading principal axes, and the fraction of
    variance each explains."""
    x = np.asarray(x, np.float64)
    xc = x - x.mean(0)
    _, s, vt = np.linalg.svd(xc, full_matrices=False)
    var = s ** 2 / max(np.sum(s ** 2), 1e-12)
    k = min(2, vt.shape[0])
    proj = xc @ vt[:k].T
    if k < 2:
        proj = np.concatenate([proj, np.zeros((proj.shape[0], 2 - k))], 1)
        var = np.concatenate([var, np.zeros(2 - k)])
    return proj, var[:2]


def displacement_angle(windows, xy_dims=(0, 1)) -> np.ndarray:
    """Heading of each window's xy displacement, s_c (next_observation) minus s_0, in radians."""
    i, j = xy_dims
    start = np.asarray(windows.observations)[:, 0]
    end = np.asarray(windows.next_observation)
    d = end[:, [i, j]] - start[:, [i, j]]
    return np.arctan2(d[:, 1], d[:, 0])


def plot_latents(prim: P.Primitives, windows, path: str, xy_dims=(0, 1), max_points: int = 4000) -> str:
    """Scatter of PCA-projected posterior means of `windows` (a WindowBatch), hue = heading."""
    plt = _pyplot()
    n = np.asarray(windows.observations).shape[0]
    take = np.linspace(0, n - 1, min(n, max_points)).round().astype(np.int64)
    w = jax.tree.map(lambda x: None if x is None else jnp.asarray(x)[take], windows)
    z = np.asarray(jax.jit(lambda o, a, m: P.encode(prim, o, a, m))(w.observations, w.actions, w.mask))
    proj, var = pca_2d(z)
    angle = displacement_angle(w, xy_dims)
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    sc = ax.scatter(proj[:, 0], proj[:, 1], c=angle, cmap="hsv", vmin=-np.pi, vmax=np.pi, s=6, alpha=0.8)
    fig.colorbar(sc, ax=ax, label="heading of xy displacement over the window (rad)")
    ax.set_xlabel(f"PC 1 ({100 * var[0]:.0f}% var)")
    ax.set_ylabel(f"PC 2 ({100 * var[1]:.0f}% var)")
    ax.set_title(f"OPAL latents of {len(take)} held-out windows (c={prim.c}, dim z={prim.latent_dim})")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def decoded_actions(prim: P.Primitives, start_obs, z) -> np.ndarray:
    """(n, c, da): the decoder's modes for c steps with the state held at `start_obs`."""
    obs = jnp.broadcast_to(jnp.asarray(start_obs), (z.shape[0], prim.c, start_obs.shape[-1]))
    zs = jnp.broadcast_to(z[:, None], (z.shape[0], prim.c, z.shape[-1]))
    return np.asarray(P.decode(prim, obs, zs))


def rollout_in_env(prim: P.Primitives, env, z, key: jax.Array, num_primitives: int = 1,
                   xy_dims=(0, 1)) -> np.ndarray:
    """(n, num_primitives * c + 1, 2) xy paths: each latent held for `num_primitives` windows,
    decoder closed-loop in `env` from one reset state (jittable env assumed)."""
    i, j = xy_dims
    state0 = env.reset(key)
    steps = num_primitives * prim.c

    def one(zk):
        def body(s, _):
            s = env.step(s, P.decode(prim, s.obs, zk))
            return s, s.obs[jnp.asarray([i, j])]
        _, xy = jax.lax.scan(body, state0, None, length=steps)
        return jnp.concatenate([state0.obs[jnp.asarray([i, j])][None], xy], 0)

    return np.asarray(jax.jit(jax.vmap(one))(z))


def plot_decoded_rollouts(prim: P.Primitives, start_obs, path: str, *, key: jax.Array,
                          num_latents: int = 6, env=None, num_primitives: int = 3, xy_dims=(0, 1)) -> str:
    """Decode `num_latents` latents (prior mean + prior samples at `start_obs`); see module doc."""
    plt = _pyplot()
    start_obs = jnp.asarray(start_obs)
    mu, log_std = P.prior(prim, start_obs)
    eps = jax.random.normal(key, (num_latents - 1, mu.shape[-1]))
    z = jnp.concatenate([mu[None], mu + jnp.exp(log_std) * eps], 0)
    colors = plt.cm.tab10(np.arange(num_latents) % 10)
    if env is None:
        acts = decoded_actions(prim, start_obs, z)
        da = acts.shape[-1]
        cols = min(da, 4)
        rows = -(-da // cols)
        fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.6 * rows), squeeze=False)
        for d in range(rows * cols):
            ax = axes[d // cols][d % cols]
            if d >= da:
                ax.axis("off")
                continue
            for n in range(num_latents):
                ax.plot(np.arange(prim.c), acts[n, :, d], color=colors[n], marker=".",
                        label="prior mean" if n == 0 else f"prior sample {n}")
            ax.set_title(f"action dim {d}")
            ax.set_xlabel("step in window")
        axes[0][0].legend(fontsize=6)
        fig.suptitle("decoded actions from one start state (state held fixed: no dynamics)")
    else:
        xy = rollout_in_env(prim, env, z, key, num_primitives, xy_dims)
        fig, ax = plt.subplots(figsize=(5, 5))
        for n in range(num_latents):
            ax.plot(xy[n, :, 0], xy[n, :, 1], color=colors[n], marker=".", ms=3,
                    label="prior mean" if n == 0 else f"prior sample {n}")
        ax.plot(xy[0, 0, 0], xy[0, 0, 1], "k*", ms=12)
        ax.set_aspect("equal")
        ax.legend(fontsize=6)
        ax.set_title(f"decoder in the env: each latent held {num_primitives} x c={prim.c} steps")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
