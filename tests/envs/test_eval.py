"""Evaluation protocol (start, goal, threshold, horizon per maze) and `evaluate`'s bookkeeping
on a scripted trajectory."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from opal_jax.envs import maps
from opal_jax.envs.core import EnvState
from opal_jax.envs.eval import evaluate, make_evaluator
from opal_jax.envs.registry import make_env, parse_name
from opal_jax.errors import ConfigError

pytestmark = pytest.mark.timeout(400)


class Slide:
    """A kinematic point on a line y = 0: xy += (0.1 a, 0), goal at (1, 0), success radius as
    D4RL. Starts at x = 0, so a constant action 1 succeeds at step k = ceil((1 - 0.5) / 0.1) = 5
    (x = 0.5 is within 0.5 of the goal)."""

    horizon = 20

    def reset(self, key):
        del key
        xy = jnp.zeros(2)
        return EnvState(data=xy, obs=xy, reward=jnp.zeros(()), done=jnp.zeros(()),
                        metrics={"success": jnp.zeros(()), "distance": jnp.ones(())},
                        info={"goal": jnp.array([1.0, 0.0])})

    def step(self, state, action):
        xy = state.data + jnp.array([0.1 * action[0], 0.0])
        dist = jnp.linalg.norm(xy - state.info["goal"])
        success = (dist <= maps.SUCCESS_RADIUS + 1e-6).astype(jnp.float32)
        return state.replace(data=xy, obs=xy, reward=success, done=success,
                             metrics={"success": success, "distance": dist})

    def get_xy(self, data):
        return data


def test_scripted_success_and_freezing():
    env = Slide()
    # policy: push forward at rate given by params; the second half of episodes stands still
    run = jax.jit(make_evaluator(env, lambda p, obs, key: jnp.array([p]), 4, num_trajectories=2))
    out = run(1.0, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(out["success"], 1)
    np.testing.assert_array_equal(out["steps"], 5)
    np.testing.assert_array_equal(out["return"], 1)
    xy = np.asarray(out["xy"])
    assert xy.shape == (2, 21, 2)
    np.testing.assert_allclose(xy[0, :6, 0], np.arange(6) * 0.1, atol=1e-6)
    np.testing.assert_allclose(xy[0, 6:, 0], 0.5, atol=1e-6)  # frozen after success
    out = run(0.0, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(out["success"], 0)
    np.testing.assert_array_equal(out["steps"], 20)
    np.testing.assert_allclose(out["final_distance"], 1.0)


class TippingSlide(Slide):
    """Slide with an `upside_down` test, like the ant's: 'on its back' where x < 0."""

    def upside_down(self, obs):
        return obs[..., 0] < 0


def test_flipped_is_reported_for_envs_that_can_turn_over():
    assert "flipped" not in jax.jit(make_evaluator(Slide(), lambda p, o, k: jnp.array([p]), 2))(1.0, jax.random.PRNGKey(0))
    run = jax.jit(make_evaluator(TippingSlide(), lambda p, obs, key: jnp.array([p]), 3))
    np.testing.assert_array_equal(run(1.0, jax.random.PRNGKey(0))["flipped"], 0)  # succeeds at x = 0.5
    out = run(-1.0, jax.random.PRNGKey(0))  # slides back to x = -2: every episode ends 'flipped'
    np.testing.assert_array_equal(out["flipped"], 1)
    np.testing.assert_array_equal(out["success"], 0)


def test_stateful_policy_carry():
    """A carry-driven policy (like the hierarchical one): wait 3 steps, then push."""
    env = Slide()

    def policy(params, obs, t, key):
        return jnp.array([jnp.where(t >= 3, 1.0, 0.0)]), t + 1

    r = evaluate(env, policy, None, jax.random.PRNGKey(0), num_episodes=3, init_carry=jnp.int32(0))
    assert r["success_rate"] == 1.0 and r["mean_steps_to_success"] == 8
    r = evaluate(env, policy, None, jax.random.PRNGKey(0), num_episodes=3, init_carry=lambda s: jnp.int32(10))
    assert r["mean_steps_to_success"] == 5


def test_hierarchical_policy_plugs_in():
    from opal_jax.envs.hierarchical import HierarchicalParams, hierarchical_policy

    # task policy: z = params; decoder: action = z. One z held for c = 4 steps.
    hp = hierarchical_policy(lambda p, obs, k: jnp.array([p]), lambda p, obs, z, k: z, c=4)
    r = evaluate(Slide(), hp, HierarchicalParams(task=1.0, primitive=None), jax.random.PRNGKey(0),
                 num_episodes=2, init_carry=hp.init(1))
    assert r["success_rate"] == 1.0 and r["mean_steps_to_success"] == 5


@pytest.mark.parametrize("name,horizon", [("pointmaze-umaze", 700), ("pointmaze-medium", 1000),
                                          ("pointmaze-large", 1000)])
def test_protocol_start_goal_threshold_horizon(name, horizon):
    env = make_env(name)
    assert env.horizon == horizon and env.terminate_on_success and env.reward_type == "sparse"
    maze = env.maze
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 64))
    xy = np.asarray(jax.vmap(env.get_xy)(states.data))
    np.testing.assert_array_less(np.abs(xy - maze.reset_xy), 0.1 + 1e-6)  # at the r cell
    goal = np.asarray(states.info["goal"])
    noise = goal - maze.eval_goal_xy
    assert np.all(noise >= 0) and np.all(noise < 1.0) and noise.std(0).min() > 0.1  # U[0, 1)^2
    assert np.all(maze.xy_to_cell(goal) == maze.eval_goal_cell)
    np.testing.assert_array_equal(states.done, 0)


def test_success_detection_on_a_real_rollout():
    """Ball started 1.5 east of the umaze goal, pushed west: done and reward 1 exactly at the
    first step within 0.5 of the goal (recomputed from the ball's xy), not before."""
    env = make_env("pointmaze-umaze")
    goal = jnp.asarray(env.maze.eval_goal_xy) + jnp.array([0.5, 0.5])
    s0 = jax.jit(env.reset_to)(jax.random.PRNGKey(0), goal + jnp.array([1.5, 0.0]), goal)

    def f(s, _):
        s = env.step(s, jnp.array([-0.5, 0.0]))
        return s, (env.get_xy(s.data), s.reward, s.done)

    _, (xy, reward, done) = jax.jit(lambda s: jax.lax.scan(f, s, None, 30))(s0)
    dist = np.linalg.norm(np.asarray(xy) - np.asarray(goal), axis=1)
    k = int(np.argmax(dist <= 0.5))
    assert dist[k] <= 0.5 and k > 0 and np.all(dist[:k] > 0.5)
    np.testing.assert_array_equal(np.asarray(done)[:k], 0)
    assert float(done[k]) == 1 and float(reward[k]) == 1
    np.testing.assert_array_equal(np.asarray(reward)[:k], 0)
    dense = make_env("pointmaze-umaze", reward_type="dense")
    s = jax.jit(lambda: dense.step(dense.reset_to(jax.random.PRNGKey(0), goal + 3.0, goal), jnp.zeros(2)))()
    np.testing.assert_allclose(float(s.reward), -np.linalg.norm(np.asarray(dense.get_xy(s.data) - goal)), rtol=1e-5)


def test_names():
    assert parse_name("antmaze-medium-diverse").env_name == "antmaze-medium"
    assert parse_name("pointmaze-large").horizon == 1000
    for bad in ("antmaze-huge", "pointmaze-umaze-play-x", "maze-umaze"):
        with pytest.raises(ConfigError, match="unknown environment"):
            parse_name(bad)
    with pytest.raises(ConfigError):
        make_env("pointmaze-umaze", reward_type="shaped")
