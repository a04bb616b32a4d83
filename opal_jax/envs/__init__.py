"""MJX maze environments (PointMaze, AntMaze on D4RL's maps), brax-style wrappers, the BFS
planner, D4RL-protocol evaluation and diverse-dataset collection. See docs/notes/envs.md.

Names are re-exported lazily, so `import opal_jax.envs.maps` never builds an MJX model.
"""

import importlib

_EXPORTS = {
    "EnvState": "core", "Env": "core", "Wrapper": "core", "VmapWrapper": "core", "EpisodeWrapper": "core",
    "AutoResetWrapper": "core", "wrap_for_training": "core", "MjxEnv": "core", "MazeEnv": "core",
    "Maze": "maps", "get_maze": "maps", "Planner": "planner", "get_planner": "planner",
    "make_env": "registry", "make_controller": "registry", "parse_name": "registry",
    "evaluate": "eval", "make_evaluator": "eval", "collect": "datagen",
    "PointPD": "controllers", "planner_policy": "controllers", "PointMaze": "pointmaze",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"opal_jax.envs.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'opal_jax.envs' has no attribute {name!r}")
