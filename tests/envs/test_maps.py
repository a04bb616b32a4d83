"""Maze maps: SPEC §5 conventions and the merged wall boxes."""

from __future__ import annotations

import numpy as np
import pytest

from opal_jax.envs import maps
from opal_jax.errors import ConfigError

pytestmark = pytest.mark.timeout(60)


@pytest.mark.parametrize("name,goal_xy,horizon", [("umaze", (0, 8), 700), ("medium", (20, 20), 1000),
                                                  ("large", (32, 24), 1000)])
def test_spec_conventions(name, goal_xy, horizon):
    m = maps.get_maze(name)
    assert m.reset_cell == (1, 1)
    np.testing.assert_allclose(m.reset_xy, (0, 0))
    np.testing.assert_allclose(m.eval_goal_xy, goal_xy)
    assert m.horizon == horizon
    # xy = (4 j - 4, 4 i - 4)
    cells = m.free_cells
    np.testing.assert_allclose(m.cell_to_xy(cells), np.stack([4 * cells[:, 1] - 4, 4 * cells[:, 0] - 4], 1))


@pytest.mark.parametrize("name", ["umaze", "medium", "large"])
def test_xy_to_cell_is_the_square_around_the_centre(name):
    m = maps.get_maze(name)
    rng = np.random.default_rng(0)
    cells = m.free_cells
    offsets = rng.uniform(-1.99, 1.99, size=(len(cells), 2))
    got = m.xy_to_cell(m.cell_to_xy(cells) + offsets)
    np.testing.assert_array_equal(got, cells)


@pytest.mark.parametrize("name", ["umaze", "medium", "large"])
def test_wall_boxes_cover_exactly_the_walls(name):
    m = maps.get_maze(name)
    covered = np.zeros(m.shape, int)
    for cx, cy, hx, hy in m.wall_boxes:
        lo = m.xy_to_cell(np.array([cx - hx + 1.0, cy - hy + 1.0]))
        hi = m.xy_to_cell(np.array([cx + hx - 1.0, cy + hy - 1.0]))
        covered[lo[0]:hi[0] + 1, lo[1]:hi[1] + 1] += 1
        # box edges lie on cell boundaries
        for v in (cx - hx, cx + hx, cy - hy, cy + hy):
            assert (v + 2) % 4 == pytest.approx(0)
    np.testing.assert_array_equal(covered, m.walls.astype(int))  # disjoint and complete
    assert len(m.wall_boxes) <= m.walls.sum() / 2.5  # few boxes: far fewer than blocks


def test_merge_rectangles_known_answer():
    mask = np.array([[1, 1, 1], [1, 0, 1], [1, 1, 1]], bool)
    assert maps.merge_rectangles(mask) == [(0, 0, 0, 2), (1, 0, 2, 0), (1, 2, 2, 2), (2, 1, 2, 1)]


def test_bad_maps_raise():
    with pytest.raises(ConfigError, match="unknown maze"):
        maps.get_maze("huge")
    with pytest.raises(ConfigError, match="wall"):
        maps.Maze("x", maps.U_MAZE, eval_goal_cell=(2, 1), horizon=10)
