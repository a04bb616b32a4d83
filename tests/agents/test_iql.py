"""IQL: the expectile loss against its closed form, and a one-step bandit probe."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from opal_jax.agents import iql
from tests.agents.test_cql import GOOD, bandit_data


def test_expectile_loss_closed_form():
    u = jnp.array([-2.0, -0.5, 0.0, 0.5, 2.0])
    np.testing.assert_allclose(iql.expectile_loss(u, 0.9), [0.1 * 4, 0.1 * 0.25, 0.0, 0.9 * 0.25, 0.9 * 4], rtol=1e-6)
    # tau = 0.5 is half the squared error
    np.testing.assert_allclose(iql.expectile_loss(u, 0.5), 0.5 * u ** 2, rtol=1e-6)


@pytest.mark.parametrize("tau", [0.5, 0.7, 0.9])
def test_expectile_minimiser_of_two_point_distribution_is_tau(tau):
    # Q in {0, 1} with equal mass: d/dv [tau (1-v)^2 + (1-tau) v^2] = 0  ->  v* = tau
    v = jnp.linspace(0.0, 1.0, 10001)
    loss = 0.5 * (iql.expectile_loss(1.0 - v, tau) + iql.expectile_loss(0.0 - v, tau))
    assert float(v[jnp.argmin(loss)]) == pytest.approx(tau, abs=2e-4)


CFG = iql.IQLConfig(obs_dim=1, action_dim=1, actor_hidden=(32, 32), critic_hidden=(32, 32), batch_size=128)
HP = iql.IQLHparams(actor_lr=1e-3, critic_lr=1e-3, value_lr=1e-3, reward_shift=0.0)


@functools.partial(jax.jit, static_argnums=(1,))
def _train(data, steps):
    step_fn = iql.make_step_fn(CFG)
    state = iql.init(jax.random.PRNGKey(0), CFG, HP)
    state, _ = jax.lax.scan(lambda s, i: step_fn(s, data, jax.random.PRNGKey(i)), state, jnp.arange(steps))
    return state


def test_bandit_value_is_the_expectile_and_policy_picks_best_action():
    state = _train(bandit_data(), 1500)
    _, critic, value = iql.networks(CFG)
    s = jnp.zeros((1, 1))
    # Q fits the two rewards; V is the 0.9-expectile of Q under the behaviour (half 0, half 1)
    q_good = float(jnp.min(critic.apply(state.critic_params, s, jnp.full((1, 1), GOOD))))
    q_bad = float(jnp.min(critic.apply(state.critic_params, s, jnp.full((1, 1), -GOOD))))
    assert q_good == pytest.approx(1.0, abs=0.1) and q_bad == pytest.approx(0.0, abs=0.1)
    assert float(value.apply(state.value_params, s)[0]) == pytest.approx(0.9, abs=0.08)
    act = iql.policy_fn(CFG)(state, s, jax.random.PRNGKey(0))
    assert abs(float(act[0, 0]) - GOOD) < 0.1
