"""Small files in each real on-disk layout, written the way the original tools write them
(D4RL's npify + gzip h5py datasets, Minari's HDF5Storage + metadata.json, OGBench's np.savez
with an extra final-state row per trajectory)."""

from __future__ import annotations

import hashlib
import json
import os

import h5py
import numpy as np


def sha256(path: str) -> str:
    """Hash of a file, or of every file under a directory (sorted), to prove nothing was written."""
    h = hashlib.sha256()
    paths = [path] if os.path.isfile(path) else sorted(
        os.path.join(d, f) for d, _, fs in os.walk(path) for f in fs)
    for p in paths:
        h.update(p.encode())
        with open(p, "rb") as fh:
            h.update(fh.read())
    return h.hexdigest()


def episode_arrays(lengths, terminal_last, obs_dim=3, act_dim=2, seed=0):
    """Flat arrays for episodes of `lengths`; observations[:, 0] = row, [:, 1] = episode id so a
    window's rows can be checked. Episode e ends in a terminal iff terminal_last[e]."""
    rng = np.random.default_rng(seed)
    n = int(sum(lengths))
    ep_id = np.repeat(np.arange(len(lengths)), lengths)
    obs = rng.normal(size=(n, obs_dim)).astype(np.float32)
    obs[:, 0] = np.arange(n)
    obs[:, 1] = ep_id
    ends = np.cumsum(lengths) - 1
    terminals = np.zeros(n, bool)
    timeouts = np.zeros(n, bool)
    for e, end in enumerate(ends):
        (terminals if terminal_last[e] else timeouts)[end] = True
    return {
        "observations": obs,
        "actions": rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32),
        "terminals": terminals,
        "timeouts": timeouts,
    }


def write_d4rl_file(path, arrays, infos=None, drop=(), overrides=None, metadata=True):
    """A D4RL-style HDF5 file: float32 arrays, bool terminals/timeouts, infos/* subgroup, gzip."""
    data = dict(arrays)
    data.update(overrides or {})
    with h5py.File(path, "w") as f:
        for k, v in data.items():
            if k in drop:
                continue
            v = np.asarray(v)
            if v.dtype.kind not in "US":
                v = v.astype(np.bool_ if k in ("terminals", "timeouts") else np.float32)
                f.create_dataset(k, data=v, compression="gzip")
            else:
                f.create_dataset(k, data=v.astype("S"))
        for k, v in (infos or {}).items():
            f.create_dataset(f"infos/{k}", data=np.asarray(v, np.float32), compression="gzip")
        if metadata:
            f.create_dataset("metadata/algorithm", data="test-policy", dtype=h5py.string_dtype())
    return path


def write_minari_dir(root, episodes, dict_obs=False, action_bounds=(-1.0, 1.0), infos_rows_plus_one=True):
    """A Minari dataset directory: <root>/data/main_data.hdf5 with one `episode_<i>` group per
    episode (observations T+1 rows, or a dict group of them), and <root>/data/metadata.json
    holding the serialised spaces. Each episode dict: obs (T+1, d) or dict of them, actions (T, da),
    rewards, terminations, truncations, optional infos {name: (T+1, ...)}."""
    data_dir = os.path.join(root, "data")
    os.makedirs(data_dir, exist_ok=True)
    total = 0
    with h5py.File(os.path.join(data_dir, "main_data.hdf5"), "w", track_order=True) as f:
        for i, ep in enumerate(episodes):
            g = f.create_group(f"episode_{i}")
            g.attrs["id"] = i
            g.attrs["seed"] = 100 + i
            t = len(ep["actions"])
            g.attrs["total_steps"] = t
            total += t
            if isinstance(ep["observations"], dict):
                og = g.create_group("observations")
                for k, v in ep["observations"].items():  # insertion order, like the env's dict
                    og.create_dataset(k, data=v, chunks=True, maxshape=(None, *np.shape(v)[1:]))
            else:
                g.create_dataset("observations", data=ep["observations"], chunks=True,
                                 maxshape=(None, *np.shape(ep["observations"])[1:]))
            for k in ("actions", "rewards", "terminations", "truncations"):
                v = np.asarray(ep[k])
                g.create_dataset(k, data=v, chunks=True, maxshape=(None, *v.shape[1:]))
            ig = g.create_group("infos")
            for k, v in (ep.get("infos") or {}).items():
                v = np.asarray(v)
                if not infos_rows_plus_one:
                    v = v[1:]
                ig.create_dataset(k, data=v, chunks=True, maxshape=(None, *v.shape[1:]))
    da = np.shape(episodes[0]["actions"])[1]
    low, high = action_bounds
    action_space = json.dumps({"type": "Box", "dtype": "float32", "shape": [da],
                               "low": [low] * da, "high": [high] * da})
    meta = {"total_episodes": len(episodes), "total_steps": total, "data_format": "hdf5",
            "observation_space": json.dumps({"type": "Dict" if dict_obs else "Box"}),
            "action_space": action_space, "dataset_id": "test/fixture-v0", "minari_version": "0.5.4"}
    with open(os.path.join(data_dir, "metadata.json"), "w") as fh:
        json.dump(meta, fh)
    return root


def write_ogbench_npz(path, traj_lengths, obs_dim=4, act_dim=2, seed=0, masks=None):
    """An OGBench .npz: each trajectory of L transitions is stored as L+1 rows (the final state
    with a don't-care action) and `terminals` = 1 on that extra row. obs[:, 0] = trajectory id,
    obs[:, 1] = step within the trajectory (0..L)."""
    rng = np.random.default_rng(seed)
    obs, act, term, qpos, qvel = [], [], [], [], []
    for e, length in enumerate(traj_lengths):
        o = rng.normal(size=(length + 1, obs_dim)).astype(np.float32)
        o[:, 0] = e
        o[:, 1] = np.arange(length + 1)
        obs.append(o)
        act.append(rng.uniform(-1, 1, size=(length + 1, act_dim)).astype(np.float32))
        t = np.zeros(length + 1, np.float32)
        t[-1] = 1.0
        term.append(t)
        qpos.append(o[:, :3] * 2)
        qvel.append(o[:, 1:3] * 3)
    out = {"observations": np.concatenate(obs), "actions": np.concatenate(act),
           "terminals": np.concatenate(term), "qpos": np.concatenate(qpos),
           "qvel": np.concatenate(qvel)}
    if masks is not None:
        out["masks"] = masks
    np.savez(path, **out)
    return path, out
