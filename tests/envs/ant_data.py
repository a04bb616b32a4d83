"""A toy AntMaze-shaped dataset whose second episode turns the ant over (shared by the tests of
`envs.antmaze.cut_flips`, `pretrain --cut-flips`, `offline --flip-terminal` and `latent_stats
--by-flips`)."""

from __future__ import annotations

import numpy as np

from opal_jax.data import Dataset


def flipping_ant_dataset(actions: np.ndarray | None = None, rewards: np.ndarray | None = None,
                         upright_again: tuple[int, ...] = ()) -> Dataset:
    """Two episodes of 20 rows (29-d AntMaze observations, 8-d actions, zeros unless given): the
    torso is upright everywhere except rows 25-39, where episode 1 lies on its back, less the
    rows in `upright_again`."""
    rng = np.random.default_rng(0)
    obs = rng.normal(scale=0.1, size=(40, 29)).astype(np.float32)
    obs[:, 3:7] = [1.0, 0.0, 0.0, 0.0]  # upright torso quaternion (w, x, y, z)
    obs[25:, 3:7] = [0.0, 1.0, 0.0, 0.0]  # episode 1 (rows 20-39) turns over at row 25
    for row in upright_again:
        obs[row, 3:7] = [1.0, 0.0, 0.0, 0.0]
    timeouts = np.zeros(40, bool)
    timeouts[[19, 39]] = True
    return Dataset.from_arrays(obs, np.zeros((40, 8), np.float32) if actions is None else actions,
                               rewards=rewards, timeouts=timeouts)
