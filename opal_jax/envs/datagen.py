"""Collect a D4RL-style "diverse" maze dataset, all in JAX (vmap over envs, lax.scan over steps).

Recipe (D4RL's `generate_ant_maze_datasets.py`, SPEC §5):
- every episode starts at a uniformly random free cell (robot noise as in reset) and lasts
  `episode_length` = 1000 steps, ending with a time-out;
- the commanded goal is a uniformly random free cell + U[0, 1)^2; on arrival (within 0.5) a new
  one is drawn at once; `infos/goal` is the goal in force when the action was taken;
- each step the planner's waypoint (next cell centre + U[0, 1)^2, or the goal inside its cell) is
  recomputed and the controller's action gets N(0, action_noise^2) noise, clipped to the bounds;
- `rewards[t]` = 1 where the *next* xy is within 0.5 of the evaluation goal (evaluation cell +
  U[0, 1)^2, drawn once per dataset from the seed, as D4RL's env has one `target_goal`; stored as
  `metadata/eval_goal`), and `terminals[t]` = `rewards[t]` (`--terminals goal`, SPEC) or all
  False (`--terminals none`). The robot keeps moving after such a terminal: D4RL's files do the
  same, so a terminal ends the episode for learners while the next row continues the trajectory.
- `infos/qpos`, `infos/qvel` are the physics state at `observations[t]`; `next_observations` is
  stored too, so the last step of every episode has its successor.
- AntMaze files record the ant's MJX integrator (`--integrator Euler|RK4`) as
  `metadata/integrator`; `offline` evaluates with the one its dataset records.

"play" (`<robot>-<maze>-play`): the same, except that starts and commanded goals are drawn
from a fixed list of cells (`Maze.play_cells`: the dead ends and junctions, the reset cell
and the evaluation goal cell) instead of every free cell; the robot still walks the planner's path
between them, so the data cover the corridors but only a few turning points.

Deterministic given the seed: the key of step t of episode e is fold_in(fold_in(key, e), t), so
the data do not depend on how many envs run in parallel or on the chunk size.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from opal_jax.envs import maps
from opal_jax.envs.planner import get_planner
from opal_jax.envs.registry import (
    check_integrator,
    default_dataset_path,
    integrator_label,
    make_controller,
    make_env,
    parse_name,
)
from opal_jax.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """`python -m opal_jax data generate` flags."""

    env: str = "pointmaze-umaze-diverse"
    """dataset name <robot>-<maze>-diverse|play (or an env name: diverse)."""
    num_transitions: int = 1_000_000
    """rows in the file (the last episode is cut short if needed)."""
    seed: int = 0
    """all randomness derives from it."""
    episode_length: int = 1000
    """steps per episode (D4RL diverse: 1000)."""
    action_noise: float = 0.2
    """std of the Gaussian added to the controller's action before clipping."""
    num_envs: int = 1000
    """parallel environments (at most the number of episodes: 1e6 transitions = 1000 episodes
    run as one round on a GPU)."""
    chunk: int = 100
    """env steps per jitted lax.scan call (one progress-bar tick)."""
    terminals: Literal["goal", "none"] = "goal"
    """'goal': terminal where the reward is 1 (SPEC); 'none': no terminals."""
    integrator: Literal["Euler", "RK4"] = "Euler"
    """the ant's MJX integrator: Euler (ours, ~4x cheaper per step) or RK4 (D4RL's). Recorded in
    the file's metadata; `offline` evaluates with the integrator its dataset records."""
    out: str | None = None
    """output file (default data/<dataset name>.hdf5, data/<dataset name>-RK4.hdf5 under RK4); a .png
    picture is written beside it."""
    plot: bool = True
    """write the picture."""


@struct.dataclass
class _Carry:
    state: Any  # EnvState of one env
    goal: jax.Array  # (2,) commanded goal


def _chunk_fn(env, planner, controller, controller_params, eval_goal, cfg: CollectConfig, base_key,
              protocol: str = "diverse"):
    maze = env.maze
    free_xy = jnp.asarray(maze.cell_to_xy(maze.play_cells if protocol == "play" else maze.free_cells))
    low, high = jnp.asarray(env.action_low), jnp.asarray(env.action_high)

    def random_cell_xy(key):
        return free_xy[jax.random.randint(key, (), 0, free_xy.shape[0])]

    def new_goal(key):
        k1, k2 = jax.random.split(key)
        return random_cell_xy(k1) + jax.random.uniform(k2, (2,), maxval=maps.GOAL_NOISE)

    def reset_one(episode):
        k_start, k_robot, k_goal = jax.random.split(jax.random.fold_in(base_key, episode), 3)
        state = env.reset_to(k_robot, random_cell_xy(k_start), eval_goal)
        return _Carry(state=state, goal=new_goal(k_goal))

    def step_one(carry: _Carry, episode, t):
        key = jax.random.fold_in(jax.random.fold_in(base_key, episode), t + 1)
        k_wp, k_ctrl, k_noise, k_goal = jax.random.split(key, 4)
        s = carry.state
        waypoint = planner.waypoint(env.get_xy(s.data), carry.goal, k_wp)
        action = controller(controller_params, s.obs, waypoint, k_ctrl)
        action = action + cfg.action_noise * jax.random.normal(k_noise, action.shape)
        action = jnp.clip(action, low, high)
        ns = env.step(s, action)
        arrived = jnp.linalg.norm(env.get_xy(ns.data) - carry.goal) <= maps.SUCCESS_RADIUS
        goal = jnp.where(arrived, new_goal(k_goal), carry.goal)
        row = {"observations": s.obs, "actions": action, "rewards": ns.reward, "next_observations": ns.obs,
               "goal": carry.goal, "qpos": s.data.qpos, "qvel": s.data.qvel}
        return _Carry(state=ns, goal=goal), row

    def run_chunk(carry, episodes, t0):
        def body(c, t):
            return jax.vmap(step_one, in_axes=(0, 0, None))(c, episodes, t)

        return jax.lax.scan(body, carry, t0 + jnp.arange(cfg.chunk))

    reset = jax.jit(jax.vmap(reset_one))
    return reset, jax.jit(run_chunk, donate_argnums=0)


def collect(env_name: str, num_transitions: int, seed: int = 0, *, controller=None, controller_params=None,
            action_noise: float = 0.2, episode_length: int = 1000, num_envs: int = 1000, chunk: int = 100,
            terminals: Literal["goal", "none"] = "goal", progress: bool = True, integrator: str | None = None):
    """Collect a diverse (or play, by the name's protocol) dataset -> (Dataset, metadata dict).
    See the module docstring."""
    from opal_jax.data import Dataset

    if num_transitions < 1:
        raise ConfigError(f"num_transitions={num_transitions} must be >= 1")
    if terminals not in ("goal", "none"):
        raise ConfigError(f"terminals={terminals!r}: choose 'goal' or 'none'")
    if episode_length < 1 or chunk < 1 or num_envs < 1:
        raise ConfigError(f"episode_length={episode_length}, chunk={chunk}, num_envs={num_envs} must be >= 1")
    chunk = math.gcd(chunk, episode_length)  # whole chunks per episode
    spec = parse_name(env_name)
    integrator = check_integrator(spec.env_name, integrator)
    env = make_env(spec.env_name, terminate_on_success=False, start="random", reward_type="sparse",
                   integrator=integrator)
    if controller is None:
        controller, controller_params = make_controller(spec.env_name)
    planner = get_planner(spec.maze)
    cfg = CollectConfig(env=env_name, num_transitions=num_transitions, seed=seed, episode_length=episode_length,
                        action_noise=action_noise, num_envs=num_envs, chunk=chunk, terminals=terminals)

    n_episodes = math.ceil(num_transitions / episode_length)
    rounds = math.ceil(n_episodes / num_envs)
    batch = math.ceil(n_episodes / rounds)
    key_goal, key_data = jax.random.split(jax.random.PRNGKey(seed))
    eval_goal = env.sample_goal(key_goal)
    protocol = spec.protocol or "diverse"
    reset, run_chunk = _chunk_fn(env, planner, controller, controller_params, eval_goal, cfg, key_data, protocol)

    chunks_per_episode = episode_length // chunk
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=rounds * chunks_per_episode, desc=f"collect {env_name}", unit="chunk")
    rounds_out = []
    for r in range(rounds):
        episodes = jnp.arange(r * batch, (r + 1) * batch, dtype=jnp.int32)
        carry = reset(episodes)
        parts = []
        for c in range(chunks_per_episode):
            carry, rows = run_chunk(carry, episodes, jnp.int32(c * chunk))
            parts.append(jax.device_get(rows))
            if bar is not None:
                bar.update(1)
        # (T, B, ...) -> (B, T, ...): episode-major rows
        rounds_out.append({k: np.swapaxes(np.concatenate([p[k] for p in parts]), 0, 1) for k in parts[0]})
    if bar is not None:
        bar.close()
    flat = {k: np.concatenate([ro[k] for ro in rounds_out]).reshape((-1,) + rounds_out[0][k].shape[2:])
            [:num_transitions] for k in rounds_out[0]}

    n = flat["rewards"].shape[0]
    timeouts = (np.arange(n) % episode_length) == episode_length - 1
    rewards = (flat["rewards"] > 0).astype(np.float32)
    term = rewards > 0 if terminals == "goal" else np.zeros(n, bool)
    ds = Dataset.from_arrays(
        flat["observations"], flat["actions"], rewards, term, timeouts,
        infos={"goal": flat["goal"].astype(np.float32), "qpos": flat["qpos"].astype(np.float32),
               "qvel": flat["qvel"].astype(np.float32)},
        next_observations=flat["next_observations"], action_low=env.action_low, action_high=env.action_high,
        source=f"<collect {env_name} seed={seed}>")
    metadata = {"env": spec.env_name, "dataset": spec.dataset_name, "protocol": protocol, "seed": int(seed),
                "eval_goal": np.asarray(eval_goal, np.float32), "action_noise": float(action_noise),
                "episode_length": int(episode_length), "terminals": terminals,
                "controller": type(controller).__name__, "generated_by": "opal_jax.envs.datagen"}
    if spec.robot == "antmaze":
        metadata["integrator"] = integrator_label(spec.env_name, integrator)
    return ds, metadata


def _parse(argv: list[str]) -> CollectConfig:
    import tyro

    return tyro.cli(CollectConfig, args=argv, prog="python -m opal_jax data generate",
                    description="Collect a D4RL-style diverse maze dataset (D4RL-layout HDF5 + picture).")


def main(argv: list[str]) -> int:
    from opal_jax.data.writers import write_d4rl

    cfg = _parse(argv)
    spec = parse_name(cfg.env)
    out = cfg.out or default_dataset_path(cfg.env, cfg.integrator)
    t0 = time.time()
    ds, meta = collect(cfg.env, cfg.num_transitions, cfg.seed, action_noise=cfg.action_noise,
                       episode_length=cfg.episode_length, num_envs=cfg.num_envs, chunk=cfg.chunk,
                       terminals=cfg.terminals, integrator=cfg.integrator)
    seconds = time.time() - t0
    meta["collect_seconds"] = float(seconds)
    meta["device"] = str(jax.devices()[0].platform)
    write_d4rl(ds, out, metadata=meta)
    print(f"wrote {out}: {len(ds)} transitions, {ds.num_episodes} episodes, "
          f"{int(ds.rewards.sum())} reward steps, {seconds:.1f} s on {meta['device']}")
    if cfg.plot:
        from opal_jax.envs.plots import plot_dataset

        png = os.path.splitext(out)[0] + ".png"
        plot_dataset(ds, spec.maze, png, title=f"{spec.dataset_name} ({len(ds)} transitions)",
                     eval_goal=meta["eval_goal"], episode_length=cfg.episode_length)
        print(f"wrote {png}")
    return 0
