"""Shortest paths over maze cells and D4RL's waypoint rule, as lookup tables.

BFS runs once per goal cell in numpy at construction; the jittable part is two table lookups.
D4RL's `create_navigation_policy`: if the robot is in the goal's cell the waypoint is the goal
itself, otherwise it is the centre of the next cell on a shortest path plus U[0, 0.25 s)^2
noise, drawn afresh every step.
"""

from __future__ import annotations

import collections
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from opal_jax.envs import maps
from opal_jax.errors import ConfigError

_MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))


def bfs_distances(walls: np.ndarray, source: tuple[int, int]) -> np.ndarray:
    """(H, W) int32 steps from `source` over 4-connected free cells; -1 where unreachable/wall."""
    h, w = walls.shape
    dist = -np.ones((h, w), np.int32)
    dist[source] = 0
    queue = collections.deque([source])
    while queue:
        i, j = queue.popleft()
        for di, dj in _MOVES:
            a, b = i + di, j + dj
            if 0 <= a < h and 0 <= b < w and not walls[a, b] and dist[a, b] < 0:
                dist[a, b] = dist[i, j] + 1
                queue.append((a, b))
    return dist


@dataclasses.dataclass(frozen=True, eq=False)
class Planner:
    """Tables for one maze. Indices are flat cells `i * W + j`.

    dist[g, c]: BFS steps from cell c to free cell g (-1 for walls / unreachable).
    next_cell[c, g]: the cell to head for from c toward g: a neighbour one step closer for free
    c != g, g itself for c == g. For a wall cell c (a robot's centre can only get there
    numerically, e.g. an ant leaning over a wall) it is the free 4-neighbour closest to g, or the
    nearest free cell.
    """

    maze: maps.Maze
    dist: np.ndarray  # (HW, HW) int32
    next_cell: np.ndarray  # (HW, HW) int32

    @classmethod
    def build(cls, maze: maps.Maze) -> Planner:
        walls = maze.walls
        h, w = walls.shape
        n = h * w
        free = [tuple(c) for c in maze.free_cells]
        dist = -np.ones((n, n), np.int32)
        for g in free:
            dist[g[0] * w + g[1]] = bfs_distances(walls, g).reshape(-1)
        for a in free:
            for b in free:
                if dist[b[0] * w + b[1], a[0] * w + a[1]] < 0:
                    raise ConfigError(f"maze {maze.name!r}: cell {b} is unreachable from {a}")
        free_xy = maze.cell_to_xy(maze.free_cells)
        next_cell = np.zeros((n, n), np.int32)
        for g in free:
            gi = g[0] * w + g[1]
            for i in range(h):
                for j in range(w):
                    c = i * w + j
                    if walls[i, j]:
                        nbrs = [(i + di) * w + (j + dj) for di, dj in _MOVES
                                if 0 <= i + di < h and 0 <= j + dj < w and not walls[i + di, j + dj]]
                        if nbrs:
                            next_cell[c, gi] = min(nbrs, key=lambda k: dist[gi, k])
                        else:
                            xy = maze.cell_to_xy(np.array([i, j]))
                            k = int(np.argmin(np.linalg.norm(free_xy - xy, axis=1)))
                            next_cell[c, gi] = maze.free_cells[k][0] * w + maze.free_cells[k][1]
                    elif c == gi:
                        next_cell[c, gi] = gi
                    else:
                        d = dist[gi, c]
                        # fixed move order (up, down, left, right) makes ties deterministic
                        for di, dj in _MOVES:
                            a, b = i + di, j + dj
                            if not walls[a, b] and dist[gi, a * w + b] == d - 1:
                                next_cell[c, gi] = a * w + b
                                break
        return cls(maze=maze, dist=dist, next_cell=next_cell)

    # ----------------------------------------------------------------- host helpers
    def flat(self, cell) -> int:
        return int(cell[0]) * self.maze.shape[1] + int(cell[1])

    def unflat(self, k) -> tuple[int, int]:
        return divmod(int(k), self.maze.shape[1])

    def path(self, start, goal) -> list[tuple[int, int]]:
        """Cells from start to goal inclusive, following `next_cell`."""
        c, g = self.flat(start), self.flat(goal)
        out = [self.unflat(c)]
        for _ in range(self.dist.shape[0]):
            if c == g:
                return out
            c = int(self.next_cell[c, g])
            out.append(self.unflat(c))
        raise RuntimeError(f"no path from {start} to {goal}")

    # ----------------------------------------------------------------- jittable
    def next_cell_of(self, cell: jax.Array, goal_cell: jax.Array) -> jax.Array:
        """(..., 2) cells -> (..., 2) next cell toward goal_cell."""
        w = self.maze.shape[1]
        k = jnp.asarray(self.next_cell)[cell[..., 0] * w + cell[..., 1], goal_cell[..., 0] * w + goal_cell[..., 1]]
        return jnp.stack([k // w, k % w], axis=-1)

    def waypoint(self, xy: jax.Array, goal_xy: jax.Array, key: jax.Array) -> jax.Array:
        """D4RL's waypoint for a robot at xy heading to goal_xy (one robot: xy (2,))."""
        cell = self.maze.xy_to_cell(xy)
        goal_cell = self.maze.xy_to_cell(goal_xy)
        nxt = self.maze.cell_to_xy(self.next_cell_of(cell, goal_cell))
        nxt = nxt + jax.random.uniform(key, (2,), maxval=maps.GOAL_NOISE)
        in_goal_cell = jnp.all(cell == goal_cell)
        return jnp.where(in_goal_cell, goal_xy, nxt)


@functools.cache
def get_planner(maze_name: str) -> Planner:
    return Planner.build(maps.get_maze(maze_name))
