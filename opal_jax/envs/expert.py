"""The ant's goal-reaching controller: PPO in an open arena, then the planner in the maze.

`python -m opal_jax expert` (`make expert`) trains it on MJX (GPU), evaluates it with the BFS
planner in the medium maze (random start and goal cells, 1000-step episodes), and writes
`<out>/ant_controller.msgpack` (weights) + `ant_controller.json` (command, card, wall-clock,
success rate); `--install` also copies both over the committed controller in
`opal_jax/envs/assets/`, the one `load_controller()` gives datagen / eval.

Controller input (SPEC §5): the 27-d body state (the observation without xy) and the vector
from the torso to the waypoint. Before the network it is made heading-invariant: the vector and
the torso's world-frame linear velocity are rotated into the torso's yaw frame, and the yaw is
taken out of the orientation quaternion (MuJoCo's free-joint angular velocity is already in the
body frame). The vector is clipped to `MAX_TARGET` metres: beyond that only its direction
matters. So one policy walks toward any direction from any heading.

Training task (open arena, no walls): the target is drawn at U(0.5, 6) m in a uniformly random
direction from the ant; reward = progress toward it per second (m/s), +1 when it is within 0.5
(then a new target is drawn), a small control cost, and the episode ends if the ant flips.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shlex
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from opal_jax.agents import ppo
from opal_jax.cli import add_dataclass_flags
from opal_jax.envs import antmaze
from opal_jax.envs.core import EnvState, MjxEnv, wrap_for_training
from opal_jax.errors import ConfigError
from opal_jax.train.logging import utc_now, write_json

ASSETS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets")
WEIGHTS = os.path.join(ASSETS, "ant_controller.msgpack")
RESULTS = os.path.join(ASSETS, "ant_controller.json")
MAX_TARGET = 5.0
FEATURE_SIZE = 29  # 27 body + 2 target, heading-invariant
TARGET_RANGE = (0.5, 6.0)
REACH_RADIUS = 0.5


# --------------------------------------------------------------------------------- features


def _yaw(quat):
    w, x, y, z = quat[..., 0], quat[..., 1], quat[..., 2], quat[..., 3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def controller_features(obs: jax.Array, waypoint: jax.Array) -> jax.Array:
    """(29,) AntMaze obs + (2,) waypoint -> (29,) heading-invariant controller input."""
    qpos, qvel = obs[..., :15], obs[..., 15:]
    yaw = _yaw(qpos[..., 3:7])
    c, s = jnp.cos(yaw), jnp.sin(yaw)

    def to_heading(v):  # world xy -> torso yaw frame
        return jnp.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], -1)

    # q_local = conj(q_yaw) * q with q_yaw = (cos(yaw/2), 0, 0, sin(yaw/2))
    ch, sh = jnp.cos(yaw / 2), jnp.sin(yaw / 2)
    w, x, y, z = (qpos[..., k] for k in range(3, 7))
    q_local = jnp.stack([ch * w + sh * z, ch * x + sh * y, ch * y - sh * x, ch * z - sh * w], -1)
    # q and -q are the same rotation: pick w >= 0 so equal poses give equal inputs
    q_local = q_local * jnp.where(q_local[..., :1] < 0, -1.0, 1.0)
    target = to_heading(waypoint - qpos[..., :2])
    norm = jnp.linalg.norm(target, axis=-1, keepdims=True)
    target = target * jnp.minimum(1.0, MAX_TARGET / jnp.maximum(norm, 1e-6))
    return jnp.concatenate([qpos[..., 2:3], q_local, qpos[..., 7:15], to_heading(qvel[..., 0:2]), qvel[..., 2:14],
                            target], -1)


# ------------------------------------------------------------------------------ arena env


class AntGoalArena(MjxEnv):
    """Our ant on the floor without walls, rewarded for progress toward random targets.

    obs = `controller_features(antmaze obs, target)`; `info['target']` (2,), `info['ant_obs']`
    the 29-d AntMaze observation.
    """

    def __init__(self, physics: antmaze.PhysicsConfig = antmaze.PhysicsConfig(), ctrl_cost: float = 0.01,
                 reach_bonus: float = 1.0):
        super().__init__(antmaze.build_mjcf(None, physics), antmaze.FRAME_SKIP)
        self.ctrl_cost = float(ctrl_cost)
        self.reach_bonus = float(reach_bonus)

    def _target(self, key, xy):
        k_d, k_a = jax.random.split(key)
        d = jax.random.uniform(k_d, (), minval=TARGET_RANGE[0], maxval=TARGET_RANGE[1])
        a = jax.random.uniform(k_a, (), maxval=2 * jnp.pi)
        return xy + d * jnp.stack([jnp.cos(a), jnp.sin(a)])

    def reset(self, key):
        k_init, k_target, k_next = jax.random.split(key, 3)
        qpos, qvel = antmaze.init_qpos_qvel(k_init, jnp.zeros(2))
        data = self.pipeline_init(qpos, qvel)
        ant_obs = antmaze.observation(data.qpos, data.qvel)
        target = self._target(k_target, data.qpos[:2])
        zero = jnp.zeros((), jnp.float32)
        return EnvState(data=data, obs=controller_features(ant_obs, target), reward=zero, done=zero,
                        metrics={"progress": zero, "reached": zero},
                        info={"target": target, "target_key": k_next})

    def step(self, state, action):
        data0 = state.data
        data = self.pipeline_step(data0, jnp.clip(action, -1.0, 1.0))
        target = state.info["target"]
        before = jnp.linalg.norm(target - data0.qpos[:2])
        after = jnp.linalg.norm(target - data.qpos[:2])
        progress = (before - after) / self.dt
        reached = (after <= REACH_RADIUS).astype(jnp.float32)
        up = 1 - 2 * (data.qpos[4] ** 2 + data.qpos[5] ** 2)  # z of the torso's z axis
        flipped = ((up < 0.0) | (data.qpos[2] < 0.2)).astype(jnp.float32)
        reward = progress + self.reach_bonus * reached - self.ctrl_cost * jnp.sum(jnp.clip(action, -1, 1) ** 2)
        k_new, k_next = jax.random.split(state.info["target_key"])
        target = jnp.where(reached > 0, self._target(k_new, data.qpos[:2]), target)
        ant_obs = antmaze.observation(data.qpos, data.qvel)
        return state.replace(data=data, obs=controller_features(ant_obs, target), reward=reward.astype(jnp.float32),
                             done=flipped, metrics={"progress": progress, "reached": reached},
                             info={**state.info, "target": target, "target_key": k_next})


# ------------------------------------------------------------------------------ controller


@dataclasses.dataclass(frozen=True)
class Controller:
    """`controller(params, obs, waypoint, key) -> action`: the PPO policy's mean on the
    heading-invariant features. params = (policy_params, obs_stats)."""

    hidden_sizes: tuple[int, ...] = (256, 256)

    def __call__(self, params, obs, waypoint, key):
        del key
        policy_params, stats = params
        net = ppo.GaussianPolicy(antmaze.ACTION_SIZE, tuple(self.hidden_sizes), 0.0)
        mean, _ = net.apply(policy_params, stats.normalize(controller_features(obs, waypoint)))
        return jnp.clip(mean, -1.0, 1.0)


def _template(hidden_sizes) -> dict:
    net = ppo.GaussianPolicy(antmaze.ACTION_SIZE, tuple(hidden_sizes), 0.0)
    return {"policy": net.init(jax.random.PRNGKey(0), jnp.zeros((1, FEATURE_SIZE))),
            "obs_stats": ppo.RunningStats.create(FEATURE_SIZE)}


def save_controller(path: str, policy_params, obs_stats, hidden_sizes) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    blob = {"policy": jax.device_get(policy_params), "obs_stats": jax.device_get(obs_stats),
            "hidden_sizes": list(hidden_sizes)}
    with open(path, "wb") as f:
        f.write(serialization.msgpack_serialize(serialization.to_state_dict(blob)))


def load_controller(maze: str | None = None, path: str = WEIGHTS) -> tuple[Controller, Any]:
    """(Controller, params) from the committed weights (the maze does not matter: one
    controller for every maze)."""
    del maze
    if not os.path.exists(path):
        raise ConfigError(f"{path}: no trained ant controller; run `make expert` (GPU) first")
    with open(path, "rb") as f:
        raw = serialization.msgpack_restore(f.read())
    hidden = tuple(int(h) for h in (raw["hidden_sizes"].values() if isinstance(raw["hidden_sizes"], dict)
                                    else raw["hidden_sizes"]))
    tmpl = _template(hidden)
    params = serialization.from_state_dict(tmpl, {"policy": raw["policy"], "obs_stats": raw["obs_stats"]})
    return Controller(hidden), (params["policy"], params["obs_stats"])


# ---------------------------------------------------------------------------- evaluation


class RandomGoalAntMaze(antmaze.AntMaze):
    """AntMaze with a random start cell and a random goal cell (+ U[0, 1)^2), the 'diverse'
    data task: what the controller + planner must solve."""

    def sample_goal(self, key):
        from opal_jax.envs import maps

        cell_xy = self._free_xy[jax.random.randint(key, (), 0, self._free_xy.shape[0])]
        return cell_xy + jax.random.uniform(jax.random.fold_in(key, 1), (2,), maxval=maps.GOAL_NOISE)


def make_maze_evaluator(maze: str, controller: Controller, num_episodes: int, horizon: int,
                        physics: antmaze.PhysicsConfig = antmaze.PhysicsConfig()):
    """-> pure `run(params, key) -> eval.make_evaluator output` with planner + controller."""
    from opal_jax.envs import eval as eval_lib
    from opal_jax.envs.controllers import planner_policy
    from opal_jax.envs.planner import get_planner

    env = RandomGoalAntMaze(maze, start="random", terminate_on_success=True, physics=physics)
    policy = planner_policy(get_planner(maze), controller)
    return eval_lib.make_evaluator(env, policy, num_episodes, horizon=horizon,
                                   init_carry=lambda s: s.info["goal"], num_trajectories=16)


# ----------------------------------------------------------------------------------- main


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """Flags of `python -m opal_jax expert`: PPO in the open arena, then the maze evaluation."""

    num_envs: int = 2048
    """parallel arena environments."""
    unroll_length: int = 32
    """steps per env per PPO update."""
    num_minibatches: int = 16
    """minibatches per epoch; num_envs * unroll_length must divide by it."""
    update_epochs: int = 4
    """SGD passes over each rollout."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """policy and value MLP widths, comma-separated."""
    episode_length: int = 500
    """arena episode length in steps."""
    learning_rate: float = 3e-4
    """PPO learning rate."""
    entropy_coef: float = 1e-3
    """weight of the entropy bonus."""
    gamma: float = 0.99
    """discount."""
    train_seconds: float = 300.0
    """wall-clock budget of the training (checked every --chunk updates)."""
    max_updates: int = 100000
    """stop after this many PPO updates."""
    chunk: int = 10
    """PPO updates per jitted call (logging, checkpoints and the clock check between them)."""
    eval_maze: str = "medium"
    """maze of the final evaluation with the planner."""
    eval_episodes: int = 256
    """evaluation episodes (random start and goal cells)."""
    eval_horizon: int = 1000
    """steps per evaluation episode."""
    seed: int = 0
    """seed of the training (the evaluation uses seed + 1)."""
    out: str = "runs/expert"
    """run directory: train_log.csv, ckpt.msgpack, evaluation files."""
    weights: str = ""
    """the controller --eval-only reads ('': the committed one, opal_jax/envs/assets/), and where
    training writes it besides <out>/ant_controller.msgpack ('': nowhere else, or the committed
    one with --install)."""
    results: str = ""
    """where training writes the controller's summary JSON (command, card, wall-clock, success
    rate) besides <out>/ant_controller.json ('': nowhere else, or the committed one with
    --install)."""
    install: bool = False
    """replace the committed controller (opal_jax/envs/assets/ant_controller.{msgpack,json}), the
    one data generation and evaluation load, with the one trained here. Off by default, so a
    short trial run leaves it alone."""
    resume: str = ""
    """an <out>/ckpt.msgpack to continue from ('': start fresh). Its integrator (ckpt.json beside
    it) may differ from --integrator, e.g. to fine-tune an Euler controller under RK4: a warning
    says so."""
    integrator: str = "Euler"
    """MJX integrator of the arena (training) and the maze (evaluation): 'Euler' (ours) or 'RK4'
    (D4RL's). A non-Euler evaluation writes controller_eval_<maze>_<integrator>.json."""
    eval_only: bool = False
    """skip training: evaluate the controller in --weights on --eval-maze (comma-separated
    mazes allowed) and write <out>/controller_eval_<maze>.json."""


def _parse(argv) -> ExpertConfig:
    p = argparse.ArgumentParser(prog="python -m opal_jax expert", description=__doc__.splitlines()[0])
    add_dataclass_flags(p, ExpertConfig, switches=("eval_only", "install"),  # every width given, none empty
                        types={"hidden_sizes": lambda s: tuple(int(x) for x in s.split(","))})
    cfg = ExpertConfig(**vars(p.parse_args(argv)))
    from opal_jax.envs.registry import INTEGRATORS

    if cfg.integrator not in INTEGRATORS:
        raise ConfigError(f"--integrator {cfg.integrator!r}: choose one of {INTEGRATORS}")
    if cfg.eval_only and cfg.install:
        raise ConfigError("--install replaces the committed controller with a trained one: drop --eval-only")
    return cfg


def output_paths(cfg: ExpertConfig) -> tuple[list[str], list[str]]:
    """(weights files, summary files) that training writes: the run directory's, plus --weights /
    --results when given, plus the committed asset's with --install."""
    weights = [os.path.join(cfg.out, "ant_controller.msgpack")]
    results = [os.path.join(cfg.out, "ant_controller.json")]
    for paths, extra, asset in ((weights, cfg.weights, WEIGHTS), (results, cfg.results, RESULTS)):
        for path in (extra, asset if cfg.install else ""):
            if path and os.path.abspath(path) not in map(os.path.abspath, paths):
                paths.append(path)
    return weights, results


def resume_warning(resume: str, integrator: str) -> str | None:
    """What to warn about when `--resume resume` trains under `integrator`: the checkpoint was
    trained under another one, or records none (ckpt.json missing: a checkpoint from before
    2026-12-22, trained under Euler unless its command said otherwise). None when they agree."""
    meta_path = os.path.join(os.path.dirname(resume), "ckpt.json")
    try:
        with open(meta_path) as f:
            saved = json.load(f).get("integrator")
    except FileNotFoundError:
        return (f"{resume} records no integrator ({meta_path} missing); training goes on under {integrator}")
    if saved != integrator:
        return (f"{resume} was trained under {saved}; training goes on under {integrator} "
                f"(the controller saved from here mixes the two)")
    return None


def _device() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')}"


def evaluate_on_maze(maze: str, controller: Controller, params, cfg: ExpertConfig) -> tuple[dict, dict]:
    """(summary, evaluator output) of controller + planner on `maze`: `cfg.eval_episodes`
    episodes from random start cells to random goal cells, `cfg.eval_horizon` steps."""
    t0 = time.time()
    run = jax.jit(make_maze_evaluator(maze, controller, cfg.eval_episodes, cfg.eval_horizon,
                                      antmaze.PhysicsConfig(integrator=cfg.integrator)))
    out = jax.device_get(run(params, jax.random.PRNGKey(cfg.seed + 1)))
    success = np.asarray(out["success"]) > 0
    steps = np.asarray(out["steps"])
    summary = {"maze": maze, "task": "random start cell, random goal cell + U[0,1)^2, planner waypoints",
               "integrator": cfg.integrator, "episodes": int(success.size), "horizon": cfg.eval_horizon,
               "success_rate": float(success.mean()),
               "mean_steps_to_success": float(steps[success].mean()) if success.any() else None,
               "final_distance_mean": float(np.mean(out["final_distance"])),
               "seconds_incl_compile": round(time.time() - t0, 1)}
    return summary, out


def evaluate_controller(cfg: ExpertConfig, argv: list[str] | None = None) -> list[dict]:
    """Success of the saved controller + planner on each maze of `cfg.eval_maze` (random start
    and goal cells, `eval_horizon` steps); one JSON per maze under `cfg.out`."""
    controller, params = load_controller(path=cfg.weights or WEIGHTS)
    rows = []
    for maze in [m for m in cfg.eval_maze.split(",") if m]:
        summary, _ = evaluate_on_maze(maze, controller, params, cfg)
        row = {"command": "python -m opal_jax expert " + " ".join(shlex.quote(a) for a in (argv or [])),
               "device": _device(), "weights": cfg.weights or WEIGHTS, **summary, "seed": cfg.seed,
               "date": utc_now()}
        suffix = "" if cfg.integrator == "Euler" else f"_{cfg.integrator}"
        write_json(os.path.join(cfg.out, f"controller_eval_{maze}{suffix}.json"), row)
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    cfg = _parse(list(sys.argv[1:] if argv is None else argv))
    t_start = time.time()
    os.makedirs(cfg.out, exist_ok=True)
    if cfg.eval_only:
        evaluate_controller(cfg, argv)
        return 0
    pcfg = ppo.PPOConfig(num_envs=cfg.num_envs, unroll_length=cfg.unroll_length, num_minibatches=cfg.num_minibatches,
                         update_epochs=cfg.update_epochs, hidden_sizes=tuple(cfg.hidden_sizes))
    hp = ppo.PPOHParams(learning_rate=cfg.learning_rate, entropy_coef=cfg.entropy_coef, gamma=cfg.gamma)
    arena = AntGoalArena(antmaze.PhysicsConfig(integrator=cfg.integrator))
    env = wrap_for_training(arena, cfg.episode_length, batch_size=cfg.num_envs)
    state = jax.jit(lambda k: ppo.init(k, env, pcfg, hp))(jax.random.PRNGKey(cfg.seed))
    if cfg.resume:
        warning = resume_warning(cfg.resume, cfg.integrator)
        if warning:
            print(f"[expert] warning: {warning}", flush=True)
        with open(cfg.resume, "rb") as f:
            saved = serialization.from_bytes(
                {"policy": state.policy_params, "value": state.value_params, "opt": state.opt_state,
                 "obs_stats": state.obs_stats, "step": state.step}, f.read())
        state = state.replace(policy_params=saved["policy"], value_params=saved["value"], opt_state=saved["opt"],
                              obs_stats=saved["obs_stats"], step=saved["step"])
        print(f"resumed from {cfg.resume} at update {int(state.step)}", flush=True)
    train_step = ppo.make_train_step(env, pcfg, cfg.chunk)
    steps_per_update = cfg.num_envs * cfg.unroll_length
    log = open(os.path.join(cfg.out, "train_log.csv"), "a")
    t_train = time.time()
    t_compile = None
    history = []
    while True:
        t0 = time.time()
        state, m = train_step(state)
        m = jax.device_get(m)
        dt = time.time() - t0
        if t_compile is None:
            t_compile = dt
        upd = int(state.step)
        row = {k: float(np.mean(v[np.isfinite(v)])) if np.isfinite(v).any() else float("nan")
               for k, v in ((k, np.asarray(v, np.float64)) for k, v in m.items())}
        row.update(update=upd, env_steps=upd * steps_per_update, seconds=time.time() - t_train,
                   steps_per_s=cfg.chunk * steps_per_update / dt)
        history.append(row)
        print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)
        log.write(json.dumps(row) + "\n")
        log.flush()
        ckpt = {"policy": state.policy_params, "value": state.value_params, "opt": state.opt_state,
                "obs_stats": state.obs_stats, "step": state.step}
        with open(os.path.join(cfg.out, "ckpt.msgpack"), "wb") as f:
            f.write(serialization.to_bytes(jax.device_get(ckpt)))
        with open(os.path.join(cfg.out, "ckpt.json"), "w") as f:  # what --resume checks
            json.dump({"integrator": cfg.integrator, "update": upd}, f)
        save_controller(os.path.join(cfg.out, "ant_controller.msgpack"), state.policy_params, state.obs_stats,
                        cfg.hidden_sizes)
        if time.time() - t_train >= cfg.train_seconds or upd >= cfg.max_updates:
            break
    train_seconds = time.time() - t_train
    weight_paths, result_paths = output_paths(cfg)
    for path in weight_paths[1:]:  # [0], <out>/ant_controller.msgpack, was written in the loop's last pass
        save_controller(path, state.policy_params, state.obs_stats, cfg.hidden_sizes)

    controller = Controller(tuple(cfg.hidden_sizes))
    params = (state.policy_params, state.obs_stats)
    eval_summary, out = evaluate_on_maze(cfg.eval_maze, controller, params, cfg)
    tail = history[-min(5, len(history)):]
    result = {
        "command": "python -m opal_jax expert " + " ".join(shlex.quote(a) for a in (argv or [])),
        "device": _device(),
        "host": platform.node(),
        "config": dataclasses.asdict(cfg),
        "updates": int(state.step),
        "env_steps": int(state.step) * steps_per_update,
        "train_seconds": round(train_seconds, 1),
        "first_chunk_seconds_incl_compile": round(t_compile, 1),
        "train_env_steps_per_s": round(float(np.mean([r["steps_per_s"] for r in tail])), 0),
        "final_train_metrics": {k: tail[-1][k] for k in ("reward", "episode_return", "progress", "reached")
                                if k in tail[-1]},
        "eval": eval_summary,
        "wall_clock_seconds": round(time.time() - t_start, 1),
    }
    for path in result_paths:
        write_json(path, result)
    np.savez(os.path.join(cfg.out, "eval_trajectories.npz"), xy=np.asarray(out["xy"]), goal=np.asarray(out["goal"]),
             success=np.asarray(out["success"]) > 0)
    print(json.dumps({k: result[k] for k in ("updates", "env_steps", "train_seconds", "train_env_steps_per_s",
                                             "eval")}, indent=1), flush=True)
    return 0
