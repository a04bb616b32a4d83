"""Evaluation under D4RL's AntMaze protocol, all episodes in parallel, one jit.

Protocol (SPEC §5): start at the reset cell, goal = evaluation cell + U[0, 1)^2, success when
the robot's xy is within 0.5 of the goal, the episode ends on success, horizon 700 (umaze) /
1000 (medium, large), 100 episodes. An env built by `registry.make_env(name)` is already that
task; `evaluate` runs `horizon` steps with `lax.scan` and freezes each episode once it is done.

Policies, one observation at a time (evaluate vmaps them over episodes):
- stateless: `policy_fn(params, obs, key) -> action`;
- stateful (pass `init_carry`): `policy_fn(params, obs, carry, key) -> (action, carry)`, with
  `init_carry` either a pytree (the same start carry for every episode) or a function
  `init_carry(env_state) -> carry` of the episode's reset state (e.g. to read the goal). The
  hierarchical policy (`envs.hierarchical.hierarchical_policy`) plugs in as
  `evaluate(env, hp, HierarchicalParams(task, primitive), key, init_carry=hp.init(latent_dim))`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from opal_jax.errors import ConfigError


def make_evaluator(env, policy_fn: Callable, num_episodes: int = 100, *, horizon: int | None = None,
                   init_carry: Any = None, num_trajectories: int = 10) -> Callable:
    """-> pure `run(params, key) -> dict of arrays`, to jit (or call inside a bigger jit).

    Output: `success (E,)` float (1 if `metrics['success']` was ever 1), `steps (E,)` int32
    (steps until done, = horizon when never done), `final_distance (E,)`, `return (E,)`, `goal (E, 2)`, `xy (K, T+1, 2)` the first K
    episodes' xy (frozen after done), with E = num_episodes, K = num_trajectories, T = horizon;
    for envs with an `upside_down(obs)` test (the ant) also `flipped (E,)`: 1 where the episode
    ended with the body on its back (a failure mode the success rate alone does not show).
    """
    if num_episodes < 1:
        raise ConfigError(f"num_episodes={num_episodes} must be >= 1")
    horizon = int(horizon or getattr(env, "horizon", 0))
    if horizon < 1:
        raise ConfigError("horizon unknown: pass horizon= (the env has no .horizon)")
    num_trajectories = min(int(num_trajectories), num_episodes)
    stateful = init_carry is not None
    get_xy = env.get_xy if hasattr(env, "get_xy") else (lambda data: data.qpos[:2])

    def one_episode(params, key):
        k_reset, k_run = jax.random.split(key)
        state = env.reset(k_reset)
        if not stateful:
            carry = None
        elif callable(init_carry) and not hasattr(init_carry, "shape"):
            carry = init_carry(state)
        else:
            carry = init_carry

        def step(c, k):
            state, carry, done, steps, ret, succeeded = c
            if stateful:
                action, new_carry = policy_fn(params, state.obs, carry, k)
            else:
                action, new_carry = policy_fn(params, state.obs, k), None
            nxt = env.step(state, action)
            alive = done <= 0
            # freeze finished episodes: state, carry and counters stay at their terminal values
            state = jax.tree.map(lambda a, b: jnp.where(alive, a, b), nxt, state)
            carry = jax.tree.map(lambda a, b: jnp.where(alive, a, b), new_carry, carry)
            ret = ret + jnp.where(alive, nxt.reward, 0.0)
            steps = steps + alive.astype(jnp.int32)
            done = jnp.where(alive, nxt.done, done)
            succeeded = jnp.maximum(succeeded, jnp.where(alive, nxt.metrics["success"], 0.0))
            return (state, carry, done, steps, ret, succeeded), get_xy(state.data)

        xy0 = get_xy(state.data)
        zero = jnp.zeros((), jnp.float32)
        c0 = (state, carry, state.done, jnp.zeros((), jnp.int32), zero, zero)
        (state, _, done, steps, ret, succeeded), xy = jax.lax.scan(step, c0, jax.random.split(k_run, horizon))
        xy = jnp.concatenate([xy0[None], xy])
        out = {"success": succeeded, "steps": steps,
               "final_distance": state.metrics["distance"], "return": ret,
               "goal": state.info["goal"], "xy": xy}
        if hasattr(env, "upside_down"):
            out["flipped"] = env.upside_down(state.obs).astype(jnp.float32)
        return out

    def run(params, key):
        out = jax.vmap(one_episode, in_axes=(None, 0))(params, jax.random.split(key, num_episodes))
        out["xy"] = out["xy"][:num_trajectories]
        return out

    return run


def summarize(out: dict) -> dict:
    """Host-side metrics of `run`'s output: success_rate, mean_steps_to_success (NaN if no
    success), final_distance, return, and the trajectory sample."""
    out = jax.device_get(out)
    success = np.asarray(out["success"]) > 0
    steps = np.asarray(out["steps"])
    return {
        "success_rate": float(success.mean()),
        "mean_steps_to_success": float(steps[success].mean()) if success.any() else float("nan"),
        "final_distance": float(np.mean(out["final_distance"])),
        "return": float(np.mean(out["return"])),
        "num_episodes": int(success.size),
        "success": success,
        "steps": steps,
        "goals": np.asarray(out["goal"]),
        "trajectories": np.asarray(out["xy"]),
    }


@functools.lru_cache(maxsize=16)
def _jitted(env, policy_fn, num_episodes, horizon, init_carry_fn, num_trajectories):
    if init_carry_fn is None:
        run = make_evaluator(env, policy_fn, num_episodes, horizon=horizon, num_trajectories=num_trajectories)
        return jax.jit(lambda params, key, carry: run(params, key))

    def run_with_carry(params, key, carry):
        init = init_carry_fn if init_carry_fn != "pytree" else carry
        return make_evaluator(env, policy_fn, num_episodes, horizon=horizon, init_carry=init,
                              num_trajectories=num_trajectories)(params, key)

    return jax.jit(run_with_carry)


def evaluate(env, policy_fn: Callable, policy_params: Any, key: jax.Array, num_episodes: int = 100, *,
             init_carry: Any = None, horizon: int | None = None, num_trajectories: int = 10,
             **env_kwargs) -> dict:
    """Run `num_episodes` evaluation episodes in parallel and summarise them (see `summarize`).

    `env`: an env or a name for `registry.make_env` (with `env_kwargs`, e.g. reward_type). The
    compiled function is cached per (env, policy_fn, sizes), so repeated calls with new params
    or keys do not recompile.
    """
    if isinstance(env, str):
        env = _make_cached(env, tuple(sorted(env_kwargs.items())))
    elif env_kwargs:
        raise ConfigError(f"env keyword arguments {sorted(env_kwargs)} need an env name, not an env")
    if init_carry is None:
        carry_key, carry = None, None
    elif callable(init_carry) and not hasattr(init_carry, "shape"):
        carry_key, carry = init_carry, None
    else:
        carry_key, carry = "pytree", init_carry
    fn = _jitted(env, policy_fn, int(num_episodes), horizon, carry_key, int(num_trajectories))
    return summarize(fn(policy_params, key, carry))


@functools.lru_cache(maxsize=8)
def _make_cached(name, kwargs):
    from opal_jax.envs.registry import make_env

    return make_env(name, **dict(kwargs))
