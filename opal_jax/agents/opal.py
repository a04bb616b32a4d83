"""OPAL primitive learning (paper section 3.1): learner state and pure functions.

Objective per window tau = (s_0, a_0, ..., s_{c-1}, a_{c-1}):

    -sum_t mask_t * log pi(a_t | s_t, z)  +  beta * KL(q(z | tau) || rho(z | s_0)),  z ~ q (reparam.)

averaged over the batch. `OPALConfig` holds static choices (shapes, widths: closed over by jit),
`OPALHParams` the numeric ones (lr, beta) that live in the state so a sweep can vmap them.
`make_step_fn(cfg)` is what `opal_jax.train.loop.train` runs.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from opal_jax.errors import ConfigError
from opal_jax.nets.distributions import DiagGaussian
from opal_jax.nets.opal import AutoregressivePrimitivePolicy, Encoder, PrimitivePolicy, Prior


@dataclasses.dataclass(frozen=True)
class OPALConfig:
    """Static configuration of OPAL (paper defaults; appendix B)."""

    obs_dim: int
    """State dimension ds."""
    act_dim: int
    """Action dimension da."""
    c: int = 10
    """Window (primitive) length."""
    latent_dim: int = 8
    """Dimension of z."""
    hidden: int = 200
    """Width H of every MLP layer and of the GRU (paper: 200 antmaze, 256 kitchen)."""
    gru_layers: int = 4
    """Layers of the encoder's bidirectional GRU."""
    batch_size: int = 50
    """Windows per update."""
    autoregressive: bool = False
    """Autoregressive primitive policy (kitchen, as EMAQ) instead of a factorised one."""
    action_dist: str = "clipped"
    """'clipped' Gaussian (exact for clipped-noise data) or 'tanh'-squashed Gaussian."""
    action_low: float | tuple[float, ...] = -1.0
    """Lower action bound: one float for every dimension or a tuple of act_dim floats."""
    action_high: float | tuple[float, ...] = 1.0
    """Upper action bound (as action_low)."""
    grad_clip: float | None = None
    """Clip gradients to this global norm; None: no clipping (the paper's setting)."""
    decoder_obs_from: int = 0
    """The primitive policy sees obs[decoder_obs_from:] only: 2 hides AntMaze's xy (obs[0:2]), so a
    primitive acts the same wherever it is, as the data's controller does (it sees the 27-d body
    state and the waypoint's direction). 0 (the paper): the whole state. Encoder and prior see it all."""
    decoder_hidden: int | None = None
    """Width of the primitive policy's MLP layers; None: H (`hidden`, the paper's)."""
    decoder_layers: int = 2
    """Hidden layers of the primitive policy's MLP (paper: 2)."""
    shuffle_encoder_time: bool = False
    """Control experiment: permute the encoder's input steps at random in every window (the
    decoder still sees them in order). Removes the temporal order the encoder may use."""

    def __post_init__(self):
        for name in ("obs_dim", "act_dim", "c", "latent_dim", "hidden", "gru_layers", "batch_size"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ConfigError(f"OPALConfig.{name} must be a positive int, got {v!r}")
        def not_positive_int(v):
            return isinstance(v, bool) or not isinstance(v, int) or v < 1

        if self.decoder_hidden is not None and not_positive_int(self.decoder_hidden):
            raise ConfigError(f"OPALConfig.decoder_hidden must be a positive int or None, got {self.decoder_hidden!r}")
        if not_positive_int(self.decoder_layers):
            raise ConfigError(f"OPALConfig.decoder_layers must be a positive int, got {self.decoder_layers!r}")
        if (isinstance(self.decoder_obs_from, bool) or not isinstance(self.decoder_obs_from, int)
                or not 0 <= self.decoder_obs_from < self.obs_dim):  # after obs_dim's own check
            raise ConfigError(f"OPALConfig.decoder_obs_from must be an int in [0, obs_dim={self.obs_dim}), "
                              f"got {self.decoder_obs_from!r}")
        if self.action_dist not in ("clipped", "tanh"):
            raise ConfigError(f"OPALConfig.action_dist must be 'clipped' or 'tanh', got {self.action_dist!r}")
        for name in ("action_low", "action_high"):
            v = getattr(self, name)
            if not isinstance(v, tuple):  # a float, or a tuple of floats for a list or an array, so
                try:  # the config hashes (the memoised builders key on it)
                    v = float(v) if np.ndim(v) == 0 else tuple(float(x) for x in v)
                except (TypeError, ValueError):
                    raise ConfigError(f"OPALConfig.{name} must be a float or act_dim floats, got {v!r}") from None
                object.__setattr__(self, name, v)
            if isinstance(v, tuple) and len(v) != self.act_dim:
                raise ConfigError(f"OPALConfig.{name} has {len(v)} entries, act_dim is {self.act_dim}")
        if not all(lo < hi for lo, hi in zip(_per_dim(self.action_low, self.act_dim),
                                               _per_dim(self.action_high, self.act_dim), strict=True)):
            raise ConfigError(f"OPALConfig: action_low {self.action_low} must be < action_high "
                              f"{self.action_high} in every dimension")
        if self.grad_clip is not None and not self.grad_clip > 0:
            raise ConfigError(f"OPALConfig.grad_clip must be > 0 or None, got {self.grad_clip!r}")


def _per_dim(v, n):
    return tuple(v) if isinstance(v, tuple) else (v,) * n


@struct.dataclass
class OPALHParams:
    """Tunable leaves (vmappable): Adam learning rate and KL weight beta."""

    lr: Any = 1e-3
    beta: Any = 0.1


@struct.dataclass
class OPALState:
    params: Any
    opt_state: Any
    hparams: OPALHParams
    step: jnp.ndarray


# --------------------------------------------------------------------------- networks

def encoder_net(cfg: OPALConfig) -> Encoder:
    return Encoder(cfg.hidden, cfg.latent_dim, cfg.gru_layers)


def prior_net(cfg: OPALConfig) -> Prior:
    return Prior(cfg.hidden, cfg.latent_dim)


def decoder_net(cfg: OPALConfig):
    cls = AutoregressivePrimitivePolicy if cfg.autoregressive else PrimitivePolicy
    return cls(cfg.decoder_hidden or cfg.hidden, cfg.act_dim, cfg.action_dist, cfg.action_low, cfg.action_high,
               layers=cfg.decoder_layers)


def decoder_obs(cfg: OPALConfig, obs):
    """The part of the state (..., ds) the primitive policy sees (`decoder_obs_from`)."""
    return obs[..., cfg.decoder_obs_from:] if cfg.decoder_obs_from else obs


def shuffle_time(key: jax.Array, *seqs):
    """Permute the time axis (-2) of every (B, c, .) array with one random permutation per window,
    the same permutation for all `seqs`."""
    b, c = seqs[0].shape[0], seqs[0].shape[-2]
    perm = jax.vmap(lambda k: jax.random.permutation(k, c))(jax.random.split(key, b))
    return tuple(jnp.take_along_axis(x, perm.reshape(perm.shape + (1,) * (x.ndim - 2)), axis=1)
                 for x in seqs)


def _optimizer(cfg: OPALConfig, lr) -> optax.GradientTransformation:
    def make(learning_rate):
        adam = optax.adam(learning_rate)
        return optax.chain(optax.clip_by_global_norm(cfg.grad_clip), adam) if cfg.grad_clip else adam
    return optax.inject_hyperparams(make)(learning_rate=lr)


def init_params(key: jax.Array, cfg: OPALConfig) -> dict:
    k_enc, k_dec, k_pr = jax.random.split(key, 3)
    obs = jnp.zeros((1, cfg.c, cfg.obs_dim))
    act = jnp.zeros((1, cfg.c, cfg.act_dim))
    z = jnp.zeros((1, cfg.latent_dim))
    return {
        "encoder": encoder_net(cfg).init(k_enc, obs, act)["params"],
        "decoder": decoder_net(cfg).init(k_dec, decoder_obs(cfg, obs[:, 0]), z, act[:, 0])["params"],
        "prior": prior_net(cfg).init(k_pr, obs[:, 0])["params"],
    }


def init(key: jax.Array, cfg: OPALConfig, hparams: OPALHParams | None = None) -> OPALState:
    """Fresh learner state. `hparams` leaves may be traced (vmapped sweeps over lr / beta)."""
    hparams = OPALHParams() if hparams is None else hparams
    hparams = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), hparams)
    params = init_params(key, cfg)
    opt_state = _optimizer(cfg, hparams.lr).init(params)
    return OPALState(params, opt_state, hparams, jnp.zeros((), jnp.int32))


# --------------------------------------------------------------------------- pure model functions

def encoder_dist(params, cfg: OPALConfig, obs_seq, act_seq, mask=None) -> DiagGaussian:
    return encoder_net(cfg).apply({"params": params["encoder"]}, obs_seq, act_seq, mask)


def prior_dist(params, cfg: OPALConfig, s0) -> DiagGaussian:
    return prior_net(cfg).apply({"params": params["prior"]}, s0)


def encode(params, cfg: OPALConfig, obs_seq, act_seq, mask=None):
    """q(z | tau) for windows (..., c, ds), (..., c, da) -> (mu, log_std), each (..., dz)."""
    q = encoder_dist(params, cfg, obs_seq, act_seq, mask)
    return q.mean, q.log_std


def prior(params, cfg: OPALConfig, s0):
    """rho(z | s0) for states (..., ds) -> (mu, log_std), each (..., dz)."""
    p = prior_dist(params, cfg, s0)
    return p.mean, p.log_std


def action_log_prob(params, cfg: OPALConfig, obs, z, actions):
    """log pi(a | s, z), shapes (..., ds), (..., dz), (..., da) -> (...)."""
    return decoder_net(cfg).apply({"params": params["decoder"]}, decoder_obs(cfg, obs), z, actions)


def primitive_action(params, cfg: OPALConfig, obs, z, key: jax.Array | None = None):
    """An action of the primitive policy: a sample if `key` is given, else its mode."""
    net, obs = decoder_net(cfg), decoder_obs(cfg, obs)
    if key is None:
        return net.apply({"params": params["decoder"]}, obs, z, method=net.mode)
    return net.apply({"params": params["decoder"]}, obs, z, key, method=net.sample)


# --------------------------------------------------------------------------- objective and update

def _check_batch(batch, cfg: OPALConfig):
    obs, act = batch.observations, batch.actions
    want_obs, want_act = (cfg.c, cfg.obs_dim), (cfg.c, cfg.act_dim)
    if obs.shape[-2:] != want_obs or act.shape[-2:] != want_act:
        raise ConfigError(f"OPAL batch shapes observations {obs.shape}, actions {act.shape} do not match "
                          f"the config (B, c={cfg.c}, obs_dim={cfg.obs_dim}) / (B, c, act_dim={cfg.act_dim})")


def window_terms(params, cfg: OPALConfig, batch, key: jax.Array | None):
    """Per-window NLL (B,), KL (B,) and the posterior. z ~ q if `key` is given, else z = mean."""
    _check_batch(batch, cfg)
    mask = batch.mask.astype(jnp.float32)
    enc_in = (batch.observations, batch.actions, mask)
    if cfg.shuffle_encoder_time:
        # A fixed permutation key for evaluation keeps validation deterministic.
        k_perm = jax.random.key(0) if key is None else jax.random.fold_in(key, 1)
        enc_in = shuffle_time(k_perm, *enc_in)
    q = encoder_dist(params, cfg, *enc_in)
    z = q.mean if key is None else q.sample(key)
    z_seq = jnp.broadcast_to(z[..., None, :], z.shape[:-1] + (cfg.c, cfg.latent_dim))
    log_pi = action_log_prob(params, cfg, batch.observations, z_seq, batch.actions)
    # Padded steps (after a terminal) hold whatever the data layer put there: drop them exactly.
    nll = -jnp.sum(jnp.where(mask > 0, log_pi, 0.0), axis=-1)
    kl = q.kl(prior_dist(params, cfg, batch.observations[..., 0, :]))
    return nll, kl, q, mask


def loss_fn(params, cfg: OPALConfig, hparams: OPALHParams, batch, key: jax.Array):
    nll, kl, q, mask = window_terms(params, cfg, batch, key)
    loss = jnp.mean(nll + hparams.beta * kl)
    metrics = {
        "loss": loss,
        "nll": jnp.mean(nll),
        "kl": jnp.mean(kl),
        "nll_per_step": jnp.sum(nll) / jnp.maximum(jnp.sum(mask), 1.0),
        "z_std": jnp.mean(jnp.exp(q.log_std)),
    }
    return loss, metrics


def update(state: OPALState, batch, key: jax.Array, cfg: OPALConfig):
    """One Adam step on one batch of windows -> (state, metrics{loss, nll, kl, ...})."""
    (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(
        state.params, cfg, state.hparams, batch, key)
    # hparams.lr is the source of truth: write it into the injected optimizer state so a sweep
    # (or a user editing hparams between phases) controls the step size.
    opt_state = state.opt_state._replace(
        hyperparams={**state.opt_state.hyperparams, "learning_rate": state.hparams.lr})
    updates, opt_state = _optimizer(cfg, state.hparams.lr).update(grads, opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics["grad_norm"] = optax.tree.norm(grads)
    return state.replace(params=params, opt_state=opt_state, step=state.step + 1), metrics


@functools.lru_cache(maxsize=16)
def make_step_fn(cfg: OPALConfig):
    """step_fn(state, data: DeviceData, key) -> (state, metrics): sample a batch, update.
    Memoised on `cfg`: the same config gets the same function back, so train/loop's memoised
    jit reuses its compilation (a resume, a second `pretrain` in one process)."""
    from opal_jax.data.windows import sample_windows
    from opal_jax.train.sharding import shard_batch

    def step_fn(state: OPALState, data, key: jax.Array):
        k_batch, k_z = jax.random.split(key)
        # shard_batch: split the batch over a 'data' mesh axis if the trainer runs on one
        # (identity on a single device).
        batch = shard_batch(sample_windows(data, k_batch, cfg.batch_size, cfg.c))
        return update(state, batch, k_z, cfg)

    return step_fn


@functools.lru_cache(maxsize=16)
def make_init_fn(cfg: OPALConfig):
    """init_fn(key, hparams) -> OPALState for `train` (hparams vmapped per run), memoised like
    `make_step_fn`."""
    return lambda key, hp: init(key, cfg, hp)


def evaluate(state_or_params, cfg: OPALConfig, batch, key: jax.Array | None = None) -> dict:
    """Validation metrics on a batch of windows: NLL and KL (z = posterior mean unless `key`)."""
    params = state_or_params.params if isinstance(state_or_params, OPALState) else state_or_params
    nll, kl, q, mask = window_terms(params, cfg, batch, key)
    return {
        "nll": jnp.mean(nll),
        "kl": jnp.mean(kl),
        "nll_per_step": jnp.sum(nll) / jnp.maximum(jnp.sum(mask), 1.0),
        "z_std": jnp.mean(jnp.exp(q.log_std)),
    }
