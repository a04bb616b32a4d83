"""CQL probes with known answers (CPU, small networks)."""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from opal_jax.agents import cql
from opal_jax.data.relabel import Transitions, to_device
from opal_jax.errors import ConfigError

# One-step bandit: a single state, two behaviour modes in the data.
#   a ~ -0.5 + N(0, 0.05^2): reward 0      a ~ +0.5 + N(0, 0.05^2): reward 1
# Every transition is terminal, so Q(s, a) should fit the reward on the data's support.
GOOD, BAD = 0.5, -0.5


def bandit_data(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    good = rng.random(n) < 0.5
    actions = np.where(good, GOOD, BAD) + 0.05 * rng.standard_normal(n)
    obs = np.zeros((n, 1), np.float32)
    return to_device(Transitions(
        observations=obs, actions=actions[:, None].astype(np.float32),
        rewards=good.astype(np.float32), next_observations=obs,
        dones=np.ones(n, np.float32), discount_sum=np.ones(n, np.float32)))


CFG = cql.CQLConfig(obs_dim=1, action_dim=1, actor_hidden=(32, 32), critic_hidden=(32, 32),
                    batch_size=64, num_cql_actions=4, lagrange=False)
# A low starting temperature so 2000 updates are enough for the policy to commit to a mode.
HP = cql.CQLHparams(actor_lr=1e-3, critic_lr=1e-3, cql_weight=1.0, init_temperature=0.1, temperature_lr=3e-3)


@functools.partial(jax.jit, static_argnums=(2, 3))
def _train(key, data, cfg, steps, hp=HP):
    step_fn = cql.make_step_fn(cfg)

    def body(state, i):
        state, m = step_fn(state, data, jax.random.fold_in(key, i))
        return state, m["cql_gap"]

    state = cql.init(jax.random.fold_in(key, 10**6), cfg, hp)
    state, _ = jax.lax.scan(body, state, jnp.arange(steps))
    return state


@pytest.fixture(scope="module")
def bandit_state():
    return _train(jax.random.PRNGKey(0), bandit_data(), CFG, 2000)


def test_conservative_on_unseen_actions(bandit_state):
    s = jnp.zeros((1, 1))
    q = lambda a: float(cql.q_values(bandit_state, CFG, s, jnp.full((1, 1), a))[0])
    q_best_data = q(GOOD)
    # the best in-data action is valued near its reward, above the bad mode
    assert 0.5 < q_best_data < 1.2
    assert q(BAD) < q_best_data - 0.25
    # actions the data never took are pushed far below the data's best value (and its reward)
    for a in (-1.0, -0.95, 0.0, 0.95, 1.0):
        assert q(a) < q_best_data - 1.0, (a, q(a), q_best_data)


def test_policy_picks_best_in_data_action(bandit_state):
    act = cql.policy_fn(CFG)(bandit_state, jnp.zeros((1, 1)), jax.random.PRNGKey(0))
    assert abs(float(act[0, 0]) - GOOD) < 0.1


def test_actor_bc_term_pulls_the_mode_to_the_data_mean():
    # With a heavy BC term the actor minimises E ||mode - a_data||^2 over the two modes, whose
    # minimiser is their mean (~0), not the best action GOOD that plain CQL picks (test above).
    hp = dataclasses.replace(HP, actor_bc_weight=50.0)
    state = _train(jax.random.PRNGKey(0), bandit_data(), CFG, 2000, hp)
    act = cql.policy_fn(CFG)(state, jnp.zeros((1, 1)), jax.random.PRNGKey(0))
    assert abs(float(act[0, 0])) < 0.15, float(act[0, 0])


def test_actor_bc_metric_is_the_squared_distance_of_the_mode():
    # actor_bc_sq is logged at every weight (0 too): the batch mean of ||mode pi(s) - a_data||^2
    state = cql.init(jax.random.PRNGKey(0), CFG, HP)
    batch = jax.tree.map(lambda x: x[:16], bandit_data())
    _, metrics = jax.jit(cql.update, static_argnums=3)(state, batch, jax.random.PRNGKey(1), CFG)
    actor, _ = cql.networks(CFG)
    mode = cql.policy(actor, state.actor_params, batch.observations, HP.action_scale).mode()
    want = float(jnp.mean(jnp.sum((mode - batch.actions) ** 2, axis=-1)))
    assert float(metrics["actor_bc_sq"]) == pytest.approx(want, rel=1e-5)


@pytest.mark.parametrize("gap_threshold,direction", [(-1e3, +1), (1e3, -1)])
def test_lagrange_alpha_moves_towards_target_gap(gap_threshold, direction):
    # alpha' grows while w * gap exceeds the threshold tau and shrinks otherwise; Adam's first
    # step moves log alpha' by exactly its learning rate.
    cfg = dataclasses.replace(CFG, lagrange=True)
    hp = dataclasses.replace(HP, target_gap=gap_threshold, alpha_prime_lr=0.01, init_alpha_prime=1e-5)
    state = cql.init(jax.random.PRNGKey(0), cfg, hp)
    batch = jax.tree.map(lambda x: x[:16], bandit_data())
    new, metrics = jax.jit(cql.update, static_argnums=3)(state, batch, jax.random.PRNGKey(1), cfg)
    step = float(new.log_alpha_prime - state.log_alpha_prime)
    assert step == pytest.approx(direction * 0.01, rel=1e-3)
    # alpha' started at 1e-5 but weights the critic loss at the floor 0.001
    assert float(metrics["alpha_prime"]) == pytest.approx(1e-3)


def test_vmapped_seed_equals_solo_run_latent_cql():
    # CQL over latents (unbounded Gaussian, random actions from the [-3, 3]^2 box, max-target
    # backup, BC warm-up, shaped c-step rewards) through the shared trainer: seed 1 of a 3-seed
    # vmapped run must equal seed 1 trained alone.
    from opal_jax.train.loop import TrainConfig, train, unstack

    cfg = cql.CQLConfig(obs_dim=3, action_dim=2, actor_hidden=(16,), critic_hidden=(16,), batch_size=8,
                        num_cql_actions=4, squash=False, max_target_backup=True, bc_steps=3)
    hp = cql.CQLHparams(discount=0.99 ** 10, reward_scale=1.0, reward_shift=-1.0, action_scale=3.0)
    n = 64
    rng = np.random.default_rng(0)
    data = to_device(Transitions(
        observations=rng.standard_normal((n, 3)).astype(np.float32),
        actions=(2.5 * rng.standard_normal((n, 2))).astype(np.float32),
        rewards=rng.random(n).astype(np.float32), next_observations=rng.standard_normal((n, 3)).astype(np.float32),
        dones=(rng.random(n) < 0.2).astype(np.float32), discount_sum=np.full(n, 6.5, np.float32)))
    tc = TrainConfig(num_steps=6, log_every=3, progress=False)
    init_fn, step_fn = cql.make_init_fn(cfg, hp), cql.make_step_fn(cfg)
    many = train(init_fn, step_fn, data, tc, seeds=[0, 1, 2])
    solo = train(init_fn, step_fn, data, tc, seeds=[1])
    assert int(unstack(solo.state, 0).step) == 6
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6),
                 unstack(many.state, 1), unstack(solo.state, 0))
    # different seeds really differ
    assert not np.allclose(unstack(many.state, 0).actor_params["params"]["mean"]["kernel"],
                           unstack(many.state, 1).actor_params["params"]["mean"]["kernel"])
    assert all(np.isfinite(r["critic_loss"]) for r in many.history if "critic_loss" in r)


def test_reward_shaping_is_exact_per_step():
    # c-step reward R = r0 + g r1 with per-step shaping s*r + b: s*R + b*(1 + g)
    g, hp = 0.9, cql.CQLHparams(reward_scale=10.0, reward_shift=-5.0)
    batch = Transitions(observations=None, actions=None, rewards=jnp.array([0.0 + g * 1.0]),
                        next_observations=None, dones=None, discount_sum=jnp.array([1.0 + g]))
    want = (10 * 0.0 - 5) + g * (10 * 1.0 - 5)
    assert float(cql.shaped_rewards(hp, batch)[0]) == pytest.approx(want)


def test_bad_config_raises():
    with pytest.raises(ConfigError):
        cql.CQLConfig(obs_dim=0, action_dim=1)
    with pytest.raises(ConfigError):
        cql.init(jax.random.PRNGKey(0), cql.CQLConfig(obs_dim=1, action_dim=1), cql.CQLHparams(action_scale=0.0))


def test_update_metrics_equal_critics_evaluated_by_hand():
    # The critics see the data actions and the 3n CQL proposals in one batched apply; each slice
    # must be the Q-values of its own actions: re-derive the proposals from the update's key
    # (split into pi, next, rand, cur, nxt) and evaluate the critics on each set separately.
    cfg = cql.CQLConfig(obs_dim=3, action_dim=2, actor_hidden=(16,), critic_hidden=(16,), batch_size=8,
                        num_cql_actions=3)
    rng = np.random.default_rng(1)
    B, n = 8, cfg.num_cql_actions
    batch = to_device(Transitions(
        observations=rng.standard_normal((B, 3)).astype(np.float32),
        actions=rng.uniform(-1.5, 1.5, (B, 2)).astype(np.float32), rewards=rng.random(B).astype(np.float32),
        next_observations=rng.standard_normal((B, 3)).astype(np.float32),
        dones=np.zeros(B, np.float32), discount_sum=np.ones(B, np.float32)))
    state = jax.jit(cql.init, static_argnums=1)(jax.random.PRNGKey(3), cfg, cql.CQLHparams(action_scale=2.0))
    key = jax.random.PRNGKey(4)
    _, m = jax.jit(cql.update, static_argnums=3)(state, batch, key, cfg)

    actor, critic = cql.networks(cfg)
    _, _, k_rand, k_cur, k_nxt = jax.random.split(key, 5)
    q = lambda a: critic.apply(state.critic_params, batch.observations, a)  # (nq, B)
    a_rand = jax.random.uniform(k_rand, (n, B, 2), minval=-2.0, maxval=2.0)
    cur = actor.apply(state.actor_params, batch.observations).replace(scale=2.0)  # the [-2, 2]^2 box
    nxt = actor.apply(state.actor_params, batch.next_observations).replace(scale=2.0)
    a_cur, lp_cur = jax.vmap(cur.sample_and_log_prob)(jax.random.split(k_cur, n))
    a_nxt, lp_nxt = jax.vmap(nxt.sample_and_log_prob)(jax.random.split(k_nxt, n))
    q_data = q(batch.actions)
    q_rand, q_cur, q_nxt = (jnp.stack([q(a[i]) for i in range(n)], axis=-1) for a in (a_rand, a_cur, a_nxt))
    np.testing.assert_allclose(m["q_data"], jnp.mean(q_data), rtol=1e-5)
    np.testing.assert_allclose(m["q_rand"], jnp.mean(q_rand), rtol=1e-5)
    np.testing.assert_allclose(m["q_policy"], jnp.mean(q_cur), rtol=1e-5)
    lse = jax.nn.logsumexp(jnp.concatenate(
        [q_rand + 2 * math.log(4.0), q_nxt - lp_nxt.T[None], q_cur - lp_cur.T[None]], axis=-1), axis=-1)
    np.testing.assert_allclose(m["cql_gap"], jnp.mean(lse - q_data), rtol=1e-5, atol=1e-6)
