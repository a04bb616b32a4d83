"""Relabelling a reward-labelled dataset for offline RL with primitives (paper Sec. 3.2).

* `relabel_high_level` -> `D_hi`: one transition per window tau = (s_t .. s_{t+c-1}):
  `(s_0, z, sum_{k<L} gamma^k r_k, s_c, done)`, z from the OPAL encoder (its mean, or a sample),
  L = c, or fewer when the episode hits a terminal inside the window: then the steps after the
  terminal are masked (no reward, no encoder input) and `done = 1`.
* `relabel_low_level` -> `D_lo`: `(tau, z)` pairs for fine-tuning the primitive policy with
  latent-conditioned BC.
* `label_windows` -> `(s_0, z)` of (a random subset of) the full windows: a task policy's BC
  pretraining data (few-shot imitation).
* `flat_transitions` -> the usual (s, a, r, s', done) of flat offline RL: the same code at c = 1
  with the dataset's action in place of z.
* `behaviour_returns` -> each row's discounted return-to-go under the shaped reward: the
  behaviour's value, against which a run's Q on the data is read (the results' `critic_check`).

All three share one set of windows (`high_level_starts`): every window inside an episode whose
successor state s_c is known, plus every window that runs into a terminal. Windows ending at a
time-out with no stored next observation are dropped (their s_c is unknown; D4RL's
`qlearning_dataset` drops the same transitions), so nothing bootstraps from an invented state.

`Transitions` also stores `discount_sum = sum_{k<L} gamma^k`, so a learner can apply per-step
reward shaping r' = scale * r + shift exactly to a c-step reward: scale * R + shift * discount_sum.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from opal_jax.data.dataset import Dataset
from opal_jax.data.windows import check_c, window_starts
from opal_jax.errors import ConfigError, DatasetError


@struct.dataclass
class Transitions:
    """M one-step (or one-high-level-step) transitions; numpy on host or jnp on device."""

    observations: Any  # (M, ds) s_0
    actions: Any  # (M, da) the action, or the latent z for D_hi
    rewards: Any  # (M,) sum_{k<L} gamma^k r_k (raw, unshaped)
    next_observations: Any  # (M, ds) s_c (unused where done)
    dones: Any  # (M,) float32, 1 when a terminal lies inside the window
    discount_sum: Any  # (M,) sum_{k<L} gamma^k (1 for flat transitions)

    @property
    def size(self) -> int:
        return int(self.observations.shape[0])


@struct.dataclass
class LatentWindows:
    """D_lo without copying windows: flat arrays plus, per window, its row indices and z."""

    observations: Any  # (N, ds) flat dataset
    actions: Any  # (N, da)
    index: Any  # (M, c) int32 rows of each window (padding repeats the last real row)
    mask: Any  # (M, c) float32, 1 for real steps
    z: Any  # (M, dz)

    @property
    def size(self) -> int:
        return int(self.index.shape[0])


def to_device(tree):
    return jax.tree.map(jnp.asarray, tree)


def sample_transitions(data: Transitions, key: jax.Array, batch_size: int) -> Transitions:
    """`batch_size` transitions uniformly with replacement (pure, jittable)."""
    idx = jax.random.randint(key, (batch_size,), 0, data.observations.shape[0])
    return jax.tree.map(lambda x: x[idx], data)


def sample_latent_windows(data: LatentWindows, key: jax.Array, batch_size: int):
    """(observations (B,c,ds), actions (B,c,da), mask (B,c), z (B,dz)) drawn uniformly."""
    pick = jax.random.randint(key, (batch_size,), 0, data.index.shape[0])
    idx = data.index[pick]
    return data.observations[idx], data.actions[idx], data.mask[pick], data.z[pick]


# ----------------------------------------------------------------------------- windows

@struct.dataclass
class _WindowIndex:
    starts: np.ndarray  # (M,)
    index: np.ndarray  # (M, c) rows, clipped to the episode's last row
    mask: np.ndarray  # (M, c) float32
    next_obs: np.ndarray  # (M, ds)
    dones: np.ndarray  # (M,) float32


def high_level_starts(dataset: Dataset, c: int) -> np.ndarray:
    """Window starts used for D_hi / D_lo (see the module docstring)."""
    starts = window_starts(dataset, c, allow_terminal_tail=True)
    end = dataset.row_episode_end[starts]
    ends_in_terminal = dataset.terminals[end - 1]
    successor_known = (starts + c < end) | ends_in_terminal | (dataset.next_observations is not None)
    starts = starts[successor_known]
    if starts.size == 0:
        raise DatasetError(f"no window of length c={c} has a known successor state s_c (every "
                           "episode ends in a time-out right after its only windows and the file "
                           "has no next_observations)", source=dataset.source, field="next_observations")
    return starts


def _window_index(dataset: Dataset, c: int) -> _WindowIndex:
    starts = high_level_starts(dataset, c)
    end = dataset.row_episode_end[starts]
    rows = starts[:, None] + np.arange(c)[None, :]
    real = rows < end[:, None]
    index = np.minimum(rows, end[:, None] - 1)
    last = index[:, -1]  # last real row of each window
    dones = dataset.terminals[end - 1] & (starts + c >= end)  # the window reaches a terminal
    inside = starts + c < end
    if dataset.next_observations is not None:
        succ = dataset.next_observations[last]
    else:
        succ = dataset.observations[last]  # only reached where done (dropped windows otherwise)
    next_obs = np.where(inside[:, None], dataset.observations[np.minimum(starts + c, len(dataset) - 1)], succ)
    return _WindowIndex(starts=starts, index=index.astype(np.int32), mask=real.astype(np.float32),
                        next_obs=next_obs.astype(np.float32), dones=dones.astype(np.float32))


def _discounted(dataset: Dataset, w: _WindowIndex, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    c = w.index.shape[1]
    powers = (gamma ** np.arange(c, dtype=np.float64))[None, :] * w.mask
    rewards = np.sum(dataset.rewards[w.index] * powers, axis=1)
    return rewards.astype(np.float32), np.sum(powers, axis=1).astype(np.float32)


def _check(dataset: Dataset, c: int, gamma: float):
    check_c(c)
    if not 0.0 < gamma <= 1.0:
        raise ConfigError(f"gamma must be in (0, 1], got {gamma}")


def flat_transitions(dataset: Dataset) -> Transitions:
    """(s, a, r, s', done) for flat offline RL (c = 1; time-out rows without s' dropped)."""
    w = _window_index(dataset, 1)
    rows = w.index[:, 0]
    return Transitions(observations=dataset.observations[rows], actions=dataset.actions[rows],
                       rewards=dataset.rewards[rows].astype(np.float32), next_observations=w.next_obs,
                       dones=w.dones, discount_sum=np.ones(rows.shape, np.float32))


def behaviour_returns(dataset: Dataset, gamma: float, reward_scale: float = 1.0, reward_shift: float = 0.0,
                      rows: np.ndarray | None = None) -> np.ndarray:
    """Each row's discounted return-to-go under the data's own actions, the Monte-Carlo value of the
    behaviour that a conservative critic's Q on the data's actions is read against: per step the
    shaped reward `scale * r + shift`; nothing after a terminal; at a time-out (or the file's last
    row) the rest is `shift / (1 - gamma)`, the return of a reward of 0 forever (no success past
    the recording). A latent window's return from its first row is the same number, since its
    reward and gamma^c compose to the per-step sum. `rows` picks rows (e.g. `high_level_starts`);
    returns float64 of their shape."""
    if not 0.0 < gamma < 1.0:
        raise ConfigError(f"gamma must be in (0, 1) for a return bootstrapped at time-outs, got {gamma}")
    shaped = reward_scale * dataset.rewards.astype(np.float64) + reward_shift
    tail = reward_shift / (1.0 - gamma)
    out = np.empty(len(dataset), np.float64)
    for start, end in zip(dataset.episode_starts.tolist(), dataset.episode_ends.tolist(), strict=True):
        acc = 0.0 if dataset.terminals[end - 1] else tail
        seg = shaped[start:end].tolist()
        for i in range(end - start - 1, -1, -1):
            acc = seg[i] + gamma * acc
            out[start + i] = acc
    return out if rows is None else out[np.asarray(rows)]


# ----------------------------------------------------------------------------- encoding

def _encoder_spec(primitives: Any) -> tuple[tuple[str, Any], Any]:
    """-> ((kind, static part), params) for a Primitives object, an (params, OPALConfig) pair,
    or a plain fn(obs, act, mask) -> (mu, log_std)."""
    if hasattr(primitives, "params") and hasattr(primitives, "config"):
        primitives = (primitives.params, primitives.config)
    if isinstance(primitives, tuple) and len(primitives) == 2:
        params, cfg = primitives
        return ("opal", cfg), params
    if callable(primitives):
        return ("fn", primitives), None
    raise ConfigError(f"cannot encode windows with {type(primitives).__name__}: pass Primitives, "
                      "(params, OPALConfig) or fn(obs, act, mask) -> (mu, log_std)")


@functools.lru_cache(maxsize=8)
def _chunk_encoder(spec: tuple[str, Any], sample: bool) -> Callable:
    # Parameters and the flat arrays are arguments, not closed-over constants: one compilation
    # serves every seed's primitives, and XLA never embeds a 1e6-row dataset in the program.
    kind, static = spec
    if kind == "opal":
        from opal_jax.agents import opal

        encode = lambda p, o, a, m: opal.encode(p, static, o, a, m)
    else:
        encode = lambda p, o, a, m: static(o, a, m)

    @jax.jit
    def run(params, obs, act, idx, m, k):
        mu, log_std = encode(params, obs[idx], act[idx], m)
        if sample:
            return mu + jnp.exp(log_std) * jax.random.normal(k, mu.shape, mu.dtype)
        return mu

    return run


def encode_windows(primitives: Any, dataset: Dataset, index: np.ndarray, mask: np.ndarray,
                   z_mode: str = "mean", key: jax.Array | None = None, chunk: int = 8192) -> np.ndarray:
    """z for every window (rows `index` (M, c)), batched: one jitted encoder call per chunk of
    `chunk` windows (the last chunk padded, so it compiles once)."""
    if z_mode not in ("mean", "sample"):
        raise ConfigError(f"z_mode must be 'mean' or 'sample', got {z_mode!r}")
    if z_mode == "sample" and key is None:
        raise ConfigError("z_mode='sample' needs a PRNG key")
    spec, params = _encoder_spec(primitives)
    run = _chunk_encoder(spec, z_mode == "sample")
    obs, act = jnp.asarray(dataset.observations), jnp.asarray(dataset.actions)
    key = jax.random.PRNGKey(0) if key is None else key
    M = index.shape[0]
    chunk = max(1, min(chunk, M))
    out = []
    for i, lo in enumerate(range(0, M, chunk)):
        idx, m = index[lo:lo + chunk], mask[lo:lo + chunk]
        n = idx.shape[0]
        if n < chunk:  # pad so every call has the same shape
            idx = np.concatenate([idx, np.repeat(idx[-1:], chunk - n, 0)])
            m = np.concatenate([m, np.repeat(m[-1:], chunk - n, 0)])
        z = run(params, obs, act, jnp.asarray(idx), jnp.asarray(m), jax.random.fold_in(key, i))
        out.append(np.asarray(z)[:n])
    return np.concatenate(out).astype(np.float32)


def label_windows(primitives: Any, dataset: Dataset, c: int, num_windows: int = 0, seed: int = 0,
                  z_mode: str = "mean", chunk: int = 8192) -> tuple[np.ndarray, np.ndarray]:
    """(s_0, z) for the dataset's full length-c windows (`window_starts`), every one or
    `num_windows` of them drawn without replacement (numpy seed `seed`): (state, latent) pairs
    to fit a task policy pi(z | s) by BC on the undirected data (imitation's task pretraining)."""
    if num_windows < 0:
        raise ConfigError(f"num_windows must be >= 0, got {num_windows}")
    starts = window_starts(dataset, c)
    if 0 < num_windows < starts.size:
        starts = np.sort(np.random.default_rng(seed).choice(starts, num_windows, replace=False))
    index = (starts[:, None] + np.arange(c)[None, :]).astype(np.int32)
    z = encode_windows(primitives, dataset, index, np.ones(index.shape, np.float32), z_mode,
                       jax.random.PRNGKey(seed), chunk)
    return dataset.observations[starts].astype(np.float32), z


def relabel(primitives: Any, dataset: Dataset, c: int, gamma: float, z_mode: str = "mean",
            key: jax.Array | None = None, chunk: int = 8192) -> tuple[Transitions, LatentWindows]:
    """Both datasets from one encoder pass: (D_hi, D_lo) with the same z for each window."""
    _check(dataset, c, gamma)
    w = _window_index(dataset, c)
    z = encode_windows(primitives, dataset, w.index, w.mask, z_mode, key, chunk)
    rewards, discount_sum = _discounted(dataset, w, gamma)
    rows = w.index[:, 0]
    d_hi = Transitions(observations=dataset.observations[rows], actions=z, rewards=rewards,
                       next_observations=w.next_obs, dones=w.dones, discount_sum=discount_sum)
    d_lo = LatentWindows(observations=dataset.observations, actions=dataset.actions, index=w.index,
                         mask=w.mask, z=z)
    return d_hi, d_lo


def relabel_high_level(primitives: Any, dataset: Dataset, c: int, gamma: float, z_mode: str = "mean",
                       key: jax.Array | None = None, chunk: int = 8192) -> Transitions:
    """D_hi = (s_0, z, sum_t gamma^t r_t, s_c, done) for every window (module docstring)."""
    return relabel(primitives, dataset, c, gamma, z_mode, key, chunk)[0]


def relabel_low_level(primitives: Any, dataset: Dataset, c: int, z_mode: str = "mean",
                      key: jax.Array | None = None, chunk: int = 8192) -> LatentWindows:
    """D_lo = (tau, z) for latent-conditioned BC of the primitive policy."""
    return relabel(primitives, dataset, c, 0.99, z_mode, key, chunk)[1]
