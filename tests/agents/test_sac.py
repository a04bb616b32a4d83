"""SAC: the KL penalty, the replay buffer, and probes with a known optimal policy."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from opal_jax.agents import sac
from opal_jax.errors import ConfigError
from opal_jax.nets.actors import PolicyDist

# --------------------------------------------------------------------------- KL penalty


def test_kl_penalty_equals_analytic_gaussian_kl():
    rng = np.random.default_rng(0)
    mq, mp = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    lq, lp = rng.normal(size=(5, 3)) * 0.5, rng.normal(size=(5, 3)) * 0.5
    sq, sp = np.exp(lq), np.exp(lp)
    expected = np.sum(np.log(sp / sq) + (sq**2 + (mq - mp) ** 2) / (2 * sp**2) - 0.5, axis=-1)

    dist = PolicyDist(jnp.asarray(mq, jnp.float32), jnp.asarray(lq, jnp.float32), squash=False)
    prior_fn = lambda obs: (jnp.asarray(mp, jnp.float32), jnp.asarray(lp, jnp.float32))
    reward = jnp.arange(5.0)
    r, kl = sac.penalised_reward(reward, dist, prior_fn, jnp.zeros((5, 2)), jnp.asarray(0.3))
    np.testing.assert_allclose(kl, expected, rtol=1e-5)
    np.testing.assert_allclose(r, np.arange(5.0) - 0.3 * expected, rtol=1e-5)

    # and the analytic value is the Monte-Carlo mean of log q - log p under q
    x = mq[0] + sq[0] * rng.normal(size=(200_000, 3))
    logq = -0.5 * (((x - mq[0]) / sq[0]) ** 2).sum(-1) - np.log(sq[0]).sum()
    logp = -0.5 * (((x - mp[0]) / sp[0]) ** 2).sum(-1) - np.log(sp[0]).sum()
    assert abs((logq - logp).mean() - expected[0]) < 0.05 * max(1.0, expected[0])


def test_kl_penalty_of_a_scaled_actor_is_the_kl_of_its_actions_also_under_jit_and_vmap():
    """a = scale * u, u ~ N(m, s): the KL is that of N(scale m, scale s); a traced scale is fine."""
    m, ls = jnp.array([[0.3, -1.0]]), jnp.array([[-0.2, 0.4]])
    pm, pls = jnp.array([[1.0, 0.5]]), jnp.array([[0.1, -0.3]])
    scales = jnp.array([1.0, 2.5])
    got = jax.jit(jax.vmap(lambda sc: sac.kl_to_prior(PolicyDist(m, ls, squash=False, scale=sc), pm, pls)))(scales)
    for sc, kl in zip(np.asarray(scales), np.asarray(got), strict=True):
        q = PolicyDist(sc * m, ls + np.log(sc), squash=False)  # the same actions, scale 1
        np.testing.assert_allclose(kl, sac.kl_to_prior(q, pm, pls), rtol=1e-6)
    assert float(got[1, 0]) != pytest.approx(float(got[0, 0]))  # and the scale matters


def test_kl_penalty_needs_gaussian_actor():
    dist = PolicyDist(jnp.zeros((1, 2)), jnp.zeros((1, 2)), squash=True)
    with pytest.raises(ConfigError):
        sac.penalised_reward(jnp.zeros(1), dist, lambda o: (jnp.zeros((1, 2)), jnp.zeros((1, 2))),
                             jnp.zeros((1, 2)), 1.0)


def _prior_fn(obs):  # module level: both reward scales share one compiled update
    return obs, 0.1 * obs


@pytest.mark.parametrize("reward_scale", [1.0, 3.0])
def test_kl_weight_enters_the_critic_target(reward_scale):
    """With a prior, Q regresses on scale*r - w*KL; check against the target computed by hand."""
    cfg = sac.SACConfig(obs_dim=2, action_dim=2, actor_hidden=(8,), critic_hidden=(8,), squash=False,
                        batch_size=4)
    hp = sac.SACHParams(kl_weight=2.0, critic_lr=0.0, actor_lr=0.0, alpha_lr=0.0, tau=0.0, reward_scale=reward_scale)
    st = jax.jit(sac.init, static_argnums=1)(jax.random.PRNGKey(0), cfg, hp)
    prior_fn = _prior_fn
    batch = sac.Transition(obs=jnp.ones((4, 2)), action=jnp.zeros((4, 2)), reward=jnp.ones(4),
                           discount=jnp.zeros(4), terminal=jnp.ones(4), next_obs=jnp.ones((4, 2)))
    # jitted, as training runs it (op by op, the update compiles hundreds of small programs)
    _, m = jax.jit(sac.update, static_argnums=(3, 4))(st, batch, jax.random.PRNGKey(1), cfg, prior_fn)
    dist = sac.policy_dist(cfg, st.actor_params, batch.obs)
    kl = sac.kl_to_prior(dist, *prior_fn(batch.obs))
    q = cfg.critic().apply(st.critic_params, batch.obs, batch.action)
    expected = 0.5 * np.mean(np.sum((np.asarray(q) - (reward_scale * 1.0 - 2.0 * np.asarray(kl))) ** 2, axis=0))
    np.testing.assert_allclose(m["critic_loss"], expected, rtol=1e-5)
    np.testing.assert_allclose(m["kl_prior_data"], np.mean(kl), rtol=1e-5)


# ------------------------------------------------------------------------- replay buffer


def test_buffer_ring_add_and_sample_filled_rows_only():
    buf = sac.buffer_init({"x": jnp.zeros(()), "v": jnp.zeros(2)}, capacity=5)
    buf = sac.buffer_add(buf, {"x": jnp.array([1.0, 2.0, 3.0]), "v": jnp.ones((3, 2))})
    assert int(buf.size) == 3 and int(buf.position) == 3
    s = sac.buffer_sample(buf, jax.random.PRNGKey(0), 500)
    assert set(np.asarray(s["x"]).tolist()) == {1.0, 2.0, 3.0}
    buf = sac.buffer_add(buf, {"x": jnp.array([4.0, 5.0, 6.0, 7.0]), "v": jnp.ones((4, 2))})
    assert int(buf.size) == 5 and int(buf.position) == 2
    np.testing.assert_array_equal(buf.data["x"], [6.0, 7.0, 3.0, 4.0, 5.0])  # oldest overwritten
    with pytest.raises(ConfigError):
        sac.buffer_add(buf, {"x": jnp.zeros(6), "v": jnp.zeros((6, 2))})


# -------------------------------------------------------------------------------- probes


@struct.dataclass
class S:
    data: jax.Array
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict


class Bandit:
    """One-step contextual bandit: obs = target in [-0.8, 0.8], reward -(a - target)^2, then ends."""

    action_size = 1
    observation_size = 1

    def reset(self, key):
        t = jax.random.uniform(key, (1,), minval=-0.8, maxval=0.8)
        return S(t, t, jnp.zeros(()), jnp.zeros(()), {}, {})

    def step(self, s, a):
        return s.replace(reward=-jnp.sum((a - s.data) ** 2), done=jnp.ones(()))


class PointToOrigin:
    """x in [-1, 1]; x += 0.2 a; reward -|x|; 8-step time limit (truncation, not terminal)."""

    action_size = 1
    observation_size = 1

    def reset(self, key):
        x = jax.random.uniform(key, (1,), minval=-1.0, maxval=1.0)
        return S(x, x, jnp.zeros(()), jnp.zeros(()), {}, {"t": jnp.zeros(()), "truncation": jnp.zeros(())})

    def step(self, s, a):
        x = jnp.clip(s.data + 0.2 * a, -1.5, 1.5)
        t = s.info["t"] + 1
        done = (t >= 8).astype(jnp.float32)
        return s.replace(data=x, obs=x, reward=-jnp.abs(x[0]), done=done,
                         info={"t": t, "truncation": done})


class Lottery:
    """Each episode is a win (2 %: success at its first step) or runs to a 10-step time-out
    (success 0), whatever the action. Per episode the success rate is 2 %. The time-outs of
    envs started together stay in step (as antmaze's do when success is rare), so most steps
    finish only wins: an average over steps would read near 100 %. info['steps'] counts the
    episode's steps, as EpisodeWrapper's does."""

    action_size = 1
    observation_size = 1

    def reset(self, key):
        win = (jax.random.uniform(key) < 0.02).astype(jnp.float32)
        return S(win, jnp.zeros(1), jnp.zeros(()), jnp.zeros(()), {"success": jnp.zeros(())},
                 {"steps": jnp.zeros((), jnp.int32), "truncation": jnp.zeros(())})

    def step(self, s, a):
        t = s.info["steps"] + 1
        done = jnp.maximum(s.data, (t >= 10).astype(jnp.float32))
        return s.replace(reward=s.data, done=done, metrics={"success": s.data},
                         info={"steps": t, "truncation": done * (1.0 - s.data)})


def run_online(env, steps, cfg, online, hp=None, seed=0):
    init_fn, step_fn = sac.make_online_fns(env, cfg, online, hparams=hp)

    @jax.jit
    def go(key):
        state = init_fn(key)
        state, m = jax.lax.scan(lambda s, k: step_fn(s, None, k), state, jax.random.split(key, steps))
        return state, m

    return go(jax.random.PRNGKey(seed))


SMALL = dict(actor_hidden=(32, 32), critic_hidden=(32, 32), batch_size=64)


def test_sac_solves_contextual_bandit():
    cfg = sac.SACConfig(obs_dim=1, action_dim=1, **SMALL)
    online = sac.OnlineConfig(num_envs=4, buffer_size=5000, learning_starts=200, updates_per_step=1)
    hp = sac.SACHParams(actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3, init_alpha=0.1)
    state, m = run_online(Bandit(), 1000, cfg, online, hp)
    targets = jnp.linspace(-0.8, 0.8, 17)[:, None]
    a = sac.act(cfg, state.sac.actor_params, targets, None, deterministic=True)
    err = np.abs(np.asarray(a - targets))
    assert err.max() < 0.15, err.ravel()
    assert float(state.transitions) == 1000 * 4
    assert float(m["return"][-1]) > -0.05  # random actions score about -0.55


def test_sac_solves_point_to_origin_with_bootstrapping():
    cfg = sac.SACConfig(obs_dim=1, action_dim=1, **SMALL)
    online = sac.OnlineConfig(num_envs=8, buffer_size=20_000, learning_starts=400, gamma=0.9)
    hp = sac.SACHParams(actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3, init_alpha=0.1)
    state, m = run_online(PointToOrigin(), 600, cfg, online, hp, seed=1)
    xs = jnp.array([[-0.9], [-0.6], [-0.4], [0.4], [0.6], [0.9]])
    a = np.asarray(sac.act(cfg, state.sac.actor_params, xs, None, deterministic=True)).ravel()
    assert np.all(a * np.asarray(xs).ravel() < 0), a  # moves toward the origin
    assert np.all(np.abs(a[[0, 5]]) > 0.7), a  # far out, it moves (nearly) at full speed
    # episode return (numpy, 1e5 episodes): random play -4.2, going straight home -0.6; the
    # moving average here still includes the actor's exploration noise
    assert float(m["return"][-1]) > -2.0, float(m["return"][-1])
    assert float(state.episodes) > 0


def test_training_success_is_a_per_episode_rate():
    cfg = sac.SACConfig(obs_dim=1, action_dim=1, actor_hidden=(4,), critic_hidden=(4,), batch_size=8)
    online = sac.OnlineConfig(num_envs=256, buffer_size=256, learning_starts=10**9, updates_per_step=1)
    _, m = run_online(Lottery(), 405, cfg, online)  # 405: between two synchronised time-outs
    # ~2 500 episodes in the ~100 steps the statistic covers: the rate's std is ~0.003
    assert abs(float(m["success"][-1]) - 0.02) < 0.012, float(m["success"][-1])
    assert abs(float(m["return"][-1]) - 0.02) < 0.012  # reward 1 only on a win
    # the plain counts: every episode once, whatever the window; a win ends at its first step
    wins, finished = float(np.sum(m["successes"])), float(np.sum(m["finished"]))
    assert finished > 10_000 and abs(wins / finished - 0.02) < 0.004, (wins, finished)
    assert float(np.sum(m["success_steps"])) == wins
    timeouts_at = np.flatnonzero(np.asarray(m["finished"]) > 100)  # the synchronised waves
    assert timeouts_at[0] == 9 and np.all(np.diff(timeouts_at) % 10 == 0), timeouts_at[:5]
