"""Wrappers on a toy env (no physics): time-outs stay apart from terminations; auto-reset draws a
fresh start; vmapped == one by one."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from opal_jax.envs.core import (
    AutoResetWrapper,
    Env,
    EnvState,
    EpisodeWrapper,
    FlipTerminalWrapper,
    VmapWrapper,
    wrap_for_training,
)
from opal_jax.errors import ConfigError

pytestmark = pytest.mark.timeout(120)


class Counter(Env):
    """x starts at a random integer in [0, 100), +1 per step; terminates when it hits a multiple
    of `period` (so a termination time is known in advance)."""

    def __init__(self, period=7):
        self.period = period

    def reset(self, key):
        x = jax.random.randint(key, (), 0, 100).astype(jnp.float32)
        return EnvState(data=x, obs=jnp.stack([x]), reward=jnp.zeros(()), done=jnp.zeros(()),
                        metrics={"x": x}, info={"start": x})

    def step(self, state, action):
        x = state.data + 1.0
        done = (jnp.mod(x, self.period) == 0).astype(jnp.float32)
        return state.replace(data=x, obs=jnp.stack([x]), reward=action.sum(), done=done, metrics={"x": x})

    @property
    def action_size(self):
        return 1


def _rollout(env, state, n):
    step = jax.jit(env.step)
    out = []
    for _ in range(n):
        state = step(state, jnp.ones(state.obs.shape[:-1] + (1,)))
        out.append(state)
    return out


def test_episode_wrapper_truncation_vs_termination():
    env = EpisodeWrapper(Counter(period=1000), episode_length=5)
    s = env.reset(jax.random.PRNGKey(0))
    assert int(s.info["steps"]) == 0 and float(s.info["truncation"]) == 0
    states = _rollout(env, s, 5)
    assert [float(x.done) for x in states] == [0, 0, 0, 0, 1]
    assert [float(x.info["truncation"]) for x in states] == [0, 0, 0, 0, 1]
    assert [int(x.info["steps"]) for x in states] == [1, 2, 3, 4, 5]


def test_termination_at_the_limit_is_not_a_truncation():
    base = Counter(period=7)
    env = EpisodeWrapper(base, episode_length=3)
    s = env.reset(jax.random.PRNGKey(0))
    start = float(s.data)
    # start at 4 + 7k so that the third step (x = 7 (k+1)) terminates exactly at the limit
    s = s.replace(data=jnp.float32(4.0), obs=jnp.array([4.0]))
    states = _rollout(env, s, 3)
    assert [float(x.done) for x in states] == [0, 0, 1]
    assert [float(x.info["truncation"]) for x in states] == [0, 0, 0]
    assert start >= 0  # reset ran


class FlippingCounter(Counter):
    """Counter whose 'ant' is on its back from x = `flip_at` on."""

    def __init__(self, period=1000, flip_at=1e9):
        super().__init__(period)
        self.flip_at = flip_at

    def upside_down(self, obs):
        return obs[..., 0] >= self.flip_at


def test_flip_terminal_ends_the_episode_at_the_flip_with_its_reward_as_a_terminal():
    env = EpisodeWrapper(FlipTerminalWrapper(FlippingCounter(flip_at=3.0), -7.0), episode_length=10)
    s = env.reset(jax.random.PRNGKey(0)).replace(data=jnp.float32(0.0), obs=jnp.array([0.0]))
    states = _rollout(env, s, 3)  # x = 1, 2, 3: the third step flips
    assert [float(x.done) for x in states] == [0, 0, 1]
    assert [float(x.reward) for x in states] == [1.0, 1.0, -7.0]  # the flip's step: R, not its own reward
    assert [float(x.info["truncation"]) for x in states] == [0, 0, 0]  # a terminal: no bootstrap
    # a step the env ends by itself keeps its own reward, flipped or not (x = 7 ends, period 7)
    both = EpisodeWrapper(FlipTerminalWrapper(FlippingCounter(period=7, flip_at=3.0), -7.0), episode_length=10)
    s = both.reset(jax.random.PRNGKey(0)).replace(data=jnp.float32(6.0), obs=jnp.array([6.0]))
    (last,) = _rollout(both, s, 1)
    assert float(last.done) == 1 and float(last.reward) == 1.0
    # without the wrapper the flipped counter runs on to the time limit
    plain = _rollout(EpisodeWrapper(FlippingCounter(flip_at=3.0), episode_length=10),
                     s.replace(data=jnp.float32(0.0), obs=jnp.array([0.0])), 4)
    assert [float(x.done) for x in plain] == [0, 0, 0, 0]
    # batched: each env ends at its own flip
    vm = VmapWrapper(EpisodeWrapper(FlipTerminalWrapper(FlippingCounter(flip_at=3.0), -7.0), episode_length=10))
    sb = vm.reset(jax.random.split(jax.random.PRNGKey(1), 2))
    sb = sb.replace(data=jnp.array([0.0, 1.0]), obs=jnp.array([[0.0], [1.0]]))
    out = _rollout(vm, sb, 2)
    np.testing.assert_array_equal(np.asarray(out[1].done), [0.0, 1.0])
    np.testing.assert_array_equal(np.asarray(out[1].reward), [1.0, -7.0])


def test_flip_terminal_needs_an_env_that_reports_flips_and_a_finite_reward():
    with pytest.raises(ConfigError, match="upside_down"):
        FlipTerminalWrapper(Counter(), -1.0)
    with pytest.raises(ConfigError, match="finite"):
        FlipTerminalWrapper(FlippingCounter(), float("nan"))


def test_action_repeat_sums_rewards():
    env = EpisodeWrapper(Counter(period=1000), episode_length=6, action_repeat=3)
    s = env.reset(jax.random.PRNGKey(0))
    states = _rollout(env, s, 2)
    assert float(states[0].reward) == 3.0
    assert float(states[0].data) == float(s.data) + 3
    assert [float(x.done) for x in states] == [0, 1]
    assert float(states[1].info["truncation"]) == 1


def test_auto_reset_fresh_start_and_kept_flags():
    env = wrap_for_training(Counter(period=1000), episode_length=4, batch_size=3)
    s = jax.jit(env.reset)(jax.random.PRNGKey(1))
    starts0 = np.asarray(s.data).copy()
    states = _rollout(env, s, 9)
    # step 4 ends every episode by time-out: flags of the finished step, obs of the new episode
    s4 = states[3]
    np.testing.assert_array_equal(s4.done, 1)
    np.testing.assert_array_equal(s4.info["truncation"], 1)
    np.testing.assert_array_equal(s4.info["steps"], 4)
    np.testing.assert_array_equal(s4.info["final_obs"][:, 0], starts0 + 4)
    new_starts = np.asarray(s4.data)
    np.testing.assert_array_equal(s4.obs[:, 0], new_starts)
    np.testing.assert_array_equal(s4.info["start"], new_starts)
    assert not np.array_equal(new_starts, starts0)  # fresh reset, not a replay of the first state
    # the next step counts from the new start, steps restart at 1
    s5 = states[4]
    np.testing.assert_array_equal(s5.data, new_starts + 1)
    np.testing.assert_array_equal(s5.info["steps"], 1)
    np.testing.assert_array_equal(s5.done, 0)
    np.testing.assert_array_equal(states[7].info["truncation"], 1)


def test_auto_reset_after_termination_has_no_truncation():
    env = AutoResetWrapper(VmapWrapper(EpisodeWrapper(Counter(period=7), episode_length=100)))
    s = env.reset(jax.random.split(jax.random.PRNGKey(2), 4))
    x0 = np.asarray(s.data)
    to_term = (7 - np.mod(x0, 7)).astype(int)  # steps until x hits a multiple of 7
    states = _rollout(env, s, 8)
    for b in range(4):
        k = to_term[b] - 1
        assert float(states[k].done[b]) == 1 and float(states[k].info["truncation"][b]) == 0
        assert all(float(states[t].done[b]) == 0 for t in range(k))


def test_vmap_matches_single_env():
    single = EpisodeWrapper(Counter(), 10)
    batched = VmapWrapper(single)
    keys = jax.random.split(jax.random.PRNGKey(3), 5)
    sb = batched.reset(keys)
    for b in range(5):
        np.testing.assert_array_equal(sb.obs[b], single.reset(keys[b]).obs)
    with pytest.raises(ConfigError, match="batch_size"):
        batched.reset(jax.random.PRNGKey(0))
    with pytest.raises(ConfigError):
        EpisodeWrapper(Counter(), 0)
