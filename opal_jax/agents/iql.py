"""Implicit Q-learning (Kostrikov et al. 2021) as pure functions: today's reference baseline on
antmaze (paper-era baselines are BC and CQL; IQL is what CQL+OPAL should be compared with now).

  V:      expectile regression  L_tau(Q'(s, a) - V(s)),  L_tau(u) = |tau - 1(u < 0)| u^2
  Q:      (r + (1 - d) gamma V(s') - Q_i(s, a))^2 for each of the twin Q
  policy: advantage-weighted regression  -exp(beta (Q'(s, a) - V(s))) log pi(a | s), weights
          clipped at `max_weight`
Updates run in the reference order: V from the target Q, the policy from that V, Q from V(s').
Antmaze defaults (the IQL paper): tau = 0.9, beta = 10, reward r - 1, 2 x 256 networks,
lr 3e-4, cosine decay of the policy lr over the run.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import optax
from flax import struct

from opal_jax.agents.common import init_fn_with_hparams, transition_step_fn
from opal_jax.data.relabel import Transitions
from opal_jax.errors import ConfigError
from opal_jax.nets.actors import GaussianActor
from opal_jax.nets.critics import QEnsemble, VNetwork, ensemble_min


@dataclasses.dataclass(frozen=True)
class IQLConfig:
    obs_dim: int
    action_dim: int
    actor_hidden: Sequence[int] = (256, 256)
    critic_hidden: Sequence[int] = (256, 256)
    batch_size: int = 256
    actor_decay_steps: int = 0
    """Cosine-decay the policy lr to 0 over this many updates (IQL: the whole run); 0 = constant."""

    def __post_init__(self):
        if self.obs_dim < 1 or self.action_dim < 1 or self.batch_size < 1:
            raise ConfigError(f"IQLConfig needs positive obs_dim, action_dim, batch_size: {self}")


@struct.dataclass
class IQLHparams:
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    value_lr: float = 3e-4
    discount: float = 0.99
    polyak: float = 0.005
    expectile: float = 0.9
    beta: float = 10.0
    """Inverse temperature of the advantage weights."""
    max_weight: float = 100.0
    reward_scale: float = 1.0
    reward_shift: float = -1.0


@struct.dataclass
class IQLState:
    actor_params: dict
    critic_params: dict
    target_critic_params: dict
    value_params: dict
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    value_opt: optax.OptState
    hparams: IQLHparams
    step: jnp.ndarray


def networks(cfg: IQLConfig):
    # IQL's policy: Gaussian with a tanh-bounded mean and a state-independent log-std.
    actor = GaussianActor(cfg.action_dim, tuple(cfg.actor_hidden), squash=False, tanh_mean=True,
                          state_dependent_std=False)
    return actor, QEnsemble(tuple(cfg.critic_hidden), 2), VNetwork(tuple(cfg.critic_hidden))


def expectile_loss(diff: jnp.ndarray, expectile) -> jnp.ndarray:
    """|tau - 1(u < 0)| u^2, elementwise (u = Q - V)."""
    weight = jnp.where(diff < 0, 1.0 - expectile, expectile)
    return weight * jnp.square(diff)


def _adam():
    return optax.inject_hyperparams(optax.adam)(learning_rate=0.0)


def _with_lr(opt_state, lr):
    return opt_state._replace(hyperparams={**opt_state.hyperparams, "learning_rate": jnp.asarray(lr, jnp.float32)})


def init(key: jax.Array, cfg: IQLConfig, hparams: IQLHparams | None = None) -> IQLState:
    hp = IQLHparams() if hparams is None else hparams
    actor, critic, value = networks(cfg)
    k_a, k_q, k_v = jax.random.split(key, 3)
    obs, act = jnp.zeros((1, cfg.obs_dim)), jnp.zeros((1, cfg.action_dim))
    ap, qp, vp = actor.init(k_a, obs), critic.init(k_q, obs, act), value.init(k_v, obs)
    opt = _adam()
    return IQLState(ap, qp, jax.tree.map(jnp.copy, qp), vp,
                    _with_lr(opt.init(ap), hp.actor_lr), _with_lr(opt.init(qp), hp.critic_lr),
                    _with_lr(opt.init(vp), hp.value_lr), hp, jnp.zeros((), jnp.int32))


def _actor_lr(cfg: IQLConfig, hp: IQLHparams, step):
    if not cfg.actor_decay_steps:
        return hp.actor_lr
    frac = jnp.clip(step / cfg.actor_decay_steps, 0.0, 1.0)
    return hp.actor_lr * 0.5 * (1.0 + jnp.cos(jnp.pi * frac))


def update(state: IQLState, batch: Transitions, cfg: IQLConfig) -> tuple[IQLState, dict]:
    actor, critic, value = networks(cfg)
    hp = state.hparams
    obs, act, next_obs = batch.observations, batch.actions, batch.next_observations
    opt = _adam()

    def step_opt(params, grads, opt_state, lr):
        updates, opt_state = opt.update(grads, _with_lr(opt_state, lr), params)
        return optax.apply_updates(params, updates), opt_state

    q_target = ensemble_min(critic.apply(state.target_critic_params, obs, act))

    def value_loss_fn(vp):
        v = value.apply(vp, obs)
        return jnp.mean(expectile_loss(q_target - v, hp.expectile)), v

    (v_loss, v), v_grads = jax.value_and_grad(value_loss_fn, has_aux=True)(state.value_params)
    value_params, value_opt = step_opt(state.value_params, v_grads, state.value_opt, hp.value_lr)

    v_new = value.apply(value_params, obs)
    weights = jnp.minimum(jnp.exp(hp.beta * (q_target - v_new)), hp.max_weight)
    weights = jax.lax.stop_gradient(weights)

    def actor_loss_fn(ap):
        return -jnp.mean(weights * actor.apply(ap, obs).log_prob(act))

    a_loss, a_grads = jax.value_and_grad(actor_loss_fn)(state.actor_params)
    actor_params, actor_opt = step_opt(state.actor_params, a_grads, state.actor_opt,
                                       _actor_lr(cfg, hp, state.step))

    rewards = hp.reward_scale * batch.rewards + hp.reward_shift * batch.discount_sum
    y = rewards + (1.0 - batch.dones) * hp.discount * value.apply(value_params, next_obs)
    y = jax.lax.stop_gradient(y)

    def critic_loss_fn(qp):
        q = critic.apply(qp, obs, act)
        return jnp.sum(jnp.mean(jnp.square(q - y), axis=-1)), q

    (q_loss, q), q_grads = jax.value_and_grad(critic_loss_fn, has_aux=True)(state.critic_params)
    critic_params, critic_opt = step_opt(state.critic_params, q_grads, state.critic_opt, hp.critic_lr)
    target = optax.incremental_update(critic_params, state.target_critic_params, hp.polyak)

    new = state.replace(actor_params=actor_params, critic_params=critic_params, target_critic_params=target,
                        value_params=value_params, actor_opt=actor_opt, critic_opt=critic_opt,
                        value_opt=value_opt, step=state.step + 1)
    metrics = {"value_loss": v_loss, "critic_loss": q_loss, "actor_loss": a_loss, "v": jnp.mean(v),
               "q": jnp.mean(q), "adv_weight": jnp.mean(weights)}
    return new, metrics


def make_step_fn(cfg: IQLConfig) -> Callable:
    """`step_fn(state, data, key)` for `train/loop.train`: one update on a sampled batch."""
    return transition_step_fn(update, cfg, update_takes_key=False)


def make_init_fn(cfg: IQLConfig, hparams: IQLHparams | None = None) -> Callable:
    """`init_fn(key)` (or `init_fn(key, hparams)` for hyperparameter sweeps)."""
    return init_fn_with_hparams(init, cfg, hparams)


def policy_fn(cfg: IQLConfig, deterministic: bool = True) -> Callable:
    actor, _, _ = networks(cfg)

    def act(state, obs, key):
        dist = actor.apply(state.actor_params, obs)
        a = dist.mode() if deterministic else dist.sample(key)
        return jnp.clip(a, -1.0, 1.0)

    return act
