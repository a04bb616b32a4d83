"""Write a Dataset as a D4RL-layout HDF5 file, readable by `d4rl`'s `get_dataset` / plain h5py.

As D4RL's own dataset scripts (`npify` + gzip `create_dataset`): top-level observations,
actions, rewards, terminals, timeouts (+ next_observations if present), infos/<name> datasets,
float32 everywhere except terminals/timeouts (bool) and integer infos; `metadata/<name>` holds
scalars and strings (D4RL keeps e.g. metadata/algorithm there) plus the action bounds.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping
from typing import Any

import numpy as np

from opal_jax.data.dataset import Dataset


def _d4rl_dtype(arr: np.ndarray) -> np.ndarray:
    if arr.dtype == np.bool_ or arr.dtype.kind in "iu":
        return arr
    return arr.astype(np.float32, copy=False)


def write_d4rl(dataset: Dataset, path: str | os.PathLike, metadata: Mapping[str, Any] | None = None,
               *, compression: str | None = "gzip") -> str:
    """Write `dataset` to `path` (D4RL layout) and return the path. The file is written to a
    temporary name beside `path` and renamed into place, so a crash never leaves a half file and
    an existing file is replaced whole."""
    import h5py

    path = os.fspath(path)
    parent = os.path.dirname(os.path.abspath(path))
    os.makedirs(parent, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".hdf5", dir=parent)
    os.close(fd)
    # gzip as D4RL's files; level 1: float data barely compresses further at higher levels, which
    # only cost write time (1e6 antmaze rows: minutes at the default level on a small CPU)
    kw = {"compression": compression, "compression_opts": 1} if compression == "gzip" else (
        {"compression": compression} if compression else {})
    try:
        with h5py.File(tmp, "w") as f:
            f.create_dataset("observations", data=dataset.observations.astype(np.float32), **kw)
            f.create_dataset("actions", data=dataset.actions.astype(np.float32), **kw)
            f.create_dataset("rewards", data=dataset.rewards.astype(np.float32), **kw)
            f.create_dataset("terminals", data=dataset.terminals.astype(np.bool_), **kw)
            # the final row always ends an episode; store that explicitly for other readers
            f.create_dataset("timeouts", data=(dataset.dones & ~dataset.terminals), **kw)
            if dataset.next_observations is not None:
                f.create_dataset("next_observations",
                                 data=dataset.next_observations.astype(np.float32), **kw)
            infos = f.create_group("infos")
            for name, arr in sorted(dataset.infos.items()):
                infos.create_dataset(name, data=_d4rl_dtype(np.asarray(arr)), **kw)
            meta = f.create_group("metadata")
            if dataset.action_low is not None:
                meta.create_dataset("action_low", data=np.asarray(dataset.action_low, np.float32))
            if dataset.action_high is not None:
                meta.create_dataset("action_high", data=np.asarray(dataset.action_high, np.float32))
            for name, value in (metadata or {}).items():
                if isinstance(value, str):
                    meta.create_dataset(name, data=value, dtype=h5py.string_dtype())
                else:
                    meta.create_dataset(name, data=np.asarray(value))
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual file mode
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path
