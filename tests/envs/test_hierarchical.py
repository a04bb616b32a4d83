"""LatentActionWrapper and hierarchical_policy against stepping the env by hand (plain Python)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from opal_jax.envs.hierarchical import HierarchicalParams, LatentActionWrapper, hierarchical_policy
from opal_jax.errors import ConfigError


@struct.dataclass
class ToyState:
    data: jax.Array
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict


class ToyLine:
    """x in R^2; action moves it by 0.1*clip(a); reward = x[0]; terminal once x[0] >= 1."""

    observation_size = 2
    action_size = 2

    def reset(self, key):
        x = jnp.array([0.0, 0.0]) + 0.01 * jax.random.uniform(key, (2,))
        return ToyState(x, x, jnp.zeros(()), jnp.zeros(()), {"x": x[0]}, {})

    def step(self, state, action):
        x = state.data + 0.1 * jnp.clip(action, -1.0, 1.0)
        done = (x[0] >= 1.0).astype(jnp.float32)
        return state.replace(data=x, obs=x, reward=x[0], done=done, metrics={"x": x[0]})


class TimeLimit:
    """Like brax's EpisodeWrapper, including its in-place mutation of `state.info`."""

    def __init__(self, env, episode_length):
        self.env, self.episode_length = env, episode_length
        self.observation_size, self.action_size = env.observation_size, env.action_size

    def reset(self, key):
        s = self.env.reset(key)
        s.info["steps"] = jnp.zeros(())
        s.info["truncation"] = jnp.zeros(())
        return s

    def step(self, state, action):
        s = self.env.step(state, action)
        steps = s.info["steps"] + 1
        out = steps >= self.episode_length
        s.info["truncation"] = jnp.where(out, 1.0 - s.done, 0.0)
        s.info["steps"] = steps
        return s.replace(done=jnp.where(out, 1.0, s.done))


def decode(params, obs, z, key):
    # Deterministic and state-dependent, so a wrong obs at any inner step changes the result.
    return z + params * obs


GAMMA = 0.9


def by_hand(env, state, z, c, params=0.1):
    """One latent step in plain Python: (state, sum gamma^t r_t, gamma^k, k)."""
    ret, k = 0.0, 0
    for _ in range(c):
        if float(state.done) > 0:
            break
        state = env.step(state, decode(params, state.obs, z, None))
        ret += GAMMA**k * float(state.reward)
        k += 1
    return state, ret, GAMMA**k, k


@pytest.mark.parametrize("episode_length", [1000, 13])
def test_latent_step_bookkeeping_equals_stepping_by_hand(episode_length):
    c = 4
    inner = TimeLimit(ToyLine(), episode_length)
    env = LatentActionWrapper(inner, decode, c, GAMMA, params=0.1, latent_size=2)
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    zs = [jnp.array([0.5, -0.2]), jnp.array([1.0, 0.3]), jnp.array([-0.3, 1.0]), jnp.array([1.0, 1.0])] * 3

    hs = reset(jax.random.PRNGKey(3))
    ref = inner.reset(jax.random.split(jax.random.PRNGKey(3))[0])
    np.testing.assert_allclose(hs.obs, ref.obs)
    saw_early_end = False
    for z in zs:
        was_done = float(ref.done) > 0
        ref, ret, disc, k = by_hand(inner, ref, z, c)
        hs = step(hs, z)
        np.testing.assert_allclose(hs.obs, ref.obs, rtol=1e-6)
        np.testing.assert_allclose(hs.reward, ret, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(hs.info["discount"], disc, rtol=1e-6)
        assert int(hs.info["low_level_steps"]) == k
        assert float(hs.done) == float(ref.done)
        assert float(hs.info["truncation"]) == float(ref.info["truncation"])
        np.testing.assert_allclose(hs.metrics["x"], ref.metrics["x"], rtol=1e-6)
        if was_done:  # a finished episode does not move, earns nothing, takes no step
            assert k == 0 and float(hs.reward) == 0.0
        saw_early_end |= 0 < k < c
    assert float(hs.done) == 1.0
    assert saw_early_end, "the scenario should end an episode inside a latent action"
    if episode_length == 13:  # 13 is not a multiple of c: time-out after 1 of 4 steps
        assert float(hs.info["truncation"]) == 1.0
        assert int(hs.info["steps"]) == 13


def test_terminal_inside_window_freezes_state():
    c = 10
    env = LatentActionWrapper(ToyLine(), decode, c, GAMMA, params=0.0, latent_size=2)
    s = env.reset(jax.random.PRNGKey(0))
    s = s.replace(data=jnp.array([0.75, 0.0]), obs=jnp.array([0.75, 0.0]))
    s = jax.jit(env.step)(s, jnp.array([1.0, 1.0]))
    # x0: 0.85, 0.95, 1.05 -> terminal after 3 steps; nothing moves afterwards
    assert int(s.info["low_level_steps"]) == 3
    np.testing.assert_allclose(s.obs, [1.05, 0.3], rtol=1e-5)
    np.testing.assert_allclose(s.reward, 0.85 + GAMMA * 0.95 + GAMMA**2 * 1.05, rtol=1e-5)
    np.testing.assert_allclose(s.info["discount"], GAMMA**3, rtol=1e-6)
    assert float(s.done) == 1.0 and float(s.info["truncation"]) == 0.0


def test_vmapped_wrapper_and_params_override():
    c = 3
    env = LatentActionWrapper(ToyLine(), decode, c, GAMMA, latent_size=2)
    keys = jax.random.split(jax.random.PRNGKey(1), 5)
    s = jax.vmap(env.reset)(keys)
    z = jnp.linspace(-1, 1, 10).reshape(5, 2)
    out = jax.jit(jax.vmap(lambda st, zz: env.step(st, zz, params=0.2)))(s, z)
    for i in range(5):
        ref = ToyLine().reset(jax.random.split(keys[i])[0])
        ref, ret, _, _ = by_hand(ToyLine(), ref, z[i], c, params=0.2)
        np.testing.assert_allclose(out.obs[i], ref.obs, rtol=1e-6)
        np.testing.assert_allclose(out.reward[i], ret, rtol=1e-5)
    assert out.info["low_level_steps"].shape == (5,)


def test_decode_gets_a_fresh_key_every_low_level_step():
    c = 5
    noisy = lambda p, obs, z, key: z + jax.random.normal(key, z.shape)
    env = LatentActionWrapper(ToyLine(), noisy, c, GAMMA, latent_size=2)
    s0 = env.reset(jax.random.PRNGKey(0))
    s1 = jax.jit(env.step)(s0, jnp.zeros(2))
    s2 = jax.jit(env.step)(s1, jnp.zeros(2))
    d1, d2 = s1.obs - s0.obs, s2.obs - s1.obs
    assert not np.allclose(d1, d2)  # the rng in info advances between latent steps
    assert not np.array_equal(s1.info["latent_rng"], s0.info["latent_rng"])


def test_bad_config_raises():
    with pytest.raises(ConfigError):
        LatentActionWrapper(ToyLine(), decode, 0)
    with pytest.raises(ConfigError):
        LatentActionWrapper(ToyLine(), decode, 3, gamma=1.5)
    with pytest.raises(ConfigError):
        _ = LatentActionWrapper(ToyLine(), decode, 3).action_size
    with pytest.raises(ConfigError):
        hierarchical_policy(lambda p, o, k: o, decode, 2.5)


def task_policy(params, obs, key):
    # Scripted: head for (0.8, 0.5) (never terminal) from wherever the latent is picked.
    return params * (jnp.array([0.8, 0.5]) - obs)


@pytest.mark.parametrize("c", [4, 1])  # 1: a new z at every step (imitation --replan-every 1)
def test_hierarchical_policy_rollout_equals_stepping_by_hand(c):
    T = 18
    env = ToyLine()
    pol = hierarchical_policy(task_policy, decode, c)
    params = HierarchicalParams(task=jnp.asarray(2.0), primitive=jnp.asarray(0.1))

    def rollout(key):
        s = env.reset(key)

        def body(carry, k):
            s, pc = carry
            a, pc = pol(params, s.obs, pc, k)
            return (env.step(s, a), pc), (s.obs, a)

        _, (obs, acts) = jax.lax.scan(body, (s, pol.init(2)), jax.random.split(key, T))
        return obs, acts

    obs, acts = jax.jit(rollout)(jax.random.PRNGKey(7))

    s = env.reset(jax.random.PRNGKey(7))
    for t in range(T):
        if t % c == 0:
            z = task_policy(2.0, s.obs, None)
        a = decode(0.1, s.obs, z, None)
        np.testing.assert_allclose(obs[t], s.obs, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(acts[t], a, rtol=1e-5, atol=1e-6)
        s = env.step(s, a)

    # The same task policy on the latent-action env visits the same states every c steps.
    lenv = LatentActionWrapper(env, decode, c, GAMMA, params=0.1, latent_size=2)
    ls = lenv.reset(jax.random.PRNGKey(11))
    ls = ls.replace(obs=obs[0], data=obs[0])
    latent_step = jax.jit(lenv.step)  # one jit for the loop (a new one per step compiles each time)
    for j in range(T // c):
        np.testing.assert_allclose(ls.obs, obs[j * c], rtol=1e-5, atol=1e-6)
        ls = latent_step(ls, task_policy(2.0, ls.obs, None))


def test_hierarchical_policy_batched_carry():
    c = 3
    pol = hierarchical_policy(task_policy, decode, c)
    params = HierarchicalParams(task=jnp.asarray(1.0), primitive=jnp.asarray(0.0))
    carry = pol.init(2, (4,))
    obs = jnp.arange(8.0).reshape(4, 2) / 10
    a0, carry = pol(params, obs, carry, jax.random.PRNGKey(0))
    np.testing.assert_allclose(a0, jnp.array([0.8, 0.5]) - obs, rtol=1e-6)
    a1, carry = pol(params, obs + 5.0, carry, jax.random.PRNGKey(1))
    np.testing.assert_allclose(a1, a0)  # z is held until c steps have passed
    assert carry.t.tolist() == [2, 2, 2, 2]
