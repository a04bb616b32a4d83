"""Read offline-RL datasets in their real on-disk layouts into a `Dataset`.

Layouts (chosen from the path, or forced with `layout=`):
  d4rl     HDF5 file: observations, actions, rewards, terminals, [timeouts], [next_observations],
           [infos/*], [metadata/*]
  minari   dataset directory holding data/main_data.hdf5 (+ data/metadata.json), one group
           `episode_<i>` per episode with observations (T+1 rows), actions, rewards,
           terminations, truncations, [infos]
  ogbench  .npz without rewards: observations, actions, terminals (= trajectory ends), [qpos, qvel]
  npz      .npz with the D4RL keys (infos as `infos/<name>` keys)
Files are opened read-only and never written.
"""

from __future__ import annotations

import json
import os
import re
import warnings
from typing import Any

import numpy as np

from opal_jax.data.dataset import Dataset
from opal_jax.errors import DatasetError

LAYOUTS = ("d4rl", "minari", "ogbench", "npz")
D4RL_REQUIRED = ("observations", "actions", "rewards", "terminals")
DEFAULT_MAX_EPISODE_STEPS = 1000  # D4RL's registered default for the locomotion/antmaze envs


def detect_layout(path: str) -> str:
    """Which loader reads `path`; DatasetError if none does."""
    if os.path.isdir(path):
        if os.path.isfile(os.path.join(path, "data", "main_data.hdf5")) or os.path.isfile(
                os.path.join(path, "main_data.hdf5")):
            return "minari"
        raise DatasetError("directory is not a Minari dataset (no data/main_data.hdf5 inside)",
                           source=path)
    if not os.path.exists(path):
        raise DatasetError("no such file or directory", source=path)
    lower = path.lower()
    if lower.endswith((".hdf5", ".h5", ".hdf")):
        with _open_h5(path) as f:
            if any(re.fullmatch(r"episode_\d+", k) for k in f.keys()):
                return "minari"
        return "d4rl"
    if lower.endswith(".npz"):
        with _open_npz(path) as f:
            keys = set(f.files)
        if "rewards" in keys or "timeouts" in keys:
            return "npz"
        if {"observations", "actions", "terminals"} <= keys:
            return "ogbench"
        return "npz"  # let the npz loader name the missing key
    raise DatasetError(f"unknown dataset layout (expected a D4RL .hdf5/.h5 file, a Minari dataset "
                       f"directory, or an OGBench/plain .npz; layouts: {', '.join(LAYOUTS)})",
                       source=path)


def load_dataset(path: str | os.PathLike, *, layout: str | None = None,
                 max_episode_steps: int = DEFAULT_MAX_EPISODE_STEPS,
                 obs_jump_threshold: float | None = None, action_low=None, action_high=None,
                 validate: bool = True) -> Dataset:
    """Load `path` into a Dataset.

    max_episode_steps / obs_jump_threshold: only used to infer episode ends of D4RL-layout files
        without `timeouts` (see `infer_timeouts`).
    action_low / action_high: declared action bounds to check (default: those stored in the file
        — D4RL `metadata/action_low|high` as our writer stores them, Minari's Box action space).
    """
    path = os.fspath(path)
    layout = layout or detect_layout(path)
    if layout not in LAYOUTS:
        raise DatasetError(f"unknown layout {layout!r} (choose from {', '.join(LAYOUTS)})", source=path)
    if layout == "d4rl":
        arrays = _read_d4rl(path)
    elif layout == "npz":
        arrays = _read_npz(path)
    elif layout == "ogbench":
        arrays = _read_ogbench(path)
    else:
        return _load_minari(path, action_low=action_low, action_high=action_high, validate=validate)
    if arrays.get("timeouts") is None:
        arrays["timeouts"] = infer_timeouts(arrays, max_episode_steps=max_episode_steps,
                                            obs_jump_threshold=obs_jump_threshold, source=path)
    low = action_low if action_low is not None else arrays.pop("action_low", None)
    high = action_high if action_high is not None else arrays.pop("action_high", None)
    arrays.pop("action_low", None)
    arrays.pop("action_high", None)
    return Dataset.from_arrays(**arrays, action_low=low, action_high=high, source=path,
                               validate=validate)


# ------------------------------------------------------------------------ episode-end inference
def infer_timeouts(arrays: dict[str, Any], *, max_episode_steps: int = DEFAULT_MAX_EPISODE_STEPS,
                   obs_jump_threshold: float | None = None, source: str = "<arrays>") -> np.ndarray:
    """Episode ends for files without `timeouts` (old D4RL v0 files).

    Rule (D4RL's `qlearning_dataset` for files without timeouts): a step counter runs from each
    episode start and is reset by a terminal; the step where it reaches `max_episode_steps` is a
    time-out. (D4RL's loop restarts the counter at 1 instead of 0 after a terminal, an off-by-one
    we do not copy.) Two more signals are added when available:
      * `next_observations` stored in the file: wherever next_observations[i] != observations[i+1]
        the data jumped to a new episode, so i is a time-out;
      * `obs_jump_threshold`: a time-out where the first two observation dims (the xy position in
        maze tasks; D4RL antmaze resets move the ant) move more than this between rows.
    Emits a warning that says which rules applied and how many ends each found.
    """
    n = np.asarray(arrays["observations"]).shape[0]
    terminals = np.asarray(arrays["terminals"]).reshape(n, -1)[:, 0] != 0
    timeouts = np.zeros(n, bool)
    # position of each row inside its terminal-delimited segment, without a Python loop
    seg_start = np.zeros(n, np.int64)
    after_term = np.flatnonzero(terminals[:-1]) + 1
    seg_start[after_term] = after_term
    seg_start = np.maximum.accumulate(seg_start)
    step = np.arange(n) - seg_start
    by_counter = ((step + 1) % max_episode_steps == 0) & ~terminals
    timeouts |= by_counter
    notes = [f"step counter (max_episode_steps={max_episode_steps}): {int(by_counter.sum())} ends"]
    obs = np.asarray(arrays["observations"], np.float32)
    nxt = arrays.get("next_observations")
    if nxt is not None and n > 1:
        nxt = np.asarray(nxt, np.float32)
        if nxt.shape == obs.shape:
            jump = np.zeros(n, bool)
            jump[:-1] = ~np.all(np.isclose(nxt[:-1], obs[1:], rtol=1e-5, atol=1e-6), axis=1)
            jump &= ~terminals
            timeouts |= jump
            notes.append(f"next_observations[i] != observations[i+1]: {int(jump.sum())} ends")
    if obs_jump_threshold is not None and n > 1:
        dist = np.linalg.norm(obs[1:, :2] - obs[:-1, :2], axis=1)
        jump = np.zeros(n, bool)
        jump[:-1] = dist > obs_jump_threshold
        jump &= ~terminals
        timeouts |= jump
        notes.append(f"xy jump > {obs_jump_threshold}: {int(jump.sum())} ends")
    warnings.warn(f"{source}: no 'timeouts' field; inferred episode ends as D4RL's qlearning_dataset "
                  f"does: {'; '.join(notes)}; {int(timeouts.sum())} time-outs in total",
                  stacklevel=3)
    return timeouts


# ------------------------------------------------------------------------ D4RL HDF5 and npz
def _open_h5(path: str):
    import h5py
    try:
        return h5py.File(path, "r")
    except OSError as err:
        raise DatasetError(f"cannot open as HDF5: {err}", source=path) from None


def _read_d4rl(path: str) -> dict[str, Any]:
    import h5py
    with _open_h5(path) as f:
        for key in D4RL_REQUIRED:
            if key not in f:
                raise DatasetError(f"missing key (file has: {', '.join(sorted(f.keys()))})",
                                   source=path, field=key)
            if not isinstance(f[key], h5py.Dataset):
                raise DatasetError("is a group, expected an array", source=path, field=key)
        out: dict[str, Any] = {k: f[k][()] for k in D4RL_REQUIRED}
        for key in ("timeouts", "next_observations"):
            out[key] = f[key][()] if key in f else None
        n = out["observations"].shape[0] if out["observations"].ndim else 0
        out["infos"] = _read_h5_group(f["infos"], n, path, "infos") if "infos" in f else {}
        if isinstance(f.get("metadata"), h5py.Group):
            for bound in ("action_low", "action_high"):
                if bound in f["metadata"]:
                    out[bound] = f["metadata"][bound][()]
    return out


def read_metadata(path: str) -> dict[str, Any]:
    """The scalar entries (strings, numbers) of a D4RL-layout HDF5 file's `metadata/` group, e.g.
    {'integrator': 'RK4', 'seed': 0} from `data generate`; {} for a file without one or for
    another format (a Minari directory, a .npz)."""
    import h5py

    if not (os.path.isfile(path) and h5py.is_hdf5(path)):
        return {}
    out: dict[str, Any] = {}
    with _open_h5(path) as f:
        meta = f.get("metadata")
        if not isinstance(meta, h5py.Group):
            return {}
        for k, v in meta.items():
            if isinstance(v, h5py.Dataset) and v.shape == ():
                x = v[()]
                out[k] = x.decode() if isinstance(x, bytes) else x.item() if hasattr(x, "item") else x
    return out


def _read_h5_group(group, n: int, source: str, prefix: str,
                   extra_row: bool = False) -> dict[str, np.ndarray]:
    """Numeric datasets of an HDF5 group (recursively, names joined with '/') with n rows (or
    n + 1 with `extra_row`, trimmed to the first n). Anything else is skipped with a warning."""
    import h5py
    found: dict[str, np.ndarray] = {}
    ok_rows = (n, n + 1) if extra_row else (n,)

    def visit(name, obj):
        if not isinstance(obj, h5py.Dataset):
            return
        if obj.dtype.kind not in "biuf" or obj.ndim == 0 or obj.shape[0] not in ok_rows:
            warnings.warn(f"{source}: skipping {prefix}/{name} (dtype {obj.dtype}, shape {obj.shape};"
                          f" need a numeric array with {n} rows)", stacklevel=4)
            return
        found[name] = obj[:n]

    group.visititems(visit)
    return found


def _read_npz(path: str) -> dict[str, Any]:
    with _open_npz(path) as f:
        keys = set(f.files)
        for key in ("observations", "actions"):
            if key not in keys:
                raise DatasetError(f"missing key (file has: {', '.join(sorted(keys))})", source=path,
                                   field=key)
        if "terminals" not in keys and "timeouts" not in keys:
            raise DatasetError("missing key: a plain .npz needs 'terminals' and/or 'timeouts'",
                               source=path, field="terminals")
        out: dict[str, Any] = {k: f[k] for k in ("observations", "actions")}
        for key in ("rewards", "terminals", "timeouts", "next_observations"):
            out[key] = f[key] if key in keys else None
        infos = {}
        for key in sorted(keys):
            if key.startswith(("infos/", "infos.")):
                infos[key[6:]] = f[key]
        for bound in ("action_low", "action_high"):
            if bound in keys:
                out[bound] = f[bound]
        out["infos"] = infos
    if out["rewards"] is None:
        warnings.warn(f"{path}: no 'rewards' field; rewards set to 0", stacklevel=3)
    return out


def _open_npz(path: str):
    try:
        f = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise DatasetError(f"cannot open as .npz: {err}", source=path) from None
    if not isinstance(f, np.lib.npyio.NpzFile):
        raise DatasetError("is a single .npy array, not an .npz archive of named arrays", source=path)
    return _CheckedNpz(f, path)


class _CheckedNpz:
    """NpzFile whose item access turns 'object arrays need pickle' into a DatasetError."""

    def __init__(self, f, path: str):
        self._f, self._path, self.files = f, path, f.files

    def __getitem__(self, key: str) -> np.ndarray:
        try:
            return self._f[key]
        except ValueError as err:  # object arrays: never unpickle data from a file
            raise DatasetError(f"wrong dtype: cannot read without pickle ({err})", source=self._path,
                               field=key) from None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()


def _read_ogbench(path: str) -> dict[str, Any]:
    """OGBench stores each trajectory with its final state as an extra row whose `terminals` is 1
    (that row's action has no successor). As OGBench's own `load_dataset` (regular mode), drop
    those rows, take next_observations from the following row, and mark the row before as the
    episode end. The ends are time-outs (the recording stopped; the tasks never terminate), so
    `terminals` is all False — unless a `masks` key is present, where masks == 0 marks a real
    terminal. OGBench has no rewards: they are zeros (a warning says so)."""
    with _open_npz(path) as f:
        keys = set(f.files)
        for key in ("observations", "actions", "terminals"):
            if key not in keys:
                raise DatasetError(f"missing key (file has: {', '.join(sorted(keys))})", source=path,
                                   field=key)
        obs, actions, ends = f["observations"], f["actions"], f["terminals"]
        extra = {k: f[k] for k in ("qpos", "qvel", "button_states", "masks", "rewards") if k in keys}
    n = obs.shape[0] if obs.ndim else 0
    for name, arr in (("actions", actions), ("terminals", ends)):
        if arr.ndim == 0 or arr.shape[0] != n:
            raise DatasetError(f"length {arr.shape[0] if arr.ndim else 0} does not match observations "
                               f"({n})", source=path, field=name)
    if obs.ndim != 2:
        raise DatasetError(f"wrong ndim: shape {obs.shape}; only flat state observations (N, ds) are "
                           "supported (not pixel datasets)", source=path, field="observations")
    if ends.dtype.kind not in "biuf":
        raise DatasetError(f"wrong dtype {ends.dtype}", source=path, field="terminals")
    ends = ends.reshape(n) != 0
    keep = ~ends
    if not keep.any():
        raise DatasetError("empty dataset: every row is a trajectory's final state", source=path,
                           field="terminals")
    rows = np.flatnonzero(keep)
    # the successor of a kept row is the next row (the final-state row at a trajectory's end); a
    # file cut after a kept row has no successor for that last row: it uses itself
    next_rows = np.minimum(rows + 1, n - 1)
    last_of_traj = np.concatenate([ends[1:], [True]])[keep]
    out: dict[str, Any] = {
        "observations": obs[keep], "actions": actions[keep], "next_observations": obs[next_rows],
        "timeouts": last_of_traj, "terminals": np.zeros(int(keep.sum()), bool),
        "infos": {k: extra[k][keep] for k in ("qpos", "qvel", "button_states") if k in extra},
    }
    if "masks" in extra:
        out["terminals"] = extra["masks"].reshape(n)[keep] == 0
        out["timeouts"] = last_of_traj & ~out["terminals"]
    if "rewards" in extra:
        out["rewards"] = extra["rewards"].reshape(n)[keep]
    else:
        out["rewards"] = None
        warnings.warn(f"{path}: OGBench layout has no rewards; rewards set to 0 (relabel them for "
                      "your task)", stacklevel=3)
    return out


# ------------------------------------------------------------------------ Minari
def _flatten_obs(node, source: str, field: str) -> np.ndarray:
    """A Minari observation node -> (T+1, d). Dict spaces (HDF5 groups) are flattened in sorted
    key order, recursively (e.g. achieved_goal, desired_goal, observation); tuple spaces
    (`_index_<i>` children) in index order."""
    import h5py
    if isinstance(node, h5py.Dataset):
        arr = node[()]
        if arr.ndim == 0:
            raise DatasetError("wrong ndim: scalar", source=source, field=field)
        return arr.reshape(arr.shape[0], -1)
    keys = list(node.keys())
    if keys and all(re.fullmatch(r"_index_\d+", k) for k in keys):
        keys.sort(key=lambda k: int(k.split("_")[-1]))
    else:
        keys.sort()
    parts = [_flatten_obs(node[k], source, f"{field}/{k}") for k in keys]
    if not parts:
        raise DatasetError("empty observation group", source=source, field=field)
    lengths = {p.shape[0] for p in parts}
    if len(lengths) != 1:
        raise DatasetError(f"dict observation parts have different lengths {sorted(lengths)}",
                           source=source, field=field)
    return np.concatenate([p.astype(np.float32) for p in parts], axis=1)


def minari_obs_keys(node, prefix: str = "") -> list[str]:
    """The flattening order `_flatten_obs` uses, as 'key' / 'key/sub' names (for docs, summaries)."""
    import h5py
    if isinstance(node, h5py.Dataset):
        return [prefix] if prefix else []
    keys = list(node.keys())
    if keys and all(re.fullmatch(r"_index_\d+", k) for k in keys):
        keys.sort(key=lambda k: int(k.split("_")[-1]))
    else:
        keys.sort()
    out = []
    for k in keys:
        out += minari_obs_keys(node[k], f"{prefix}/{k}" if prefix else k)
    return out


def _minari_bounds(data_dir: str) -> tuple[np.ndarray | None, np.ndarray | None]:
    meta_path = os.path.join(data_dir, "metadata.json")
    try:
        with open(meta_path) as fh:
            meta = json.load(fh)
        space = meta.get("action_space")
        space = json.loads(space) if isinstance(space, str) else space
        if not isinstance(space, dict) or space.get("type") != "Box":
            return None, None
        low = np.asarray(space["low"], np.float32).reshape(-1)
        high = np.asarray(space["high"], np.float32).reshape(-1)
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
            return None, None
        return low, high
    except (OSError, ValueError, KeyError, TypeError):
        return None, None


def _load_minari(path: str, *, action_low=None, action_high=None, validate: bool = True) -> Dataset:
    import h5py
    if os.path.isdir(path):
        data_dir = os.path.join(path, "data") if os.path.isdir(os.path.join(path, "data")) else path
        h5_path = os.path.join(data_dir, "main_data.hdf5")
    else:
        h5_path, data_dir = path, os.path.dirname(path)
    if not os.path.isfile(h5_path):
        raise DatasetError("Minari dataset without data/main_data.hdf5", source=path)
    file_low, file_high = _minari_bounds(data_dir)
    episodes = []
    with h5py.File(h5_path, "r") as f:
        names = [k for k in f.keys() if re.fullmatch(r"episode_\d+", k)]
        if not names:
            raise DatasetError("empty dataset: no episode_<i> groups", source=h5_path, field="episodes")
        names.sort(key=lambda k: int(k.split("_")[1]))
        for name in names:
            g = f[name]
            where = f"{h5_path} {name}"
            for key in ("observations", "actions", "rewards", "terminations", "truncations"):
                if key not in g:
                    raise DatasetError("missing key", source=where, field=key)
            if not isinstance(g["actions"], h5py.Dataset):
                raise DatasetError("dict/tuple action spaces are not supported", source=where,
                                   field="actions")
            obs = _flatten_obs(g["observations"], where, "observations")
            actions = g["actions"][()]
            t = actions.shape[0] if actions.ndim else 0
            if obs.shape[0] != t + 1:
                raise DatasetError(f"observations have {obs.shape[0]} rows; Minari stores one more "
                                   f"than actions ({t})", source=where, field="observations",
                                   index=min(obs.shape[0], t + 1))
            infos: dict[str, np.ndarray] = {}
            if "infos" in g:
                if isinstance(g["infos"], h5py.Group):
                    # infos hold the reset info too (T+1 rows): row i goes with observation i
                    infos = _read_h5_group(g["infos"], t, where, "infos", extra_row=True)
                else:
                    warnings.warn(f"{where}: infos stored as serialised dicts; not loaded", stacklevel=2)
            ep = {"observations": obs[:t], "next_observations": obs[1:], "actions": actions.reshape(t, -1),
                  "rewards": g["rewards"][()], "terminals": g["terminations"][()],
                  "timeouts": g["truncations"][()], "infos": infos}
            episodes.append(ep)
    keys0 = sorted(episodes[0]["infos"])
    for ep in episodes:  # keep only info keys every episode has
        if sorted(ep["infos"]) != keys0:
            common = set(keys0).intersection(*[set(e["infos"]) for e in episodes])
            for e in episodes:
                e["infos"] = {k: e["infos"][k] for k in sorted(common)}
            break
    # a Minari episode ends at its last step even when neither flag is set (recording stopped)
    return Dataset.from_episodes(
        episodes, action_low=file_low if action_low is None else action_low,
        action_high=file_high if action_high is None else action_high, source=h5_path,
        validate=validate)

