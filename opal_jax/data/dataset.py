"""The in-memory dataset: flat host (numpy) arrays plus episode boundaries.

Step `i` is the last of its episode iff `terminals[i] or timeouts[i]`; the final row always closes
an episode (constructors set `timeouts[-1]` when neither flag is set there). `terminals` means the
environment really ended (no bootstrap); `timeouts` means the recording stopped (bootstrap).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np

from opal_jax.errors import ConfigError, DatasetError

if TYPE_CHECKING:  # windows.py imports jax; keep `import opal_jax.data.dataset` jax-free
    from opal_jax.data.windows import DeviceData

# float32 rounding of actions clipped to the bounds must not count as out of bounds
_BOUND_TOL = 1e-5


def _as_numeric(x: Any, field: str, source: str, ndim: int | tuple[int, ...]) -> np.ndarray:
    """np.asarray with the dtype and rank checks every field needs, before any cast."""
    arr = np.asarray(x)
    if arr.dtype.kind not in "biuf":
        raise DatasetError(f"wrong dtype {arr.dtype} (expected a numeric or bool array)",
                           source=source, field=field)
    ndims = (ndim,) if isinstance(ndim, int) else ndim
    if arr.ndim not in ndims:
        want = " or ".join(str(n) for n in ndims)
        raise DatasetError(f"wrong ndim: shape {arr.shape} has {arr.ndim} dims, expected {want}",
                           source=source, field=field)
    return arr


def _as_flags(x: Any, field: str, source: str, n: int) -> np.ndarray:
    arr = _as_numeric(x, field, source, (1, 2))
    if arr.ndim == 2:  # (N, 1) columns are common in hand-made .npz files
        if arr.shape[1] != 1:
            raise DatasetError(f"wrong ndim: shape {arr.shape}, expected ({n},)", source=source,
                               field=field)
        arr = arr[:, 0]
    if arr.shape[0] != n:
        raise DatasetError(f"length {arr.shape[0]} does not match observations ({n})",
                           source=source, field=field, index=min(arr.shape[0], n))
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr))[0])
        raise DatasetError("NaN or inf in a flag array", source=source, field=field, index=bad)
    return arr != 0


def _as_bound(bound: Any, field: str, source: str, shape: tuple[int, ...]) -> np.ndarray:
    """A scalar or per-dimension action bound -> (da,) float32."""
    try:
        return np.broadcast_to(np.asarray(bound, np.float32), shape).copy()
    except ValueError:
        raise DatasetError(f"shape {np.shape(bound)} does not fit actions of shape (N, {shape[0]})",
                           source=source, field=field) from None


def _first_nonfinite_row(arr: np.ndarray) -> int | None:
    bad = ~np.isfinite(arr)
    if bad.ndim > 1:
        bad = bad.reshape(bad.shape[0], -1).any(axis=1)
    idx = np.flatnonzero(bad)
    return int(idx[0]) if idx.size else None


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class Dataset:
    """Offline dataset on the host. Build it with `from_arrays` / `from_episodes` (which convert
    dtypes and validate) or `opal_jax.data.load_dataset(path)`."""

    observations: np.ndarray  # (N, ds) float32
    actions: np.ndarray  # (N, da) float32
    rewards: np.ndarray  # (N,) float32
    terminals: np.ndarray  # (N,) bool: the environment ended at this step
    timeouts: np.ndarray  # (N,) bool: the episode was cut here (time limit, end of recording)
    infos: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # each (N, ...)
    next_observations: np.ndarray | None = None  # (N, ds) float32 when the file has them
    action_low: np.ndarray | None = None  # (da,) declared bounds, checked by validate()
    action_high: np.ndarray | None = None
    source: str = "<arrays>"  # file path (or a description) used in error messages

    # ---------------------------------------------------------------- constructors
    @classmethod
    def from_arrays(cls, observations, actions, rewards=None, terminals=None, timeouts=None, *,
                    infos: Mapping[str, Any] | None = None, next_observations=None,
                    action_low=None, action_high=None, source: str = "<arrays>",
                    validate: bool = True) -> Dataset:
        """Flat arrays -> Dataset. Missing `rewards` become zeros, missing `terminals` False;
        missing `timeouts` are all False except the final row, which always ends an episode."""
        obs = _as_numeric(observations, "observations", source, 2)
        n = obs.shape[0]
        if n == 0:
            raise DatasetError("empty dataset (0 transitions)", source=source, field="observations")
        act = _as_numeric(actions, "actions", source, 2)
        if act.shape[0] != n:
            raise DatasetError(f"length {act.shape[0]} does not match observations ({n})",
                               source=source, field="actions", index=min(act.shape[0], n))
        if rewards is None:
            rew = np.zeros(n, np.float32)
        else:
            rew = _as_numeric(rewards, "rewards", source, (1, 2))
            if rew.ndim == 2 and rew.shape[1] == 1:
                rew = rew[:, 0]
            if rew.ndim != 1:
                raise DatasetError(f"wrong ndim: shape {rew.shape}, expected ({n},)", source=source,
                                   field="rewards")
            if rew.shape[0] != n:
                raise DatasetError(f"length {rew.shape[0]} does not match observations ({n})",
                                   source=source, field="rewards", index=min(rew.shape[0], n))
        term = np.zeros(n, bool) if terminals is None else _as_flags(terminals, "terminals", source, n)
        tout = np.zeros(n, bool) if timeouts is None else _as_flags(timeouts, "timeouts", source, n)
        if not (term[-1] or tout[-1]):
            tout = tout.copy()
            tout[-1] = True
        nobs = None
        if next_observations is not None:
            nobs = _as_numeric(next_observations, "next_observations", source, 2)
            if nobs.shape != obs.shape:
                raise DatasetError(f"shape {nobs.shape} does not match observations {obs.shape}",
                                   source=source, field="next_observations",
                                   index=min(nobs.shape[0], n))
            nobs = nobs.astype(np.float32, copy=False)
        info_arrays: dict[str, np.ndarray] = {}
        for key, value in (infos or {}).items():
            arr = np.asarray(value)
            if arr.ndim == 0 or arr.shape[0] != n:
                raise DatasetError(f"shape {arr.shape} does not have {n} rows", source=source,
                                   field=f"infos/{key}",
                                   index=None if arr.ndim == 0 else min(arr.shape[0], n))
            info_arrays[key] = arr
        low, high = (None if b is None else _as_bound(b, name, source, act.shape[1:])
                     for b, name in ((action_low, "action_low"), (action_high, "action_high")))
        ds = cls(observations=obs.astype(np.float32, copy=False),
                 actions=act.astype(np.float32, copy=False),
                 rewards=rew.astype(np.float32, copy=False), terminals=term, timeouts=tout,
                 infos=info_arrays, next_observations=nobs, action_low=low, action_high=high,
                 source=source)
        return ds.validate() if validate else ds

    @classmethod
    def from_episodes(cls, episodes: Sequence[Mapping[str, Any]], *, action_low=None,
                      action_high=None, source: str = "<episodes>", validate: bool = True) -> Dataset:
        """A list of episodes, each a dict with `observations (T, ds)`, `actions (T, da)` and
        optionally `rewards`, `terminals`, `timeouts`, `next_observations`, `infos` (dict).
        Each episode ends at its last step: a terminal there stays a terminal, otherwise the
        step is marked as a time-out. A terminal or time-out before the last step is an error."""
        if len(episodes) == 0:
            raise DatasetError("empty dataset (no episodes)", source=source, field="episodes")
        cols: dict[str, list[np.ndarray]] = {k: [] for k in
                                             ("observations", "actions", "rewards", "terminals",
                                              "timeouts", "next_observations")}
        info_cols: dict[str, list[np.ndarray]] = {}
        has_next = ["next_observations" in ep for ep in episodes]
        if any(has_next) and not all(has_next):
            raise DatasetError("given for some episodes but not all", source=source,
                               field="next_observations", index=has_next.index(False))
        info_keys = sorted(episodes[0].get("infos", {}) or {})
        row = 0
        for e, ep in enumerate(episodes):
            where = f"{source} episode {e}"
            for key in ("observations", "actions"):
                if key not in ep:
                    raise DatasetError("missing key", source=where, field=key)
            obs = _as_numeric(ep["observations"], "observations", where, 2)
            t = obs.shape[0]
            if t == 0:
                raise DatasetError("empty episode", source=where, field="observations", index=row)
            act = _as_numeric(ep["actions"], "actions", where, 2)
            if act.shape[0] != t:
                raise DatasetError(f"length {act.shape[0]} does not match observations ({t})",
                                   source=where, field="actions", index=row + min(act.shape[0], t))
            rew = ep.get("rewards")
            rew = np.zeros(t, np.float32) if rew is None else _as_numeric(rew, "rewards", where, 1)
            if rew.shape[0] != t:
                raise DatasetError(f"length {rew.shape[0]} does not match observations ({t})",
                                   source=where, field="rewards", index=row + min(rew.shape[0], t))
            term = (np.zeros(t, bool) if ep.get("terminals") is None
                    else _as_flags(ep["terminals"], "terminals", where, t))
            tout = (np.zeros(t, bool) if ep.get("timeouts") is None
                    else _as_flags(ep["timeouts"], "timeouts", where, t))
            early = np.flatnonzero((term | tout)[:-1])
            if early.size:
                raise DatasetError("episode ends before its last step (split it into two episodes)",
                                   source=where, field="terminals" if term[early[0]] else "timeouts",
                                   index=row + int(early[0]))
            tout = tout.copy()
            tout[-1] = not term[-1]
            cols["observations"].append(obs)
            cols["actions"].append(act)
            cols["rewards"].append(rew)
            cols["terminals"].append(term)
            cols["timeouts"].append(tout)
            if has_next[0]:
                cols["next_observations"].append(
                    _as_numeric(ep["next_observations"], "next_observations", where, 2))
            ep_infos = ep.get("infos", {}) or {}
            if sorted(ep_infos) != info_keys:
                raise DatasetError(f"infos keys {sorted(ep_infos)} differ from episode 0's {info_keys}",
                                   source=where, field="infos", index=row)
            for key in info_keys:
                info_cols.setdefault(key, []).append(np.asarray(ep_infos[key]))
            row += t

        def cat(parts, field):
            try:
                return np.concatenate(parts, axis=0)
            except ValueError as err:  # trailing dims differ between episodes
                raise DatasetError(f"episodes disagree on shape: {err}", source=source,
                                   field=field) from None

        return cls.from_arrays(
            cat(cols["observations"], "observations"), cat(cols["actions"], "actions"),
            cat(cols["rewards"], "rewards"), cat(cols["terminals"], "terminals"),
            cat(cols["timeouts"], "timeouts"),
            infos={k: cat(v, f"infos/{k}") for k, v in info_cols.items()},
            next_observations=cat(cols["next_observations"], "next_observations") if has_next[0] else None,
            action_low=action_low, action_high=action_high, source=source, validate=validate)

    # ---------------------------------------------------------------- episode structure
    def __repr__(self) -> str:
        extras = [f"infos={sorted(self.infos)}"] if self.infos else []
        if self.next_observations is not None:
            extras.append("next_observations")
        if self.action_low is not None or self.action_high is not None:
            extras.append("action bounds")
        return (f"Dataset({self.source!r}: {len(self)} transitions, {self.num_episodes} episodes, "
                f"obs {self.obs_dim}, action {self.action_dim}"
                + "".join(f", {e}" for e in extras) + ")")

    def __len__(self) -> int:
        return int(self.observations.shape[0])

    @property
    def num_transitions(self) -> int:
        return len(self)

    @property
    def dones(self) -> np.ndarray:
        """(N,) bool: step i closes its episode (terminal, time-out, or the final row)."""
        done = self.terminals | self.timeouts
        if len(done) and not done[-1]:
            done = done.copy()
            done[-1] = True
        return done

    @cached_property
    def episode_ends(self) -> np.ndarray:
        """(E,) int64, exclusive end row of each episode."""
        return (np.flatnonzero(self.dones) + 1).astype(np.int64)

    @cached_property
    def episode_starts(self) -> np.ndarray:
        """(E,) int64, first row of each episode."""
        return np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)

    @property
    def num_episodes(self) -> int:
        return int(self.episode_ends.shape[0])

    @property
    def episode_lengths(self) -> np.ndarray:
        return self.episode_ends - self.episode_starts

    @cached_property
    def row_episode_end(self) -> np.ndarray:
        """(N,) int64: the exclusive end row of the episode that row i belongs to."""
        return np.repeat(self.episode_ends, self.episode_lengths)

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def action_dim(self) -> int:
        return int(self.actions.shape[1])

    def episode(self, e: int) -> dict[str, Any]:
        """Episode `e` as a dict in `from_episodes` form (views, not copies)."""
        s, t = int(self.episode_starts[e]), int(self.episode_ends[e])
        out: dict[str, Any] = {"observations": self.observations[s:t], "actions": self.actions[s:t],
                               "rewards": self.rewards[s:t], "terminals": self.terminals[s:t],
                               "timeouts": self.timeouts[s:t],
                               "infos": {k: v[s:t] for k, v in self.infos.items()}}
        if self.next_observations is not None:
            out["next_observations"] = self.next_observations[s:t]
        return out

    def select_episodes(self, indices: Sequence[int] | np.ndarray, source: str | None = None) -> Dataset:
        """A new Dataset holding episodes `indices` (in the given order)."""
        indices = np.asarray(indices, np.int64)
        if indices.size == 0:
            raise DatasetError("no episodes selected", source=self.source, field="episodes")
        lengths = self.episode_lengths[indices]
        # rows of the chosen episodes, built without a Python loop over episodes
        offsets = np.repeat(self.episode_starts[indices] - np.cumsum(lengths) + lengths, lengths)
        rows = offsets + np.arange(int(lengths.sum()))
        return self._take_rows(rows, self.timeouts, source)

    def _take_rows(self, rows: np.ndarray, timeouts: np.ndarray, source: str | None,
                   terminals: np.ndarray | None = None, rewards: np.ndarray | None = None) -> Dataset:
        """Rows `rows` of every field, with `timeouts` (N,) for the time-out flags (and `terminals`,
        `rewards` (N,) in place of the dataset's, when given); the dataset's unflagged last row
        becomes a time-out, so every episode stays closed."""
        terminals = self.terminals if terminals is None else terminals
        rewards = self.rewards if rewards is None else rewards
        timeouts = (timeouts | (self.dones & ~terminals))[rows]
        return dataclasses.replace(
            self, observations=self.observations[rows], actions=self.actions[rows],
            rewards=rewards[rows], terminals=terminals[rows], timeouts=timeouts,
            infos={k: v[rows] for k, v in self.infos.items()},
            next_observations=None if self.next_observations is None else self.next_observations[rows],
            source=self.source if source is None else source)

    def first_rows(self, bad: Any) -> np.ndarray:
        """(E,) int64: each episode's first row where `bad` (N,) is True, or its end row when none is."""
        bad = np.asarray(bad, bool)
        if bad.shape != (len(self),):
            raise DatasetError(f"`bad` has shape {bad.shape}, the dataset has {len(self)} rows",
                               source=self.source, field="bad")
        first = self.episode_ends.copy()
        hits = np.flatnonzero(bad)
        np.minimum.at(first, np.repeat(np.arange(self.num_episodes), self.episode_lengths)[hits], hits)
        return first

    def cut_episodes(self, bad: Any, before: int = 0, source: str | None = None,
                     terminal_reward: float | None = None) -> Dataset:
        """A new Dataset: each episode up to its first row where `bad` (N,) is True, and `before`
        rows less (what led up to it). A cut episode's new last row is flagged a time-out;
        episodes left with no row are dropped (DatasetError if none is left).
        `terminal_reward` instead makes that row a terminal with this reward: with `before` 0 it is
        the step into the first bad state, so the bad state ends the episode (no bootstrap)."""
        bad = np.asarray(bad, bool)
        if bad.shape != (len(self),):
            raise DatasetError(f"cut_episodes: `bad` has shape {bad.shape}, the dataset has {len(self)} rows",
                               source=self.source, field="bad")
        if before < 0:
            raise ConfigError(f"cut_episodes: before={before} must be >= 0")
        if terminal_reward is not None and not np.isfinite(terminal_reward):
            raise ConfigError(f"cut_episodes: terminal_reward={terminal_reward} must be finite")
        starts, ends = self.episode_starts, self.episode_ends
        episode_of = np.repeat(np.arange(self.num_episodes), self.episode_lengths)
        first_bad = self.first_rows(bad)
        new_end = np.where(first_bad < ends, np.maximum(first_bad - before, starts), ends)
        rows = np.flatnonzero(np.arange(len(self)) < new_end[episode_of])
        if rows.size == 0:
            raise DatasetError("cut_episodes: every episode was cut to nothing", source=self.source, field="episodes")
        timeouts = self.timeouts.copy()
        last = new_end[(new_end < ends) & (new_end > starts)] - 1  # the new last row of each cut episode
        if terminal_reward is None:
            timeouts[last] = True
            return self._take_rows(rows, timeouts, source)
        terminals, rewards = self.terminals.copy(), self.rewards.copy()
        terminals[last], rewards[last] = True, terminal_reward
        return self._take_rows(rows, timeouts, source, terminals=terminals, rewards=rewards)

    def split_episodes(self, val_fraction: float, seed: int = 0) -> tuple[Dataset, Dataset]:
        """Random split by whole episodes -> (train, val); both keep the original episode order.
        Val gets round(val_fraction * E) episodes, at least one, and train keeps at least one."""
        if not 0.0 < val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
        n_ep = self.num_episodes
        if n_ep < 2:
            raise DatasetError(f"cannot split {n_ep} episode(s) into train and val",
                               source=self.source, field="episodes")
        n_val = min(max(1, int(round(val_fraction * n_ep))), n_ep - 1)
        perm = np.random.default_rng(seed).permutation(n_ep)
        val_idx, train_idx = np.sort(perm[:n_val]), np.sort(perm[n_val:])
        return (self.select_episodes(train_idx, f"{self.source} [train]"),
                self.select_episodes(val_idx, f"{self.source} [val]"))

    # ---------------------------------------------------------------- checks and device
    def validate(self) -> Dataset:
        """Raise DatasetError (naming source, field and first bad row) on unusable content."""
        src = self.source
        n = len(self)
        if n == 0:
            raise DatasetError("empty dataset (0 transitions)", source=src, field="observations")
        for field in ("observations", "actions", "next_observations"):
            arr = getattr(self, field)
            if arr is None:
                continue
            if arr.ndim != 2:
                raise DatasetError(f"wrong ndim: shape {arr.shape}, expected 2 dims", source=src,
                                   field=field)
            if arr.shape[0] != n:
                raise DatasetError(f"length {arr.shape[0]} does not match observations ({n})",
                                   source=src, field=field, index=min(arr.shape[0], n))
        for field in ("rewards", "terminals", "timeouts"):
            arr = getattr(self, field)
            if arr.shape != (n,):
                raise DatasetError(f"shape {arr.shape}, expected ({n},)", source=src, field=field,
                                   index=min(arr.shape[0], n) if arr.ndim else None)
        for key, arr in self.infos.items():
            if arr.ndim == 0 or arr.shape[0] != n:
                raise DatasetError(f"shape {arr.shape} does not have {n} rows", source=src,
                                   field=f"infos/{key}")
        for field in ("observations", "actions", "rewards", "next_observations"):
            arr = getattr(self, field)
            if arr is not None:
                bad = _first_nonfinite_row(arr)
                if bad is not None:
                    raise DatasetError(f"NaN or inf (value {arr[bad].tolist()})", source=src,
                                       field=field, index=bad)
        if self.action_low is not None or self.action_high is not None:
            low = -np.inf if self.action_low is None else self.action_low
            high = np.inf if self.action_high is None else self.action_high
            for name, bound in (("action_low", low), ("action_high", high)):
                if np.shape(bound) not in ((), self.actions.shape[1:]) or np.isnan(bound).any():
                    raise DatasetError(f"bounds of shape {np.shape(bound)} (expected "
                                       f"{self.actions.shape[1:]}, no NaN)", source=src, field=name)
            if np.any(np.asarray(low) > np.asarray(high)):
                raise DatasetError(f"action_low {np.asarray(low).tolist()} exceeds action_high "
                                   f"{np.asarray(high).tolist()}", source=src, field="action_low")
            outside = ((self.actions < low - _BOUND_TOL) | (self.actions > high + _BOUND_TOL)).any(axis=1)
            rows = np.flatnonzero(outside)
            if rows.size:
                i = int(rows[0])
                raise DatasetError(f"action {self.actions[i].tolist()} outside the declared bounds "
                                   f"low={np.asarray(low).tolist()} high={np.asarray(high).tolist()}; "
                                   f"{rows.size} rows affected", source=src, field="actions", index=i)
        return self

    def to_device(self, c: int, *, allow_terminal_tail: bool = False) -> DeviceData:
        """Move the arrays to the default JAX device together with the window starts for `c`."""
        from opal_jax.data.windows import device_data
        return device_data(self, c, allow_terminal_tail=allow_terminal_tail)
