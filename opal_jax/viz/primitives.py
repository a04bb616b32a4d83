"""Two pictures of a set of primitives.

* `plot_latents`: posterior means of held-out windows, projected to 2-D by PCA and coloured by
  the direction of the window's xy displacement (hue = angle). If the encoder captured
  behaviour, nearby hues (similar headings) lie together.
* `plot_decoded_rollouts`: a few latents (a held-out window's posterior mean, the prior mean and
  prior samples at its start state) decoded from that state. Without an environment there are no
  dynamics: the decoder is evaluated along the window's recorded states and its actions are
  plotted per dimension beside the recorded ones (a dynamics-free proxy). With `env` (brax-style
  `reset`/`step`, see docs/DESIGN.md) the decoder acts closed-loop in the environment from its
  reset state and the xy paths are drawn.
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
    # prim is an argument, not a closure: closed-over params become constants XLA tries to fold
    z = np.asarray(jax.jit(P.encode)(prim, w.observations, w.actions, w.mask))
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

    def one(p, zk):
        def body(s, _):
            s = env.step(s, P.decode(p, s.obs, zk))
            return s, s.obs[jnp.asarray([i, j])]
        _, xy = jax.lax.scan(body, state0, None, length=steps)
        return jnp.concatenate([state0.obs[jnp.asarray([i, j])][None], xy], 0)

    return np.asarray(jax.jit(jax.vmap(one, in_axes=(None, 0)))(prim, z))


def plot_decoded_rollouts(prim: P.Primitives, windows, path: str, *, key: jax.Array, index: int = 0,
                          num_latents: int = 6, env=None, num_primitives: int = 3, xy_dims=(0, 1)) -> str:
    """Decode a few latents from the start state of held-out window `index` of `windows`.

    Latents: the window's own posterior mean, the prior mean rho(.|s0) and prior samples.
    Without `env` there are no dynamics, so the decoder is evaluated along the window's recorded
    states (a dynamics-free proxy: how the latents would act in those states), next to the
    recorded actions. With `env`, each latent acts closed-loop from the env's reset state."""
    plt = _pyplot()
    obs_seq = jnp.asarray(windows.observations[index])
    act_seq = jnp.asarray(windows.actions[index])
    mask = jnp.asarray(windows.mask[index])
    z_post = P.encode(prim, obs_seq[None], act_seq[None], mask[None])[0]
    mu, log_std = P.prior(prim, obs_seq[0])
    eps = jax.random.normal(key, (max(num_latents - 2, 0), mu.shape[-1]))
    z = jnp.concatenate([z_post[None], mu[None], mu + jnp.exp(log_std) * eps], 0)[:num_latents]
    labels = ["posterior mean of this window", "prior mean"] + [f"prior sample {n}" for n in range(1, num_latents)]
    colors = plt.cm.tab10(np.arange(len(z)) % 10)
    if env is None:
        acts = np.asarray(jax.vmap(lambda zz: P.decode(prim, obs_seq, jnp.broadcast_to(zz, (prim.c, zz.shape[-1]))))(z))
        da = acts.shape[-1]
        cols = min(da, 4)
        rows = -(-da // cols)
        fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 2.8 * rows), squeeze=False)
        steps = np.arange(prim.c)
        for d in range(rows * cols):
            ax = axes[d // cols][d % cols]
            if d >= da:
                ax.axis("off")
                continue
            ax.plot(steps, np.asarray(act_seq)[:, d], color="k", lw=2.5, alpha=0.5, label="recorded action")
            for n in range(len(z)):
                ax.plot(steps, acts[n, :, d], color=colors[n], marker=".", label=labels[n])
            ax.set_title(f"action dim {d}")
            ax.set_xlabel("step in window")
        axes[0][0].legend(fontsize=6)
        fig.suptitle("decoded actions along one held-out window's recorded states (no dynamics model)",
                     fontsize=9)
    else:
        xy = rollout_in_env(prim, env, z, key, num_primitives, xy_dims)
        fig, ax = plt.subplots(figsize=(5, 5))
        for n in range(len(z)):
            ax.plot(xy[n, :, 0], xy[n, :, 1], color=colors[n], marker=".", ms=3, label=labels[n])
        ax.plot(xy[0, 0, 0], xy[0, 0, 1], "k*", ms=12)
        ax.set_aspect("equal")
        ax.legend(fontsize=6)
        ax.set_title(f"decoder in the env: each latent held {num_primitives} x c={prim.c} steps", fontsize=9)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
