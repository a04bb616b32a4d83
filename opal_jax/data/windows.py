"""Sub-trajectory windows of length c: where they may start, and a pure jittable sampler.

A window starting at row t covers rows t .. t+c-1. It is valid when all of them lie in one
episode. With `allow_terminal_tail`, a window of an episode that ends at a *terminal* may run past
that terminal: the steps after it are padding (the terminal row repeated, reward 0, mask 0), so
the high-level dataset D_hi can contain the last steps of an episode. A time-out never admits a
tail: the episode goes on beyond the recording, and padding would invent its future.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from opal_jax.data.dataset import Dataset
from opal_jax.errors import ConfigError, DatasetError


@struct.dataclass
class WindowBatch:
    """B windows of length c. On device (jnp) from `sample_windows`, numpy from `all_windows`."""

    observations: Any  # (B, c, ds) s_0 .. s_{c-1}
    actions: Any  # (B, c, da)
    rewards: Any  # (B, c) float32, 0 at padded steps
    terminals: Any  # (B, c) bool; padded steps repeat the terminal row, so they stay True
    mask: Any  # (B, c) float32: 1 for real steps, 0 for padding after a terminal
    next_observation: Any  # (B, ds) s_c: the state after the window's last real step
    starts: Any = None  # (B,) row index of s_0 in the flat dataset


@struct.dataclass
class DeviceData:
    """The flat dataset on device plus the valid window starts for one window length `c`.
    Shared (not vmapped) across seeds by the trainer; pass it as a pytree argument."""

    observations: jax.Array  # (N, ds) float32
    actions: jax.Array  # (N, da) float32
    rewards: jax.Array  # (N,) float32
    terminals: jax.Array  # (N,) bool
    timeouts: jax.Array  # (N,) bool (the final row counts as a time-out if unflagged)
    next_observations: jax.Array  # (N, ds): from the file, else s_{i+1}; an episode's last row
    #                               without a stored successor uses itself
    episode_end: jax.Array  # (N,) int32: exclusive end row of row i's episode
    starts: jax.Array  # (M,) int32 valid window starts for c
    c: int = struct.field(pytree_node=False, default=1)
    allow_terminal_tail: bool = struct.field(pytree_node=False, default=False)

    @property
    def num_windows(self) -> int:
        return int(self.starts.shape[0])

    @property
    def num_transitions(self) -> int:
        return int(self.observations.shape[0])


def check_c(c: Any) -> int:
    """`c` as an int, or a ConfigError unless it is a positive integer (bools are refused)."""
    if isinstance(c, bool) or not isinstance(c, (int, np.integer)) or c < 1:
        raise ConfigError(f"window length c must be a positive int, got {c!r}")
    return int(c)


def window_starts(dataset: Dataset, c: int, allow_terminal_tail: bool = False) -> np.ndarray:
    """(M,) int64, every start t whose window t..t+c-1 lies inside one episode (or, with
    `allow_terminal_tail`, runs past an episode's terminal). Raises DatasetError if none fits."""
    c = check_c(c)
    end = dataset.row_episode_end
    rows = np.arange(len(dataset), dtype=np.int64)
    valid = rows + c <= end
    if allow_terminal_tail:
        valid |= dataset.terminals[end - 1]
    starts = np.flatnonzero(valid).astype(np.int64)
    if starts.size == 0:
        lengths = dataset.episode_lengths
        longest = int(np.argmax(lengths))
        raise DatasetError(
            f"no window of length c={c} fits: all {lengths.size} episodes are shorter than c "
            f"(longest is episode {longest}, {int(lengths[longest])} steps, starting at row "
            f"{int(dataset.episode_starts[longest])})",
            source=dataset.source, field="episode_lengths", index=longest)
    return starts


def successor_observations(dataset: Dataset) -> np.ndarray:
    """(N, ds) next state of each row: the file's next_observations if present, else s_{i+1}
    inside an episode and the row itself at an episode's last step (no successor is known)."""
    if dataset.next_observations is not None:
        return dataset.next_observations
    nxt = np.empty_like(dataset.observations)
    nxt[:-1] = dataset.observations[1:]
    last = dataset.episode_ends - 1
    nxt[last] = dataset.observations[last]
    return nxt


def _gather(xp, obs, actions, rewards, terminals, next_obs, episode_end, starts, c):
    """Windows at `starts`, for xp = numpy or jax.numpy (the same indexing code for both)."""
    idx = starts[:, None] + xp.arange(c)[None, :]
    end = episode_end[starts][:, None]
    real = idx < end
    idx = xp.minimum(idx, end - 1)  # padding repeats the episode's last (terminal) row
    mask = real.astype(xp.float32)
    return WindowBatch(
        observations=obs[idx], actions=actions[idx], rewards=rewards[idx] * mask,
        terminals=terminals[idx], mask=mask, next_observation=next_obs[idx[:, -1]], starts=starts)


def device_data(dataset: Dataset, c: int, *, allow_terminal_tail: bool = False) -> DeviceData:
    c = check_c(c)
    starts = window_starts(dataset, c, allow_terminal_tail)
    return DeviceData(
        observations=jnp.asarray(dataset.observations), actions=jnp.asarray(dataset.actions),
        rewards=jnp.asarray(dataset.rewards), terminals=jnp.asarray(dataset.terminals),
        timeouts=jnp.asarray(dataset.dones & ~dataset.terminals),
        next_observations=jnp.asarray(successor_observations(dataset)),
        episode_end=jnp.asarray(dataset.row_episode_end.astype(np.int32)),
        starts=jnp.asarray(starts.astype(np.int32)), c=c, allow_terminal_tail=allow_terminal_tail)


def sample_windows(data: DeviceData, key: jax.Array, batch_size: int, c: int | None = None) -> WindowBatch:
    """`batch_size` windows drawn uniformly (with replacement) from the valid starts. Pure and
    jittable; `batch_size` and `c` are Python ints (static). `c` must equal the one `data` was
    built for (its starts are only valid for that length)."""
    c = data.c if c is None else check_c(c)
    if c != data.c:
        raise ConfigError(f"sample_windows(c={c}) but DeviceData was built for c={data.c}; "
                          f"call dataset.to_device({c})")
    pick = jax.random.randint(key, (batch_size,), 0, data.starts.shape[0])
    starts = data.starts[pick]
    return _gather(jnp, data.observations, data.actions, data.rewards, data.terminals,
                   data.next_observations, data.episode_end, starts, c)


def all_windows(dataset: Dataset, c: int, allow_terminal_tail: bool = False,
                starts: np.ndarray | None = None) -> WindowBatch:
    """Every valid window (or those at `starts`) as a numpy WindowBatch, in row order: for
    relabelling a whole dataset and for cutting demonstrations into windows."""
    c = check_c(c)
    if starts is None:
        starts = window_starts(dataset, c, allow_terminal_tail)
    starts = np.asarray(starts, np.int64)
    return _gather(np, dataset.observations, dataset.actions, dataset.rewards, dataset.terminals,
                   successor_observations(dataset), dataset.row_episode_end, starts, c)
