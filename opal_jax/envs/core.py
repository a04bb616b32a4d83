"""Functional environments in the brax / MuJoCo Playground style.

An environment is `reset(key) -> EnvState` and `step(state, action) -> EnvState`, both pure and
jittable; nothing here is jitted (the caller jits once, outermost). Keys are raw
`jax.random.PRNGKey` arrays, shape (2,) (or (B, 2) under `VmapWrapper`).

Wrapping order for training (as brax's `wrap`):
`AutoResetWrapper(VmapWrapper(EpisodeWrapper(env, T)))`, see `wrap_for_training`.

`done`, `reward` and `info['truncation']` are float32 (brax's convention, so they enter
arithmetic directly). `done` is 1 at the last step of an episode, for any reason;
`truncation` is 1 only when the episode was cut by the time limit without a real
termination, so value targets can bootstrap there.
"""

from __future__ import annotations

import abc
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from opal_jax.envs import maps
from opal_jax.errors import ConfigError


@struct.dataclass
class EnvState:
    """State of one (or a batch of) environment(s)."""

    data: Any  # physics state (mjx.Data), brax's `pipeline_state`
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict = struct.field(default_factory=dict)
    info: dict = struct.field(default_factory=dict)

    @property
    def pipeline_state(self):
        return self.data


class Env(abc.ABC):
    """The environment protocol. Subclasses implement reset, step and the sizes."""

    @abc.abstractmethod
    def reset(self, key: jax.Array) -> EnvState: ...

    @abc.abstractmethod
    def step(self, state: EnvState, action: jax.Array) -> EnvState: ...

    @property
    def observation_size(self) -> int:
        obs = jax.eval_shape(self.reset, jax.ShapeDtypeStruct((2,), jnp.uint32)).obs
        return int(obs.shape[-1])

    @property
    @abc.abstractmethod
    def action_size(self) -> int: ...

    @property
    def action_low(self) -> np.ndarray:
        return -np.ones(self.action_size, np.float32)

    @property
    def action_high(self) -> np.ndarray:
        return np.ones(self.action_size, np.float32)

    @property
    def unwrapped(self) -> Env:
        return self


class Wrapper(Env):
    """Delegates everything it does not override to the wrapped env."""

    def __init__(self, env: Env):
        self.env = env

    def reset(self, key: jax.Array) -> EnvState:
        return self.env.reset(key)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        return self.env.step(state, action)

    @property
    def observation_size(self) -> int:
        return self.env.observation_size

    @property
    def action_size(self) -> int:
        return self.env.action_size

    @property
    def action_low(self) -> np.ndarray:
        return self.env.action_low

    @property
    def action_high(self) -> np.ndarray:
        return self.env.action_high

    @property
    def unwrapped(self) -> Env:
        return self.env.unwrapped

    def __getattr__(self, name):
        if name == "env":  # not yet set (e.g. during unpickling): avoid infinite recursion
            raise AttributeError(name)
        return getattr(self.env, name)


def _split_batched(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """split() for a key of shape (..., 2)."""
    if key.ndim == 1:
        k1, k2 = jax.random.split(key)
        return k1, k2
    ks = jax.vmap(jax.random.split)(key.reshape(-1, 2)).reshape(key.shape[:-1] + (2, 2))
    return ks[..., 0, :], ks[..., 1, :]


class VmapWrapper(Wrapper):
    """Vectorises an env. `reset` takes a (B, 2) batch of keys, or one (2,) key that it splits
    into `batch_size`."""

    def __init__(self, env: Env, batch_size: int | None = None):
        super().__init__(env)
        self.batch_size = batch_size

    def reset(self, key: jax.Array) -> EnvState:
        if key.ndim == 1:
            if self.batch_size is None:
                raise ConfigError("VmapWrapper.reset got one key but no batch_size was given")
            key = jax.random.split(key, self.batch_size)
        return jax.vmap(self.env.reset)(key)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        return jax.vmap(self.env.step)(state, action)


class EpisodeWrapper(Wrapper):
    """Time limit of `episode_length` env steps; optional action repeat (lax.scan).

    Sets `info['steps']` (int32, steps taken in this episode) and `info['truncation']`
    (1.0 iff the limit ended an episode that had not terminated by itself).
    """

    def __init__(self, env: Env, episode_length: int, action_repeat: int = 1):
        super().__init__(env)
        if episode_length < 1 or action_repeat < 1:
            raise ConfigError(f"episode_length={episode_length}, action_repeat={action_repeat}: both must be >= 1")
        self.episode_length = int(episode_length)
        self.action_repeat = int(action_repeat)

    def reset(self, key: jax.Array) -> EnvState:
        state = self.env.reset(key)
        info = {**state.info, "steps": jnp.zeros_like(state.done, jnp.int32),
                "truncation": jnp.zeros_like(state.done)}
        return state.replace(info=info)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        if self.action_repeat == 1:
            nstate = self.env.step(state, action)
            reward = nstate.reward
        else:
            def one(s, _):
                ns = self.env.step(s, action)
                return ns, ns.reward

            nstate, rewards = jax.lax.scan(one, state, None, self.action_repeat)
            reward = rewards.sum(0)
        steps = state.info["steps"] + self.action_repeat
        at_limit = steps >= self.episode_length
        truncation = jnp.where(at_limit, 1.0 - nstate.done, 0.0).astype(nstate.done.dtype)
        done = jnp.where(at_limit, jnp.ones_like(nstate.done), nstate.done)
        info = {**nstate.info, "steps": steps, "truncation": truncation}
        return nstate.replace(reward=reward, done=done, info=info)


class FlipTerminalWrapper(Wrapper):
    """Ends an episode at the step into a flip, a terminal with reward `reward` in place of that
    step's own: the training-side analogue of `offline --flip-terminal` (the ant on its back
    cannot get up; Gym's Ant ends such episodes too, `terminate_when_unhealthy`). The env must
    say when it is flipped (`env.upside_down(obs)`, AntMaze). Not D4RL's protocol: evaluate
    on the env without it. A step the env itself ends (a success) keeps its own reward.
    Wrap inside `EpisodeWrapper`, so a flip is a terminal (`truncation` 0), not a time-out.
    """

    def __init__(self, env: Env, reward: float):
        super().__init__(env)
        if not hasattr(env, "upside_down"):
            raise ConfigError(f"a flip terminal needs an env that reports flips (upside_down), not {type(env).__name__}")
        reward = float(reward)
        if not np.isfinite(reward):
            raise ConfigError(f"the flip terminal's reward must be finite, got {reward}")
        self.reward = reward

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        nxt = self.env.step(state, action)
        flip = self.env.upside_down(nxt.obs) & (nxt.done <= 0)
        return nxt.replace(done=jnp.where(flip, jnp.ones_like(nxt.done), nxt.done),
                           reward=jnp.where(flip, jnp.asarray(self.reward, nxt.reward.dtype), nxt.reward))


class AutoResetWrapper(Wrapper):
    """Resets an env as soon as it is done, with a *fresh* reset (new random start/goal), not a
    replay of the first state as brax does: data collection needs a new start each episode.

    At a done step the returned state has the finished step's `reward`, `done`, `metrics`,
    `info['truncation']` and `info['steps']`, and the new episode's `obs`, `data` and other info;
    the finished episode's last observation is kept in `info['final_obs']`. `info['steps']`
    is zeroed lazily at the start of the next step, as brax does.
    Works on single or vmapped envs (wrap outside VmapWrapper).
    """

    # Per-step bookkeeping of the finished step, never the new episode's: the latent wrapper's
    # 'discount' / 'low_level_steps' describe the c-step window that just ended.
    _KEEP = ("truncation", "steps", "discount", "low_level_steps")

    def reset(self, key: jax.Array) -> EnvState:
        key, sub = _split_batched(key)
        state = self.env.reset(sub)
        info = {**state.info, "reset_key": key, "final_obs": state.obs}
        return state.replace(info=info)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        info = dict(state.info)
        if "steps" in info:
            info["steps"] = jnp.where(state.done > 0, jnp.zeros_like(info["steps"]), info["steps"])
        reset_key = info.pop("reset_key")
        info.pop("final_obs")
        state = self.env.step(state.replace(done=jnp.zeros_like(state.done), info=info), action)
        reset_key, sub = _split_batched(reset_key)
        fresh = self.env.reset(sub)
        done = state.done > 0

        def where_done(new, old):
            d = done.reshape(done.shape + (1,) * (old.ndim - done.ndim))
            return jnp.where(d, new, old)

        data = jax.tree.map(where_done, fresh.data, state.data)
        obs = where_done(fresh.obs, state.obs)
        new_info = {}
        for k, v in state.info.items():
            if k in self._KEEP or k not in fresh.info:
                new_info[k] = v
            else:
                new_info[k] = jax.tree.map(where_done, fresh.info[k], v)
        new_info["reset_key"] = reset_key
        new_info["final_obs"] = state.obs
        return state.replace(data=data, obs=obs, info=new_info)


def wrap_for_training(env: Env, episode_length: int, batch_size: int | None = None,
                      action_repeat: int = 1, auto_reset: bool = True) -> Env:
    """brax's order: AutoReset(Vmap(Episode(env)))."""
    env = EpisodeWrapper(env, episode_length, action_repeat)
    env = VmapWrapper(env, batch_size)
    return AutoResetWrapper(env) if auto_reset else env


# ------------------------------------------------------------------------------------- MJX


class MjxEnv(Env):
    """An env stepping an mjx.Model built from an MJCF string, `n_frames` physics steps per env
    step. Subclasses write `reset`/`step` with `pipeline_init` / `pipeline_step`.

    `mj_model` (CPU MuJoCo) is kept so tests can compare MJX with plain MuJoCo on the same model.
    """

    def __init__(self, xml: str, n_frames: int = 1):
        import mujoco
        from mujoco import mjx

        if n_frames < 1:
            raise ConfigError(f"n_frames={n_frames} must be >= 1")
        self.xml = xml
        self.mj_model = mujoco.MjModel.from_xml_string(xml)
        self.sys = mjx.put_model(self.mj_model)
        self.n_frames = int(n_frames)

    @property
    def dt(self) -> float:
        """Seconds of simulated time per env step."""
        return float(self.mj_model.opt.timestep) * self.n_frames

    @property
    def action_size(self) -> int:
        return int(self.mj_model.nu)

    @property
    def action_low(self) -> np.ndarray:
        return self.mj_model.actuator_ctrlrange[:, 0].astype(np.float32)

    @property
    def action_high(self) -> np.ndarray:
        return self.mj_model.actuator_ctrlrange[:, 1].astype(np.float32)

    def pipeline_init(self, qpos: jax.Array, qvel: jax.Array):
        """mjx.Data at this (qpos, qvel) with zero ctrl, and its kinematics (body poses, the
        normalised quaternions). Not `mjx.forward`: every `mjx.step` starts with a forward pass
        from qpos, qvel, ctrl and the solver's warm start, which forward leaves at zero, so the
        steps that follow are the same either way (tests/envs/test_pointmaze.py), and the collision and
        constraint solve that forward would add were most of a reset's compile time. Accelerations,
        contacts and constraint forces of the reset data are therefore zero until the first step."""
        from mujoco import mjx

        data = mjx.make_data(self.sys)
        data = data.replace(qpos=jnp.asarray(qpos, jnp.float32), qvel=jnp.asarray(qvel, jnp.float32),
                            ctrl=jnp.zeros(self.mj_model.nu, jnp.float32))
        return mjx.kinematics(self.sys, data)

    def physics_step(self, data, ctrl: jax.Array):
        """One physics step; override to add e.g. velocity clipping before it."""
        from mujoco import mjx

        return mjx.step(self.sys, data.replace(ctrl=ctrl))

    def pipeline_step(self, data, ctrl: jax.Array):
        if self.n_frames == 1:
            return self.physics_step(data, ctrl)
        return jax.lax.scan(lambda d, _: (self.physics_step(d, ctrl), None), data, None, self.n_frames)[0]


# ------------------------------------------------------------------------------------ mazes


class MazeEnv(MjxEnv):
    """A robot in a D4RL maze, the task both PointMaze and AntMaze share.

    Subclasses supply the robot: `init_qpos_qvel(key, xy) -> (qpos, qvel)`, `get_obs(data)`,
    `get_xy(data)` (torso/ball xy; also `obs[:2]` in both of ours).

    Task (D4RL): start at the reset cell (or, `start='random'`, at a uniformly random free cell),
    goal = evaluation cell centre + U[0, 1)^2, success when ||xy - goal|| <= 0.5. Reward
    `sparse` is 1.0 on success, `dense` is -||goal - xy||. With `terminate_on_success`
    (evaluation) `done` = success; otherwise episodes end only by the time limit (wrap with
    `EpisodeWrapper(env, env.horizon)`).

    `info['goal']` (2,) is the goal the reward refers to; `metrics['success']` and
    `metrics['distance']` are set every step.
    """

    def __init__(self, xml: str, maze: maps.Maze, n_frames: int, *, reward_type: str = "sparse",
                 terminate_on_success: bool = True, start: str = "reset"):
        if reward_type not in ("sparse", "dense"):
            raise ConfigError(f"reward_type={reward_type!r}: choose 'sparse' or 'dense'")
        if start not in ("reset", "random"):
            raise ConfigError(f"start={start!r}: choose 'reset' (D4RL evaluation) or 'random'")
        super().__init__(xml, n_frames)
        self.maze = maze
        self.reward_type = reward_type
        self.terminate_on_success = bool(terminate_on_success)
        self.start = start
        self._free_xy = jnp.asarray(maze.cell_to_xy(maze.free_cells))

    @property
    def horizon(self) -> int:
        return self.maze.horizon

    # robot hooks ---------------------------------------------------------------------------
    @abc.abstractmethod
    def init_qpos_qvel(self, key: jax.Array, xy: jax.Array) -> tuple[jax.Array, jax.Array]: ...

    @abc.abstractmethod
    def get_obs(self, data) -> jax.Array: ...

    @abc.abstractmethod
    def get_xy(self, data) -> jax.Array: ...

    # task ----------------------------------------------------------------------------------
    def sample_goal(self, key: jax.Array) -> jax.Array:
        """D4RL evaluation goal: eval cell centre + U[0, 0.25 s)^2."""
        return jnp.asarray(self.maze.eval_goal_xy) + jax.random.uniform(key, (2,), maxval=maps.GOAL_NOISE)

    def sample_start(self, key: jax.Array) -> jax.Array:
        """Centre of the reset cell (or of a random free cell); the robot adds its own noise."""
        if self.start == "reset":
            return jnp.asarray(self.maze.reset_xy)
        return self._free_xy[jax.random.randint(key, (), 0, self._free_xy.shape[0])]

    def reset(self, key: jax.Array) -> EnvState:
        k_start, k_goal, k_robot = jax.random.split(key, 3)
        return self.reset_to(k_robot, self.sample_start(k_start), self.sample_goal(k_goal))

    def reset_to(self, key: jax.Array, start_xy: jax.Array, goal_xy: jax.Array) -> EnvState:
        """Reset with the robot near `start_xy` and the reward's goal at `goal_xy`."""
        qpos, qvel = self.init_qpos_qvel(key, jnp.asarray(start_xy, jnp.float32))
        return self.restore(qpos, qvel, goal_xy)

    def restore(self, qpos: jax.Array, qvel: jax.Array, goal_xy: jax.Array) -> EnvState:
        """The state with this physics state (e.g. a dataset's `infos/qpos`, `infos/qvel` row) and
        the reward's goal at `goal_xy`: replaying or re-simulating recorded behaviour."""
        data = self.pipeline_init(qpos, qvel)
        goal = jnp.asarray(goal_xy, jnp.float32)
        dist = jnp.linalg.norm(self.get_xy(data) - goal)
        zero = jnp.zeros((), jnp.float32)
        metrics = {"success": (dist <= maps.SUCCESS_RADIUS).astype(jnp.float32), "distance": dist}
        return EnvState(data=data, obs=self.get_obs(data), reward=zero, done=zero,
                        metrics=metrics, info={"goal": goal})

    def action_to_ctrl(self, action: jax.Array) -> jax.Array:
        return jnp.clip(action, self.action_low, self.action_high)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        data = self.pipeline_step(state.data, self.action_to_ctrl(action))
        goal = state.info["goal"]
        dist = jnp.linalg.norm(self.get_xy(data) - goal)
        success = (dist <= maps.SUCCESS_RADIUS).astype(jnp.float32)
        reward = success if self.reward_type == "sparse" else -dist
        done = success if self.terminate_on_success else jnp.zeros_like(success)
        return state.replace(data=data, obs=self.get_obs(data), reward=reward.astype(jnp.float32),
                             done=done, metrics={"success": success, "distance": dist})
