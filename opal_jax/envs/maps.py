"""D4RL's AntMaze maps (SPEC §5) and the geometry shared by every maze environment.

Cell (i, j) is row i, column j of the map; its centre is at D4RL's
`xy = (j * s - x0, i * s - y0)` with scaling `s = 4` and `(x0, y0)` the reset cell's
`(j, i) * s`, so the robot starts at the origin. All three maps have the reset cell at (1, 1),
which gives SPEC's `xy = (4 j - 4, 4 i - 4)`.

Everything here is plain numpy and runs at construction time; the jittable pieces (waypoints,
goal sampling) take these arrays as constants.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from opal_jax.errors import ConfigError

R, G = "r", "g"

U_MAZE = (
    (1, 1, 1, 1, 1),
    (1, R, 0, 0, 1),
    (1, 1, 1, 0, 1),
    (1, G, 0, 0, 1),
    (1, 1, 1, 1, 1),
)

MEDIUM_MAZE = (
    (1, 1, 1, 1, 1, 1, 1, 1),
    (1, R, 0, 1, 1, 0, 0, 1),
    (1, 0, 0, 1, 0, 0, G, 1),
    (1, 1, 0, 0, 0, 1, 1, 1),
    (1, 0, 0, 1, 0, 0, 0, 1),
    (1, G, 1, 0, 0, 1, 0, 1),
    (1, 0, 0, 0, 1, G, 0, 1),
    (1, 1, 1, 1, 1, 1, 1, 1),
)

LARGE_MAZE = (
    (1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1),
    (1, R, 0, 0, 0, 1, G, 0, 0, 0, 0, 1),
    (1, 0, 1, 1, 0, 1, 0, 1, 0, 1, 0, 1),
    (1, 0, 0, 0, 0, G, 0, 1, 0, 0, G, 1),
    (1, 0, 1, 1, 1, 1, 0, 1, 1, 1, 0, 1),
    (1, 0, G, 1, 0, 1, 0, 0, 0, 0, 0, 1),
    (1, 1, 0, 1, 0, 1, 0, 1, 0, 1, 1, 1),
    (1, 0, 0, 1, G, 0, G, 1, 0, G, 0, 1),
    (1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1),
)

# D4RL evaluates on its *_TEST maps, whose single goal cell is this one (SPEC §5). The g cells in
# the training maps above are D4RL's multi-goal cells; they are kept for reference only.
EVAL_GOAL_CELL = {"umaze": (3, 1), "medium": (6, 6), "large": (7, 9)}
HORIZON = {"umaze": 700, "medium": 1000, "large": 1000}
LAYOUTS = {"umaze": U_MAZE, "medium": MEDIUM_MAZE, "large": LARGE_MAZE}

SCALING = 4.0
SUCCESS_RADIUS = 0.5  # D4RL: the goal is reached when the torso xy is within 0.5 of it
GOAL_NOISE = 0.25 * SCALING  # D4RL `_rowcol_to_xy(add_random_noise=True)`: U[0, 0.25 s)^2


@dataclasses.dataclass(frozen=True)
class Maze:
    """One maze map. Hashable (the layout is a tuple), so it can be closed over by jitted code."""

    name: str
    layout: tuple[tuple[int | str, ...], ...]
    eval_goal_cell: tuple[int, int]
    horizon: int
    scaling: float = SCALING

    def __post_init__(self):
        rows = {len(r) for r in self.layout}
        if len(rows) != 1:
            raise ConfigError(f"maze {self.name!r}: rows of different length {sorted(rows)}")
        if not self.is_free(self.eval_goal_cell):
            raise ConfigError(f"maze {self.name!r}: evaluation goal cell {self.eval_goal_cell} is a wall")
        border = np.concatenate([self.walls[0], self.walls[-1], self.walls[:, 0], self.walls[:, -1]])
        if not border.all():
            raise ConfigError(f"maze {self.name!r}: the border must be all walls")

    @functools.cached_property
    def walls(self) -> np.ndarray:
        """(H, W) bool, True where the cell is a wall."""
        return np.array([[c == 1 for c in row] for row in self.layout], dtype=bool)

    @property
    def shape(self) -> tuple[int, int]:
        return self.walls.shape

    @functools.cached_property
    def reset_cell(self) -> tuple[int, int]:
        cells = [(i, j) for i, row in enumerate(self.layout) for j, c in enumerate(row) if c == R]
        if len(cells) != 1:
            raise ConfigError(f"maze {self.name!r}: expected one reset cell 'r', found {len(cells)}")
        return cells[0]

    @functools.cached_property
    def goal_cells(self) -> np.ndarray:
        """(K, 2) the 'g' cells of the training map (D4RL's multi-goal cells)."""
        return np.array([(i, j) for i, row in enumerate(self.layout) for j, c in enumerate(row) if c == G],
                        dtype=np.int32).reshape(-1, 2)

    @functools.cached_property
    def free_cells(self) -> np.ndarray:
        """(F, 2) int32 (i, j) of every non-wall cell, row-major."""
        return np.argwhere(~self.walls).astype(np.int32)

    @functools.cached_property
    def cell_index(self) -> np.ndarray:
        """(H, W) int32: index into `free_cells`, -1 for walls."""
        idx = -np.ones(self.shape, dtype=np.int32)
        idx[tuple(self.free_cells.T)] = np.arange(len(self.free_cells), dtype=np.int32)
        return idx

    @functools.cached_property
    def play_cells(self) -> np.ndarray:
        """(P, 2) int32, row-major: the cells of the "play" protocol's fixed start/goal list —
        every dead end and junction (a free cell with one, or three or more, free
        4-neighbours), the reset cell and the evaluation goal cell (umaze 2, medium 8, large 12
        cells). D4RL's play data use hand-picked locations; ours follow one rule for every map."""
        def degree(c):
            return sum(self.is_free((c[0] + di, c[1] + dj)) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)))

        turns = [(int(c[0]), int(c[1])) for c in self.free_cells if degree(c) != 2]
        cells = sorted(set(turns) | {tuple(self.reset_cell), tuple(self.eval_goal_cell)})
        return np.array(cells, dtype=np.int32).reshape(-1, 2)

    def is_free(self, cell) -> bool:
        i, j = cell
        h, w = self.shape
        return 0 <= i < h and 0 <= j < w and not self.walls[i, j]

    @property
    def offset(self) -> np.ndarray:
        """(x0, y0): the reset cell's centre in D4RL's unshifted frame."""
        i, j = self.reset_cell
        return np.array([j * self.scaling, i * self.scaling], dtype=np.float32)

    def cell_to_xy(self, cells) -> np.ndarray:
        """(..., 2) (i, j) -> (..., 2) centre xy. Works on numpy and jax arrays."""
        cells = cells if hasattr(cells, "shape") else np.asarray(cells)
        i, j = cells[..., 0], cells[..., 1]
        x = j * self.scaling - self.offset[0]
        y = i * self.scaling - self.offset[1]
        return _stack(x, y, cells)

    def xy_to_cell(self, xy) -> np.ndarray:
        """(..., 2) xy -> (..., 2) int32 (i, j) of the cell whose square contains xy.

        D4RL's `_xy_to_rowcol` truncates `1 + xy / s`, which is half a cell off its own centres;
        we round to the nearest centre instead so that a cell is the square around its centre.
        Works on numpy and jax arrays; results are clipped to the map.
        """
        xy = xy if hasattr(xy, "shape") else np.asarray(xy, dtype=np.float32)
        xp = _array_module(xy)
        j = xp.floor((xy[..., 0] + self.offset[0]) / self.scaling + 0.5).astype(xp.int32)
        i = xp.floor((xy[..., 1] + self.offset[1]) / self.scaling + 0.5).astype(xp.int32)
        h, w = self.shape
        return xp.stack([xp.clip(i, 0, h - 1), xp.clip(j, 0, w - 1)], axis=-1)

    @property
    def reset_xy(self) -> np.ndarray:
        return self.cell_to_xy(np.array(self.reset_cell))

    @property
    def eval_goal_xy(self) -> np.ndarray:
        """Centre of the evaluation goal cell, before D4RL's U[0, 1)^2 noise."""
        return self.cell_to_xy(np.array(self.eval_goal_cell))

    @functools.cached_property
    def wall_boxes(self) -> np.ndarray:
        """(B, 4) float32 (cx, cy, half_x, half_y): wall blocks merged into few boxes."""
        rects = merge_rectangles(self.walls)
        s = self.scaling
        out = []
        for i0, j0, i1, j1 in rects:  # inclusive cell ranges
            lo = self.cell_to_xy(np.array([i0, j0])) - s / 2
            hi = self.cell_to_xy(np.array([i1, j1])) + s / 2
            out.append([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (hi[0] - lo[0]) / 2, (hi[1] - lo[1]) / 2])
        return np.array(out, dtype=np.float32)

    def wall_geoms_xml(self, height: float, z: float | None = None, extra: str = "") -> str:
        """MJCF `<geom>` lines for the merged walls (box half-height `height / 2`)."""
        z = height / 2 if z is None else z
        lines = []
        for k, (cx, cy, hx, hy) in enumerate(self.wall_boxes):
            lines.append(
                f'<geom name="wall_{k}" type="box" pos="{cx:g} {cy:g} {z:g}" '
                f'size="{hx:g} {hy:g} {height / 2:g}" {extra}/>'
            )
        return "\n".join(lines)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) of the whole map, walls included."""
        h, w = self.shape
        lo = self.cell_to_xy(np.array([0, 0])) - self.scaling / 2
        hi = self.cell_to_xy(np.array([h - 1, w - 1])) + self.scaling / 2
        return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def merge_rectangles(mask: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Cover the True cells of `mask` with disjoint rectangles, greedily.

    Row-major: from the first uncovered cell grow right as far as possible, then grow that row
    segment down while every cell below is True and uncovered. Returns inclusive
    `(i0, j0, i1, j1)`. Not optimal, but MJX only needs "few": it has no broadphase, so every
    box is a collision pair with the robot.
    """
    mask = np.asarray(mask, dtype=bool)
    used = np.zeros_like(mask)
    h, w = mask.shape
    rects = []
    for i in range(h):
        for j in range(w):
            if not mask[i, j] or used[i, j]:
                continue
            j1 = j
            while j1 + 1 < w and mask[i, j1 + 1] and not used[i, j1 + 1]:
                j1 += 1
            i1 = i
            while i1 + 1 < h and np.all(mask[i1 + 1, j:j1 + 1] & ~used[i1 + 1, j:j1 + 1]):
                i1 += 1
            used[i:i1 + 1, j:j1 + 1] = True
            rects.append((i, j, i1, j1))
    return rects


def _array_module(x):
    if isinstance(x, np.ndarray):
        return np
    import jax.numpy as jnp

    return jnp


def _stack(x, y, like):
    xp = _array_module(like)
    return xp.stack([x, y], axis=-1).astype(xp.float32)


@functools.cache
def get_maze(name: str) -> Maze:
    """'umaze' | 'medium' | 'large' -> Maze."""
    if name not in LAYOUTS:
        raise ConfigError(f"unknown maze {name!r}; choose one of {sorted(LAYOUTS)}")
    return Maze(name=name, layout=LAYOUTS[name], eval_goal_cell=EVAL_GOAL_CELL[name], horizon=HORIZON[name])
