"""PPO (Schulman et al., 2017) on vectorised functional envs, pure and vmappable.

One `update` = one rollout of `unroll_length` steps in every env (lax.scan), GAE, then
`update_epochs` passes of clipped-objective SGD over `num_minibatches` shuffled minibatches
(lax.scan). Observations are normalised by running statistics that live in the state and are
updated from each rollout before the SGD. Time-outs bootstrap: a truncated step's reward gets
`gamma * V(final_obs)` and GAE stops there like at a real termination.

The env is a batched, auto-resetting env of `opal_jax.envs.core` (e.g.
`wrap_for_training(env, episode_length, batch_size=cfg.num_envs)`); it is static (closed over),
like the config. `init` and `update` are free functions of the state; jit them once, outermost
(`make_train_step` does: a scan of updates under one jit), or vmap `init` over seeds.

brax's PPO trainer is not used: it calls `jax.device_put_replicated`, which jax >= 0.10 removed.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from opal_jax.errors import ConfigError
from opal_jax.nets.mlp import MLP


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Static PPO settings (shapes and counts)."""

    num_envs: int = 2048
    """Parallel environments (the wrapped env's batch size)."""
    unroll_length: int = 32
    """Steps per env per update."""
    num_minibatches: int = 16
    """Minibatches per epoch; num_envs * unroll_length must divide by it."""
    update_epochs: int = 4
    """SGD passes over each rollout."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """Policy and value MLP widths (separate networks)."""
    normalize_observations: bool = True
    """Running mean/std normalisation of observations."""
    max_grad_norm: float = 1.0
    """Global gradient-norm clip."""
    init_log_std: float = -0.5
    """Initial log std of the Gaussian policy (state-independent, learned)."""


@struct.dataclass
class PPOHParams:
    """Tunable numeric hyperparameters: leaves, so runs can be vmapped over them."""

    learning_rate: jax.Array = 3e-4
    gamma: jax.Array = 0.99
    gae_lambda: jax.Array = 0.95
    clip_eps: jax.Array = 0.2
    entropy_coef: jax.Array = 1e-3
    value_coef: jax.Array = 0.5
    reward_scale: jax.Array = 1.0


@struct.dataclass
class RunningStats:
    """Running mean / variance of observations (parallel Welford)."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array

    @classmethod
    def create(cls, size: int) -> RunningStats:
        return cls(jnp.zeros(size), jnp.ones(size), jnp.asarray(1e-4))

    def update(self, x: jax.Array) -> RunningStats:
        x = x.reshape(-1, x.shape[-1])
        n = x.shape[0]
        mean, var = x.mean(0), x.var(0)
        total = self.count + n
        delta = mean - self.mean
        new_mean = self.mean + delta * n / total
        m2 = self.var * self.count + var * n + delta ** 2 * self.count * n / total
        return RunningStats(new_mean, m2 / total, total)

    def normalize(self, x: jax.Array) -> jax.Array:
        return jnp.clip((x - self.mean) / jnp.sqrt(self.var + 1e-8), -10.0, 10.0)


class GaussianPolicy(nn.Module):
    """obs -> (mean, log_std) of a diagonal Gaussian; the env clips actions to its box."""

    action_size: int
    hidden_sizes: tuple[int, ...]
    init_log_std: float

    @nn.compact
    def __call__(self, obs):
        mean = MLP(self.hidden_sizes, self.action_size, activation=nn.tanh, output_scale=0.01)(obs)
        log_std = self.param("log_std", nn.initializers.constant(self.init_log_std), (self.action_size,))
        return mean, jnp.broadcast_to(log_std, mean.shape)


class ValueNet(nn.Module):
    hidden_sizes: tuple[int, ...]

    @nn.compact
    def __call__(self, obs):
        return MLP(self.hidden_sizes, 1, activation=nn.tanh)(obs)[..., 0]


@struct.dataclass
class PPOState:
    policy_params: Any
    value_params: Any
    opt_state: Any
    obs_stats: RunningStats
    env_state: Any
    episode_return: jax.Array  # (num_envs,) return of each env's current episode so far
    key: jax.Array
    step: jax.Array  # updates done
    hparams: PPOHParams


def networks(env, cfg: PPOConfig) -> tuple[GaussianPolicy, ValueNet]:
    return (GaussianPolicy(env.action_size, tuple(cfg.hidden_sizes), cfg.init_log_std),
            ValueNet(tuple(cfg.hidden_sizes)))


def _optimizer(cfg: PPOConfig):
    return optax.inject_hyperparams(
        lambda learning_rate: optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm),
                                          optax.adam(learning_rate, eps=1e-5)))


def _check(cfg: PPOConfig):
    if (cfg.num_envs * cfg.unroll_length) % cfg.num_minibatches:
        raise ConfigError(f"num_envs * unroll_length = {cfg.num_envs * cfg.unroll_length} does not divide "
                          f"into num_minibatches = {cfg.num_minibatches}")
    if min(cfg.num_envs, cfg.unroll_length, cfg.num_minibatches, cfg.update_epochs) < 1:
        raise ConfigError(f"PPOConfig sizes must be >= 1: {cfg}")


def init(key: jax.Array, env, cfg: PPOConfig, hparams: PPOHParams | None = None) -> PPOState:
    """Networks, optimizer, running stats and a first batch of env states."""
    _check(cfg)
    hparams = PPOHParams() if hparams is None else hparams
    hparams = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), hparams)
    k_pi, k_v, k_env, key = jax.random.split(key, 4)
    policy, value = networks(env, cfg)
    env_state = env.reset(k_env)
    obs_size = env_state.obs.shape[-1]
    dummy = jnp.zeros((1, obs_size))
    pi_params = policy.init(k_pi, dummy)
    v_params = value.init(k_v, dummy)
    opt_state = _optimizer(cfg)(learning_rate=hparams.learning_rate).init((pi_params, v_params))
    return PPOState(pi_params, v_params, opt_state, RunningStats.create(obs_size), env_state,
                    jnp.zeros(env_state.reward.shape), key, jnp.zeros((), jnp.int32), hparams)


def gaussian_log_prob(mean, log_std, x):
    return jnp.sum(-0.5 * ((x - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi), -1)


def gae(rewards, values, next_values, dones, gamma, lam):
    """Generalised advantage estimates over time axis 0. `dones[t]` = episode ended at step t
    (terminal or time-out: `next_values[t]` is then not used)."""
    def back(carry, x):
        r, v, nv, d = x
        delta = r + gamma * (1.0 - d) * nv - v
        carry = delta + gamma * lam * (1.0 - d) * carry
        return carry, carry

    _, adv = jax.lax.scan(back, jnp.zeros_like(values[0]), (rewards, values, next_values, dones), reverse=True)
    return adv, adv + values


def policy_fn(env, cfg: PPOConfig, deterministic: bool = False) -> Callable:
    """`pi(params, obs, key) -> action` with params = (policy_params, obs_stats): the trained
    policy as eval.py / the controller calls it."""
    policy, _ = networks(env, cfg)

    def pi(params, obs, key):
        policy_params, stats = params
        o = stats.normalize(obs) if cfg.normalize_observations else obs
        mean, log_std = policy.apply(policy_params, o)
        if deterministic:
            return jnp.clip(mean, -1.0, 1.0)
        return jnp.clip(mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape), -1.0, 1.0)

    return pi


def update(state: PPOState, env, cfg: PPOConfig) -> tuple[PPOState, dict]:
    """One rollout + PPO epochs. Pure; `env` and `cfg` are static."""
    policy, value = networks(env, cfg)
    hp = state.hparams
    key, k_roll, k_sgd = jax.random.split(state.key, 3)
    stats = state.obs_stats
    norm = stats.normalize if cfg.normalize_observations else (lambda x: x)

    def env_step(carry, k):
        env_state, ep_ret = carry
        obs = env_state.obs
        mean, log_std = policy.apply(state.policy_params, norm(obs))
        raw = mean + jnp.exp(log_std) * jax.random.normal(k, mean.shape)
        logp = gaussian_log_prob(mean, log_std, raw)
        nxt = env.step(env_state, raw)
        trunc = nxt.info.get("truncation", jnp.zeros_like(nxt.done))
        final_obs = nxt.info.get("final_obs", nxt.obs)
        ep_ret = ep_ret + nxt.reward
        finished = nxt.done > 0
        out = dict(obs=obs, action=raw, logp=logp, reward=nxt.reward, done=nxt.done, trunc=trunc,
                   final_obs=final_obs, ep_ret=jnp.where(finished, ep_ret, 0.0), finished=finished,
                   metrics=nxt.metrics)
        return (nxt, jnp.where(finished, 0.0, ep_ret)), out

    (env_state, ep_ret), roll = jax.lax.scan(env_step, (state.env_state, state.episode_return),
                                             jax.random.split(k_roll, cfg.unroll_length))
    # statistics from this rollout normalise this update's SGD (and the next rollout)
    if cfg.normalize_observations:
        stats = stats.update(roll["obs"])
    norm = stats.normalize if cfg.normalize_observations else (lambda x: x)

    v = value.apply(state.value_params, norm(roll["obs"]))
    v_final = value.apply(state.value_params, norm(roll["final_obs"]))
    v_last = value.apply(state.value_params, norm(env_state.obs))
    next_v = jnp.concatenate([v[1:], v_last[None]], 0)
    reward = roll["reward"] * hp.reward_scale + hp.gamma * roll["trunc"] * v_final
    adv, targets = gae(reward, v, next_v, roll["done"], hp.gamma, hp.gae_lambda)

    n = cfg.num_envs * cfg.unroll_length
    flat = jax.tree.map(lambda x: x.reshape((n,) + x.shape[2:]),
                        dict(obs=roll["obs"], action=roll["action"], logp=roll["logp"], adv=adv, target=targets))
    tx = _optimizer(cfg)(learning_rate=hp.learning_rate)

    def loss_fn(params, mb):
        pi_params, v_params = params
        o = norm(mb["obs"])
        mean, log_std = policy.apply(pi_params, o)
        logp = gaussian_log_prob(mean, log_std, mb["action"])
        ratio = jnp.exp(logp - mb["logp"])
        a = (mb["adv"] - mb["adv"].mean()) / (mb["adv"].std() + 1e-8)
        pg = -jnp.minimum(ratio * a, jnp.clip(ratio, 1 - hp.clip_eps, 1 + hp.clip_eps) * a).mean()
        vf = 0.5 * ((value.apply(v_params, o) - mb["target"]) ** 2).mean()
        entropy = jnp.sum(log_std + 0.5 * jnp.log(2 * jnp.pi * jnp.e), -1).mean()
        loss = pg + hp.value_coef * vf - hp.entropy_coef * entropy
        return loss, dict(policy_loss=pg, value_loss=vf, entropy=entropy,
                          approx_kl=((ratio - 1) - jnp.log(ratio)).mean(),
                          clip_frac=(jnp.abs(ratio - 1) > hp.clip_eps).mean())

    def sgd_step(carry, mb):
        params, opt_state = carry
        grads, m = jax.grad(loss_fn, has_aux=True)(params, mb)
        opt_state.hyperparams["learning_rate"] = hp.learning_rate
        upd, opt_state = tx.update(grads, opt_state, params)
        return (optax.apply_updates(params, upd), opt_state), m

    def epoch(carry, k):
        perm = jax.random.permutation(k, n)
        mbs = jax.tree.map(lambda x: x[perm].reshape((cfg.num_minibatches, -1) + x.shape[1:]), flat)
        return jax.lax.scan(sgd_step, carry, mbs)

    (params, opt_state), m = jax.lax.scan(epoch, ((state.policy_params, state.value_params), state.opt_state),
                                          jax.random.split(k_sgd, cfg.update_epochs))
    n_done = roll["finished"].sum()
    metrics = jax.tree.map(jnp.mean, m)
    metrics.update(reward=roll["reward"].mean(), episodes=n_done,
                   episode_return=jnp.where(n_done > 0, roll["ep_ret"].sum() / jnp.maximum(n_done, 1), jnp.nan))
    for k_, v_ in roll.get("metrics", {}).items():
        metrics[k_] = v_.mean()
    new = state.replace(policy_params=params[0], value_params=params[1], opt_state=opt_state, obs_stats=stats,
                        env_state=env_state, episode_return=ep_ret, key=key, step=state.step + 1)
    return new, metrics


def make_train_step(env, cfg: PPOConfig, num_updates: int) -> Callable:
    """-> jitted `train_step(state) -> (state, metrics (num_updates,))`: a scan of updates."""

    def many(state):
        return jax.lax.scan(lambda s, _: update(s, env, cfg), state, None, num_updates)

    return jax.jit(many)
