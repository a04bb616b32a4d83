"""Top-down maze pictures: dataset trajectories (as the paper's Fig. 1a), a state-visitation
heatmap, and evaluation rollouts. matplotlib with the Agg backend, files only."""

from __future__ import annotations

import os

import numpy as np

from opal_jax.envs import maps


def _maze(name_or_maze) -> maps.Maze:
    return maps.get_maze(name_or_maze) if isinstance(name_or_maze, str) else name_or_maze


def draw_walls(ax, maze: maps.Maze, color="0.25"):
    from matplotlib.patches import Rectangle

    for cx, cy, hx, hy in maze.wall_boxes:
        ax.add_patch(Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, color=color, zorder=3))
    xmin, xmax, ymin, ymax = maze.extent
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def plot_dataset(dataset, maze, path: str, *, title: str = "", eval_goal=None, num_trajectories: int = 12,
                 episode_length: int | None = None, seed: int = 0) -> str:
    """Two panels: a sample of episodes' xy paths, and log visitation counts of all xy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    maze = _maze(maze)
    xy = np.asarray(dataset.observations[:, :2])
    starts, ends = dataset.episode_starts, dataset.episode_ends
    if episode_length is not None:  # draw whole collection episodes, not pieces cut at terminals
        starts = np.arange(0, len(xy), episode_length)
        ends = np.minimum(starts + episode_length, len(xy))
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(starts), size=min(num_trajectories, len(starts)), replace=False)

    fig, axes = plt.subplots(1, 2, figsize=(11, 5.5))
    ax = axes[0]
    draw_walls(ax, maze)
    cmap = plt.get_cmap("tab20")
    for n, e in enumerate(sorted(pick)):
        seg = xy[starts[e]:ends[e]]
        ax.plot(seg[:, 0], seg[:, 1], lw=0.8, color=cmap(n % 20), zorder=2)
        ax.plot(seg[0, 0], seg[0, 1], "o", ms=3, color=cmap(n % 20), zorder=4)
    if eval_goal is not None:
        ax.plot(*np.asarray(eval_goal), "*", ms=14, color="gold", mec="k", zorder=5, label="evaluation goal")
        ax.legend(loc="lower right", fontsize=8)
    ax.set_title(f"{len(pick)} sampled episodes")

    ax = axes[1]
    xmin, xmax, ymin, ymax = maze.extent
    bins = (int((xmax - xmin) * 4), int((ymax - ymin) * 4))
    hist, xe, ye = np.histogram2d(xy[:, 0], xy[:, 1], bins=bins, range=[[xmin, xmax], [ymin, ymax]])
    im = ax.imshow(np.log1p(hist.T), origin="lower", extent=(xmin, xmax, ymin, ymax), cmap="viridis", zorder=1)
    draw_walls(ax, maze)
    fig.colorbar(im, ax=ax, fraction=0.046, label="log(1 + visits)")
    ax.set_title("state visitation")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_rollouts(trajectories, maze, path: str, *, goals=None, success=None, title: str = "") -> str:
    """Evaluation rollouts `(K, T+1, 2)` (e.g. `evaluate(...)['trajectories']`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    maze = _maze(maze)
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    draw_walls(ax, maze)
    for k, tr in enumerate(np.asarray(trajectories)):
        ok = success is None or bool(np.asarray(success)[k])
        ax.plot(tr[:, 0], tr[:, 1], lw=0.9, color="tab:green" if ok else "tab:red", zorder=2)
    if goals is not None:
        g = np.asarray(goals)[: len(trajectories)]
        ax.plot(g[:, 0], g[:, 1], "*", ms=10, color="gold", mec="k", zorder=5)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_visitation(path: str, maze, xy, steps, title: str = "") -> str:
    """Log state-visitation counts of evaluation episodes (paper Fig. 3): `xy` (..., T+1, 2) of
    every episode of every seed, `steps` (...) the steps each lasted (later points are frozen
    copies of the last state and are left out); the evaluation goal as a star."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    maze = _maze(maze)
    xy = np.asarray(xy).reshape((-1,) + np.asarray(xy).shape[-2:])  # (S*E, T+1, 2)
    steps = np.asarray(steps).reshape(-1)
    keep = np.arange(xy.shape[1])[None, :] <= steps[:, None]
    pts = xy[keep]
    xmin, xmax, ymin, ymax = maze.extent
    bins = (max(int((xmax - xmin) * 4), 8), max(int((ymax - ymin) * 4), 8))
    hist, xe, ye = np.histogram2d(pts[:, 0], pts[:, 1], bins=bins, range=[[xmin, xmax], [ymin, ymax]])
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.imshow(np.log1p(hist.T), origin="lower", extent=(xmin, xmax, ymin, ymax), cmap="magma", zorder=1)
    draw_walls(ax, maze)
    ax.plot(*maze.eval_goal_xy, "*", ms=14, color="gold", mec="k", zorder=5)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
