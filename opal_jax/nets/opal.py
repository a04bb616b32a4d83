"""OPAL's three networks (paper appendix B): encoder q(z|tau), primitive policy pi(a|s,z),
prior rho(z|s0).

Choices the paper leaves open, made here:

* Encoder summary. The bi-GRU's last layer emits per-step outputs of both directions; the
  window summary is [forward output at the last step, backward output at the first step], i.e.
  each direction's final state after reading the whole window, concatenated (2H), then linear
  heads for mu and log-std. (A time-mean would blur the ordering the GRU just encoded.)
* Masked steps. Windows that run past a terminal carry `mask = 0` on the padded steps. Their
  state features and actions are zeroed and the mask itself is fed as one extra input channel,
  so the encoder cannot mistake padding for behaviour. With full windows the channel is 1.
* Action distribution of the primitive policy: `"clipped"` (default) is a Gaussian whose
  samples are clipped to [low, high] - exactly how D4RL-style data are made (Gaussian action
  noise, then clip) - with exact log-likelihood: Gaussian density inside, log tail mass at the
  bounds (see `ClippedGaussian`). `"tanh"` is a tanh-squashed Gaussian rescaled to [low, high];
  data on a bound are pulled to 1 - 1e-6 before atanh so the log-prob stays finite.
* Log-std of every head goes through `bound_log_std` (soft clamp to [-5, 2]) and the heads are
  initialised at 1% of the usual scale, so every network starts near mean 0, std 1 and no
  log-prob can become inf or NaN.
* Autoregressive primitive policy (for kitchen-like data, as EMAQ): a shared trunk embeds
  (s, z); action dimension i gets its own small MLP on [trunk, a_<i] that outputs that
  dimension's (mean, log-std). Training uses teacher forcing (the data's a_<i); sampling runs
  the dimensions one after another. Each conditional is the same 1-D family as above (EMAQ's
  own model discretises each dimension; a per-dimension Gaussian keeps one likelihood family
  for both decoders).
"""

from __future__ import annotations

from typing import Literal

import flax.linen as nn
import jax
import jax.numpy as jnp

from opal_jax.nets.distributions import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    ClippedGaussian,
    DiagGaussian,
    TanhGaussian,
    bound_log_std,
)
from opal_jax.nets.gru import BiGRU
from opal_jax.nets.mlp import MLP

ActionDist = Literal["clipped", "tanh"]
_HEAD_SCALE = 0.01


def _head(features: int, name: str) -> nn.Dense:
    init = nn.initializers.variance_scaling(_HEAD_SCALE ** 2, "fan_avg", "uniform")
    return nn.Dense(features, kernel_init=init, name=name)


class GaussianHead(nn.Module):
    """features -> DiagGaussian(mean, bounded log-std)."""

    dim: int
    log_std_min: float = LOG_STD_MIN
    log_std_max: float = LOG_STD_MAX

    @nn.compact
    def __call__(self, h: jnp.ndarray) -> DiagGaussian:
        mean = _head(self.dim, "mean")(h)
        log_std = bound_log_std(_head(self.dim, "log_std")(h), self.log_std_min, self.log_std_max)
        return DiagGaussian(mean, log_std)


class Encoder(nn.Module):
    """q(z | tau): observations (B, c, ds), actions (B, c, da), mask (B, c) -> DiagGaussian (B, dz)."""

    hidden: int
    latent_dim: int
    gru_layers: int = 4

    @nn.compact
    def __call__(self, observations, actions, mask=None) -> DiagGaussian:
        if mask is None:
            mask = jnp.ones(observations.shape[:-1], observations.dtype)
        m = mask[..., None].astype(observations.dtype)
        feats = MLP((self.hidden, self.hidden), name="state_mlp")(observations)
        x = jnp.concatenate([feats * m, actions * m, m], axis=-1)
        out = BiGRU(self.hidden, self.gru_layers, name="bigru")(x)
        summary = jnp.concatenate([out[..., -1, : self.hidden], out[..., 0, self.hidden:]], axis=-1)
        return GaussianHead(self.latent_dim, name="head")(summary)


class Prior(nn.Module):
    """rho(z | s0): first state (..., ds) -> DiagGaussian (..., dz)."""

    hidden: int
    latent_dim: int

    @nn.compact
    def __call__(self, s0) -> DiagGaussian:
        h = MLP((self.hidden, self.hidden), name="mlp")(s0)
        return GaussianHead(self.latent_dim, name="head")(h)


def make_action_dist(kind: ActionDist, mean, log_std, low, high):
    """The primitive policy's action distribution over [low, high] from base (mean, log-std).
    `low`/`high`: floats, or tuples of per-dimension bounds."""
    low = jnp.asarray(low, jnp.float32) if isinstance(low, tuple) else low
    high = jnp.asarray(high, jnp.float32) if isinstance(high, tuple) else high
    if kind == "clipped":
        return ClippedGaussian(mean, log_std, low=low, high=high)
    if kind == "tanh":
        return _ScaledTanhGaussian(TanhGaussian(mean, log_std), low, high)
    raise ValueError(f"unknown action distribution {kind!r}: use 'clipped' or 'tanh'")


class _ScaledTanhGaussian:
    """TanhGaussian mapped affinely from (-1, 1) to (low, high). Host-side helper, not a pytree:
    it is built and consumed inside one traced function."""

    def __init__(self, base: TanhGaussian, low: float, high: float):
        self.base, self.center, self.half = base, 0.5 * (high + low), 0.5 * (high - low)

    def log_prob(self, action):
        log_half = jnp.broadcast_to(jnp.log(self.half), action.shape[-1:])
        return self.base.log_prob((action - self.center) / self.half) - jnp.sum(log_half)

    def sample(self, key):
        return self.center + self.half * self.base.sample(key)

    def mode(self):
        return self.center + self.half * self.base.mode()


def _dim_bound(bound, i):
    return bound[i] if isinstance(bound, tuple) else bound


class PrimitivePolicy(nn.Module):
    """pi(a | s, z): MLP `layers` x H (paper: 2 x H) on [s, z], per-dimension independent action
    distribution."""

    hidden: int
    act_dim: int
    action_dist: ActionDist = "clipped"
    low: float = -1.0
    high: float = 1.0
    layers: int = 2

    def setup(self):
        self.trunk = MLP((self.hidden,) * self.layers)
        self.head = GaussianHead(self.act_dim)

    def dist(self, obs, z):
        g = self.head(self.trunk(jnp.concatenate([obs, z], axis=-1)))
        return make_action_dist(self.action_dist, g.mean, g.log_std, self.low, self.high)

    def log_prob(self, obs, z, actions):
        return self.dist(obs, z).log_prob(actions)

    def sample(self, obs, z, key):
        return self.dist(obs, z).sample(key)

    def mode(self, obs, z):
        return self.dist(obs, z).mode()

    def __call__(self, obs, z, actions):
        return self.log_prob(obs, z, actions)


class AutoregressivePrimitivePolicy(nn.Module):
    """pi(a | s, z) = prod_i pi(a_i | s, z, a_<i): shared trunk, one small MLP head per action
    dimension (width `head_hidden`, default H)."""

    hidden: int
    act_dim: int
    action_dist: ActionDist = "clipped"
    low: float = -1.0
    high: float = 1.0
    head_hidden: int | None = None
    layers: int = 2

    def setup(self):
        width = self.head_hidden or self.hidden
        self.trunk = MLP((self.hidden,) * self.layers)
        self.dim_mlps = [MLP((width,)) for i in range(self.act_dim)]
        self.dim_heads = [GaussianHead(1) for i in range(self.act_dim)]

    def _dim_params(self, h, prev, i):
        g = self.dim_heads[i](self.dim_mlps[i](jnp.concatenate([h, prev], axis=-1)))
        return g.mean, g.log_std

    def _teacher_forced(self, obs, z, actions):
        h = self.trunk(jnp.concatenate([obs, z], axis=-1))
        params = [self._dim_params(h, actions[..., :i], i) for i in range(self.act_dim)]
        mean = jnp.concatenate([p[0] for p in params], axis=-1)
        log_std = jnp.concatenate([p[1] for p in params], axis=-1)
        return make_action_dist(self.action_dist, mean, log_std, self.low, self.high)

    def log_prob(self, obs, z, actions):
        # Conditionals are independent 1-D laws given a_<i, so the joint is a sum of per-dim
        # terms of the same family: one distribution object over the teacher-forced params.
        return self._teacher_forced(obs, z, actions).log_prob(actions)

    def _generate(self, obs, z, key):
        h = self.trunk(jnp.concatenate([obs, z], axis=-1))
        actions = jnp.zeros(h.shape[:-1] + (0,), h.dtype)
        keys = jax.random.split(key, self.act_dim) if key is not None else [None] * self.act_dim
        for i in range(self.act_dim):
            mean, log_std = self._dim_params(h, actions, i)
            d = make_action_dist(self.action_dist, mean, log_std, _dim_bound(self.low, i),
                                 _dim_bound(self.high, i))
            a_i = d.mode() if keys[i] is None else d.sample(keys[i])
            actions = jnp.concatenate([actions, a_i], axis=-1)
        return actions

    def sample(self, obs, z, key):
        return self._generate(obs, z, key)

    def mode(self, obs, z):
        """Greedy decoding: each dimension's mode given the previous dimensions' modes."""
        return self._generate(obs, z, None)

    def __call__(self, obs, z, actions):
        return self.log_prob(obs, z, actions)
