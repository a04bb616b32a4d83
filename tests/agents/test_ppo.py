"""PPO probe with a known answer: a 1-D point must move to a random target."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from opal_jax.agents import ppo
from opal_jax.envs.core import Env, EnvState, wrap_for_training
from opal_jax.errors import ConfigError

STEP = 0.25
HORIZON = 10


class PointToTarget(Env):
    """x' = x + 0.25 clip(a, -1, 1); reward -|x' - target|; x starts at 0, target ~ U(-1, 1).
    The optimum moves at full speed toward the target and stops there: from 0 every target is
    reachable within 4 of the 10 steps."""

    def reset(self, key):
        target = jax.random.uniform(key, (), minval=-1.0, maxval=1.0)
        data = jnp.stack([jnp.zeros(()), target])
        return EnvState(data=data, obs=data, reward=jnp.zeros(()), done=jnp.zeros(()),
                        metrics={"distance": jnp.abs(target)}, info={})

    def step(self, state, action):
        x, target = state.data[0], state.data[1]
        x = x + STEP * jnp.clip(action[0], -1.0, 1.0)
        data = jnp.stack([x, target])
        dist = jnp.abs(x - target)
        return state.replace(data=data, obs=data, reward=-dist, metrics={"distance": dist})

    @property
    def action_size(self):
        return 1


def _final_distance(pi, params, env, key, n=256):
    def episode(k):
        k0, k1 = jax.random.split(k)
        s = env.reset(k0)
        s = jax.lax.fori_loop(0, HORIZON, lambda i, s: env.step(s, pi(params, s.obs, jax.random.fold_in(k1, i))), s)
        return s.metrics["distance"]

    return float(jax.jit(jax.vmap(episode))(jax.random.split(key, n)).mean())


@pytest.mark.timeout(300)
def test_ppo_moves_the_point_to_its_target():
    cfg = ppo.PPOConfig(num_envs=64, unroll_length=20, num_minibatches=4, update_epochs=4, hidden_sizes=(32, 32))
    hp = ppo.PPOHParams(learning_rate=3e-3, gamma=0.9, entropy_coef=0.0)
    base = PointToTarget()
    env = wrap_for_training(base, HORIZON, batch_size=cfg.num_envs)
    state = ppo.init(jax.random.PRNGKey(0), env, cfg, hp)
    pi = ppo.policy_fn(base, cfg, deterministic=True)
    before = _final_distance(pi, (state.policy_params, state.obs_stats), base, jax.random.PRNGKey(1))
    train = ppo.make_train_step(env, cfg, num_updates=150)
    state, metrics = train(state)
    after = _final_distance(pi, (state.policy_params, state.obs_stats), base, jax.random.PRNGKey(1))
    # the untrained policy barely moves (|target| ~ U(0, 1) averages 0.5); the optimum ends at 0
    assert before > 0.4
    assert after < 0.08, (before, after)
    r = np.asarray(metrics["reward"])
    assert r[-10:].mean() > r[:10].mean() + 0.1
    assert int(state.step) == 150
    assert np.isfinite(np.asarray(metrics["value_loss"])).all()


def test_gae_matches_a_python_loop():
    rng = np.random.default_rng(0)
    T, B = 7, 3
    r, v, nv = (rng.normal(size=(T, B)).astype(np.float32) for _ in range(3))
    d = (rng.uniform(size=(T, B)) < 0.3).astype(np.float32)
    adv, tgt = ppo.gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(nv), jnp.asarray(d), 0.9, 0.8)
    want = np.zeros((T, B))
    run = np.zeros(B)
    for t in reversed(range(T)):
        delta = r[t] + 0.9 * (1 - d[t]) * nv[t] - v[t]
        run = delta + 0.9 * 0.8 * (1 - d[t]) * run
        want[t] = run
    np.testing.assert_allclose(np.asarray(adv), want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(tgt), want + v, rtol=1e-5, atol=1e-5)


def test_running_stats_match_numpy():
    rng = np.random.default_rng(1)
    xs = [rng.normal(loc=3.0, scale=2.0, size=(50, 4)) for _ in range(5)]
    s = ppo.RunningStats.create(4)
    for x in xs:
        s = s.update(jnp.asarray(x))
    allx = np.concatenate(xs)
    np.testing.assert_allclose(np.asarray(s.mean), allx.mean(0), rtol=1e-3)
    np.testing.assert_allclose(np.asarray(s.var), allx.var(0), rtol=1e-3)


def test_bad_minibatch_split():
    env = wrap_for_training(PointToTarget(), HORIZON, batch_size=6)
    with pytest.raises(ConfigError):
        ppo.init(jax.random.PRNGKey(0), env, ppo.PPOConfig(num_envs=6, unroll_length=5, num_minibatches=4))


def test_vmapped_init_over_seeds():
    cfg = ppo.PPOConfig(num_envs=8, unroll_length=4, num_minibatches=2, hidden_sizes=(8,))
    env = wrap_for_training(PointToTarget(), HORIZON, batch_size=cfg.num_envs)
    run = jax.jit(lambda k: ppo.update(ppo.init(k, env, cfg), env, cfg))
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    states, m = jax.jit(jax.vmap(run))(keys)
    assert m["reward"].shape == (3,)
    solo, m0 = run(keys[1])
    np.testing.assert_allclose(np.asarray(m["reward"][1]), np.asarray(m0["reward"]), rtol=1e-5)
