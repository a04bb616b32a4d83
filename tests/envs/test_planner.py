"""BFS planner: shortest, wall-free paths for every pair of free cells; D4RL's waypoint rule."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from opal_jax.envs import maps
from opal_jax.envs.planner import get_planner

pytestmark = pytest.mark.timeout(120)
MAZES = ["umaze", "medium", "large"]


def _all_pairs_shortest(walls):
    """Floyd-Warshall over 4-connected free cells: an independent reference for BFS."""
    free = [tuple(c) for c in np.argwhere(~walls)]
    idx = {c: k for k, c in enumerate(free)}
    d = np.full((len(free), len(free)), np.inf)
    np.fill_diagonal(d, 0)
    for (i, j), k in idx.items():
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            if (i + di, j + dj) in idx:
                d[k, idx[(i + di, j + dj)]] = 1
    for m in range(len(free)):
        d = np.minimum(d, d[:, m:m + 1] + d[m:m + 1, :])
    return free, idx, d


@pytest.mark.parametrize("name", MAZES)
def test_paths_are_shortest_and_avoid_walls(name):
    p = get_planner(name)
    walls = p.maze.walls
    free, idx, d = _all_pairs_shortest(walls)
    for a, b in itertools.product(free, free):
        path = p.path(a, b)
        assert path[0] == a and path[-1] == b
        assert len(path) - 1 == d[idx[a], idx[b]], (a, b, path)
        for (i0, j0), (i1, j1) in zip(path, path[1:], strict=False):
            assert abs(i0 - i1) + abs(j0 - j1) == 1
            assert not walls[i1, j1]


@pytest.mark.parametrize("name", MAZES)
def test_waypoint_is_next_cell_centre_plus_noise_or_the_goal(name):
    p = get_planner(name)
    m = p.maze
    free, idx, d = _all_pairs_shortest(m.walls)
    cells = np.array(free)
    rng = np.random.default_rng(0)
    goal_cells = cells[rng.choice(len(cells), 5, replace=False)]
    wp_fn = jax.jit(jax.vmap(p.waypoint))
    for g in goal_cells:
        goal_xy = m.cell_to_xy(g) + np.array([0.3, 0.7], np.float32)
        xy = m.cell_to_xy(cells) + rng.uniform(-1.9, 1.9, size=(len(cells), 2)).astype(np.float32)
        keys = jax.random.split(jax.random.PRNGKey(int(g[0] * 100 + g[1])), len(cells))
        wps = np.asarray(wp_fn(jnp.asarray(xy), jnp.broadcast_to(jnp.asarray(goal_xy), xy.shape), keys))
        for c, wp in zip(cells, wps, strict=True):
            if tuple(c) == tuple(g):
                np.testing.assert_array_equal(wp, goal_xy)
                continue
            nxt = m.xy_to_cell(wp - 0.5)  # undo the mean of the U[0, 1)^2 noise
            noise = wp - m.cell_to_xy(nxt)
            assert np.all(noise >= 0) and np.all(noise < maps.GOAL_NOISE)
            assert abs(nxt[0] - c[0]) + abs(nxt[1] - c[1]) == 1
            assert d[idx[tuple(nxt)], idx[tuple(g)]] == d[idx[tuple(c)], idx[tuple(g)]] - 1
