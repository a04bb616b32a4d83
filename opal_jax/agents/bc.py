"""Behaviour cloning as pure functions: the flat BC baseline and latent-conditioned BC.

* `init` / `update` / `make_step_fn`: max-likelihood pi(a | s) on `Transitions` (a Gaussian or
  tanh-Gaussian `GaussianActor`). With `action = z` (the `D_hi` latents) the same learner fits a
  task policy pi(z | s) by BC (BC+OPAL).
* `init_net` / `net_update` / `make_net_step_fn`: the same loss for any `net(obs) -> distribution`
  (imitation's task policy over z and BC baselines, SAC+BC's actor) on `(x, y)` arrays.
* `init_latent` / `latent_update` / `make_latent_step_fn`: fine-tune OPAL's primitive policy
  pi_theta(a | s, z) on `D_lo` with the paper's loss  -sum_t mask_t log pi_theta(a_t | s_t, z)
  (eq. 3), starting from the pretrained decoder parameters. Only the decoder is trained.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from opal_jax.agents.common import init_fn_with_hparams, transition_step_fn
from opal_jax.data.relabel import LatentWindows, Transitions, sample_latent_windows
from opal_jax.errors import ConfigError
from opal_jax.nets.actors import GaussianActor


@dataclasses.dataclass(frozen=True)
class BCConfig:
    obs_dim: int
    action_dim: int
    hidden: Sequence[int] = (256, 256)
    """Policy MLP."""
    squash: bool = True
    """tanh-Gaussian in [-action_scale, action_scale]; False: unbounded Gaussian (latent BC)."""
    action_scale: float = 1.0
    batch_size: int = 256

    def __post_init__(self):
        if self.obs_dim < 1 or self.action_dim < 1 or self.batch_size < 1:
            raise ConfigError(f"BCConfig needs positive obs_dim, action_dim, batch_size: {self}")


@struct.dataclass
class BCHparams:
    lr: float = 3e-4


@struct.dataclass
class BCState:
    params: Any
    opt_state: optax.OptState
    hparams: Any
    step: jnp.ndarray


def policy_net(cfg: BCConfig) -> GaussianActor:
    return GaussianActor(cfg.action_dim, tuple(cfg.hidden), squash=cfg.squash, action_scale=float(cfg.action_scale))


def _adam():
    return optax.inject_hyperparams(optax.adam)(learning_rate=0.0)


def _with_lr(opt_state, lr):
    return opt_state._replace(hyperparams={**opt_state.hyperparams, "learning_rate": jnp.asarray(lr, jnp.float32)})


def init_params(params: Any, lr: float = 3e-4) -> BCState:
    """BC state that starts from `params` with a fresh Adam (e.g. after pre-training elsewhere)."""
    return BCState(params, _with_lr(_adam().init(params), lr), BCHparams(lr=lr), jnp.zeros((), jnp.int32))


def init(key: jax.Array, cfg: BCConfig, hparams: BCHparams | None = None) -> BCState:
    hparams = BCHparams() if hparams is None else hparams
    params = policy_net(cfg).init(key, jnp.zeros((1, cfg.obs_dim)))
    return BCState(params, _with_lr(_adam().init(params), hparams.lr), hparams, jnp.zeros((), jnp.int32))


def init_net(key: jax.Array, net: Any, in_dim: int, lr: float = 3e-4) -> BCState:
    """BC state of any flax module `net(obs) -> distribution` with inputs of size `in_dim`."""
    return init_params(net.init(key, jnp.zeros((1, in_dim))), lr)


def _apply(state, grads, loss_metrics):
    opt_state = _with_lr(state.opt_state, state.hparams.lr)
    updates, opt_state = _adam().update(grads, opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    return state.replace(params=params, opt_state=opt_state, step=state.step + 1), loss_metrics


def net_update(state: BCState, net: Any, x: jnp.ndarray, y: jnp.ndarray) -> tuple[BCState, dict]:
    """One Adam step on -mean log net(x).prob(y); metrics: nll and the mode's squared error."""

    def loss_fn(params):
        dist = net.apply(params, x)
        nll = -jnp.mean(dist.log_prob(y))
        mse = jnp.mean(jnp.square(dist.mode() - y))
        return nll, {"nll": nll, "mse": mse}

    (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    return _apply(state, grads, metrics)


def update(state: BCState, batch: Transitions, cfg: BCConfig) -> tuple[BCState, dict]:
    return net_update(state, policy_net(cfg), batch.observations, batch.actions)


def make_net_step_fn(net: Any, batch_size: int, x_noise: Any = None) -> Callable:
    """`step_fn(state, (x, y), key)` for `train/loop.train`: `net_update` on a uniform batch.
    `x_noise` (None, a scalar or one scale per input dim): Gaussian noise of that std is added
    to the sampled inputs (input-noise augmentation against compounding errors)."""

    def step_fn(state, data, key):
        x, y = data
        idx = jax.random.randint(key, (batch_size,), 0, x.shape[0])
        xb = x[idx]
        if x_noise is not None:
            noise = jax.random.normal(jax.random.fold_in(key, 1), xb.shape, xb.dtype)
            xb = xb + jnp.asarray(x_noise, xb.dtype) * noise
        return net_update(state, net, xb, y[idx])

    return step_fn


def make_step_fn(cfg: BCConfig) -> Callable:
    """`step_fn(state, data, key)` for `train/loop.train`: one update on a sampled batch."""
    return transition_step_fn(update, cfg, update_takes_key=False)


def make_init_fn(cfg: BCConfig, hparams: BCHparams | None = None) -> Callable:
    """`init_fn(key)` (or `init_fn(key, hparams)` for hyperparameter sweeps)."""
    return init_fn_with_hparams(init, cfg, hparams)


def policy_fn(cfg: BCConfig, deterministic: bool = True) -> Callable:
    """`act(state, obs, key)`: the policy's mode (or a sample)."""
    net = policy_net(cfg)

    def act(state, obs, key):
        dist = net.apply(state.params, obs)
        return dist.mode() if deterministic else dist.sample(key)

    return act


# ----------------------------------------------------------------------------- latent BC (D_lo)

def init_latent(decoder_params: Any, lr: float = 3e-4) -> BCState:
    """Start from the pretrained primitive policy's parameters (the paper's primitive lr 3e-4)."""
    return init_params(decoder_params, lr)


def latent_update(state: BCState, batch, log_prob_fn: Callable) -> tuple[BCState, dict]:
    """batch = (obs (B,c,ds), actions (B,c,da), mask (B,c), z (B,dz));
    log_prob_fn(decoder_params, obs, z, actions) -> log pi(a | s, z) of shape (...)."""
    obs, actions, mask, z = batch
    z_seq = jnp.broadcast_to(z[:, None, :], obs.shape[:2] + z.shape[-1:])

    def loss_fn(params):
        lp = log_prob_fn(params, obs, z_seq, actions)
        nll = -jnp.mean(jnp.sum(jnp.where(mask > 0, lp, 0.0), axis=-1))
        return nll, {"nll": nll}

    (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    return _apply(state, grads, metrics)


def make_latent_step_fn(log_prob_fn: Callable, batch_size: int) -> Callable:
    def step_fn(state, data: LatentWindows, key):
        return latent_update(state, sample_latent_windows(data, key, batch_size), log_prob_fn)

    return step_fn
