"""Temporal abstraction over an environment: one latent action z runs the primitive policy for c
low-level steps (paper Sec. 4, "Act"; appendix A.1-A.2).

Two ways to act with primitives, for the two ways an agent meets the environment:

* `LatentActionWrapper` is an `Env` whose action is z: training on it (SAC+OPAL) and
  evaluating a task policy on it see one transition per z, with the summed discounted reward
  and the discount `gamma^k` of the `k <= c` low-level steps actually taken.
* `hierarchical_policy` is a policy on the flat env that keeps z (and a step counter) in its
  carry and picks a new z every c steps: what `envs/eval.py` runs when it steps the raw env.

Both mask after `done`: once the episode has ended inside a latent action, no reward, no
discount and no movement is counted for the rest of the c steps, and the state is frozen at the
terminal step (so success metrics, positions and `truncation` are those of the last real step).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from opal_jax.errors import ConfigError

# decode_fn(params, obs, z, key) -> action: the primitive policy pi_theta(a | s, z), sampled or
# its mean (the caller decides; the key is there for sampling).
DecodeFn = Callable[[Any, jax.Array, jax.Array, jax.Array], jax.Array]
# task_policy_fn(params, obs, key) -> z: the task policy pi_psi(z | s).
TaskPolicyFn = Callable[[Any, jax.Array, jax.Array], jax.Array]

# info keys this wrapper owns; they are kept away from the inner env, which may rebuild its info.
_OWN_KEYS = ("latent_rng", "low_level_steps", "discount")


def _tree_where(cond: jax.Array, x: Any, y: Any) -> Any:
    """where(cond, x, y) leaf by leaf; cond's shape is a prefix of every leaf's shape."""

    def pick(a, b):
        c = jnp.reshape(cond, cond.shape + (1,) * (jnp.ndim(a) - cond.ndim))
        return jnp.where(c, a, b)

    return jax.tree.map(pick, x, y)


def _fresh_containers(tree: Any) -> Any:
    # Brax-style wrappers mutate `state.info` in place inside `step`; new dicts keep such a
    # mutation from leaking into the pre-step state we may need to freeze on.
    return jax.tree.map(lambda x: x, tree)


class LatentActionWrapper:
    """An env whose action is a latent z: `step(state, z)` runs `decode_fn` for c low-level steps.

    Wrap order: `VmapWrapper(LatentActionWrapper(EpisodeWrapper(env)))`, with auto-reset (if
    any) outside. The inner env is unbatched; its episode length counts low-level steps, so a
    time-out inside a latent action ends it there with `info['truncation'] = 1`.

    The returned high-level state has
      reward                  sum_{t<k} gamma^t r_t over the k low-level steps actually taken;
      done                    the inner env's done after those steps (terminal or time-out);
      info['truncation']      the inner env's truncation at the last real step (bootstrap on it);
      info['discount']        gamma^k: the discount to the next high-level state (k < c only
                              when the episode ended inside the window, where it is unused);
      info['low_level_steps'] k, for counting environment steps fairly across methods.
    A step from a state that is already done takes no low-level step (k = 0, reward 0), so an
    evaluation that keeps stepping finished episodes does not move them.

    `params` are the primitive policy's parameters, passed to `decode_fn`; `step(..., params=p)`
    overrides them (e.g. traced parameters inside a vmapped sweep).
    """

    def __init__(self, env: Any, decode_fn: DecodeFn, c: int, gamma: float = 0.99, *,
                 params: Any = None, latent_size: int | None = None):
        if int(c) != c or c < 1:
            raise ConfigError(f"c (primitive length) must be a positive integer, got {c!r}")
        if not 0.0 < gamma <= 1.0:
            raise ConfigError(f"gamma must be in (0, 1], got {gamma}")
        self.env = env
        self.decode_fn = decode_fn
        self.c = int(c)
        self.gamma = float(gamma)
        self.params = params
        self._latent_size = latent_size
        self._inner_has_truncation: bool | None = None

    # ---- Env protocol -------------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return self.env.observation_size

    @property
    def action_size(self) -> int:
        if self._latent_size is None:
            raise ConfigError("LatentActionWrapper(latent_size=...) is needed to report action_size (dim z)")
        return self._latent_size

    def __getattr__(self, name: str) -> Any:
        # Everything else (goal, maze map, episode_length, ...) is the inner env's.
        if name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)

    def reset(self, key: jax.Array) -> Any:
        env_key, latent_key = jax.random.split(key)
        state = self.env.reset(env_key)
        self._inner_has_truncation = "truncation" in state.info
        info = dict(state.info)
        if not self._inner_has_truncation:
            info["truncation"] = jnp.zeros_like(state.done)
        info["latent_rng"] = latent_key
        info["low_level_steps"] = jnp.zeros((), jnp.int32)
        info["discount"] = jnp.ones((), jnp.float32)
        return state.replace(reward=jnp.zeros_like(state.reward), info=info)

    def step(self, state: Any, z: jax.Array, params: Any = None) -> Any:
        params = self.params if params is None else params
        if self._inner_has_truncation is None:  # step traced before reset: look at reset's output
            shapes = jax.eval_shape(self.env.reset, state.info["latent_rng"])
            self._inner_has_truncation = "truncation" in shapes.info
        own = set(_OWN_KEYS) | (set() if self._inner_has_truncation else {"truncation"})
        inner = state.replace(info={k: v for k, v in state.info.items() if k not in own})
        latent_rng, key = jax.random.split(state.info["latent_rng"])

        gamma = jnp.asarray(self.gamma, jnp.float32)
        done0 = jnp.asarray(state.done)

        def low_level_step(carry, step_key):
            s, ret, disc, alive, k = carry
            action = self.decode_fn(params, s.obs, z, step_key)
            nxt = self.env.step(_fresh_containers(s), action)
            ret = ret + jnp.where(alive, disc * nxt.reward, 0.0)
            disc = jnp.where(alive, disc * gamma, disc)
            k = k + alive.astype(jnp.int32)
            s = _tree_where(alive, nxt, s)
            alive = alive & (nxt.done <= 0)
            return (s, ret, disc, alive, k), None

        carry0 = (inner, jnp.zeros_like(state.reward, dtype=jnp.float32),
                  jnp.ones_like(state.reward, dtype=jnp.float32), done0 <= 0,
                  jnp.zeros(done0.shape, jnp.int32))
        (final, ret, disc, _, k), _ = jax.lax.scan(
            low_level_step, carry0, jax.random.split(key, self.c))

        info = dict(final.info)
        if not self._inner_has_truncation:
            info["truncation"] = jnp.zeros_like(final.done)
        info["latent_rng"] = latent_rng
        info["low_level_steps"] = k
        info["discount"] = disc
        return final.replace(reward=ret.astype(jnp.asarray(state.reward).dtype), info=info)


@struct.dataclass
class HierarchicalCarry:
    """What a hierarchical policy remembers between low-level steps."""

    z: jax.Array
    """The latent action in force."""
    t: jax.Array
    """Low-level steps since z was picked (0 = pick a new z now)."""


@struct.dataclass
class HierarchicalParams:
    task: Any
    """Parameters of the task policy pi_psi(z | s)."""
    primitive: Any
    """Parameters of the primitive policy pi_theta(a | s, z)."""


class hierarchical_policy:  # noqa: N801 - used like a function: hierarchical_policy(task, decode, c)
    """A flat policy that picks z every c steps and decodes it in between.

    `init(latent_size, batch_shape=())` -> carry; `policy(params, obs, carry, key) ->
    (action, carry)` with `params = HierarchicalParams(task, primitive)`; obs unbatched or with
    the carry's batch shape (keys then have that batch shape too, or are split per row here).
    """

    def __init__(self, task_policy_fn: TaskPolicyFn, decode_fn: DecodeFn, c: int):
        if int(c) != c or c < 1:
            raise ConfigError(f"c (primitive length) must be a positive integer, got {c!r}")
        self.task_policy_fn = task_policy_fn
        self.decode_fn = decode_fn
        self.c = int(c)

    def init(self, latent_size: int, batch_shape: tuple[int, ...] = ()) -> HierarchicalCarry:
        return HierarchicalCarry(z=jnp.zeros(batch_shape + (latent_size,), jnp.float32),
                                 t=jnp.zeros(batch_shape, jnp.int32))

    def _single(self, params: HierarchicalParams, obs, carry: HierarchicalCarry, key):
        task_key, act_key = jax.random.split(key)
        z = jax.lax.cond(carry.t == 0,
                         lambda: self.task_policy_fn(params.task, obs, task_key).astype(carry.z.dtype),
                         lambda: carry.z)
        action = self.decode_fn(params.primitive, obs, z, act_key)
        return action, HierarchicalCarry(z=z, t=(carry.t + 1) % self.c)

    def __call__(self, params: HierarchicalParams, obs, carry: HierarchicalCarry, key):
        batch = carry.t.shape
        if not batch:
            return self._single(params, obs, carry, key)
        if key.shape[:-1] != batch:
            key = jax.random.split(key, batch).reshape(batch + key.shape[-1:])
        f = self._single
        for _ in batch:
            f = jax.vmap(f, in_axes=(None, 0, 0, 0))
        return f(params, obs, carry, key)
