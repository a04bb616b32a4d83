"""Diagonal Gaussians and their bounded-action variants, as pytrees.

Every distribution here is a `flax.struct.dataclass` over `(mean, log_std)` arrays of shape
`(..., d)`; the last axis is the event axis, so `log_prob` and `entropy` sum over it and return
shape `(...)`. They can be returned from flax modules, vmapped and passed through jit like any
other pytree. Used by the OPAL encoder/decoder/prior and by the actors of CQL/SAC/BC.

Three families:

* `DiagGaussian` - unbounded; analytic KL to another `DiagGaussian`.
* `TanhGaussian` - a = tanh(u), u ~ N(mean, std); exact density with the log-det-Jacobian of
  tanh written in its overflow-free form. Evaluating data at |a| = 1 (clipped data) would give
  atanh = inf, so `log_prob` first clips |a| to `1 - eps` (documented on the method).
* `ClippedGaussian` - a = clip(u, low, high), u ~ N(mean, std): the distribution that
  clipping Gaussian noise *produces* (how D4RL-style data are collected). Its law is a density
  inside (low, high) plus point masses at the bounds, so `log_prob` is the Gaussian log-density
  for interior actions and the log tail mass `log Phi(.)` for actions at a bound. Never inf.

`bound_log_std` keeps a network's raw log-std output inside [min, max] with a soft, everywhere
differentiable clamp, so neither the std nor its gradient can collapse or explode.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct
from jax.scipy.special import log_ndtr

LOG_2PI = math.log(2.0 * math.pi)
LOG_2 = math.log(2.0)

# Defaults for policies/encoders; exp(-5) = 0.0067 is well below any noise level in the data
# here, exp(2) = 7.4 far above the scale of actions or latents.
LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0


def bound_log_std(raw: jnp.ndarray, low: float = LOG_STD_MIN, high: float = LOG_STD_MAX) -> jnp.ndarray:
    """Soft clamp of a raw log-std into [low, high]: ~identity well inside, smooth at the edges.

    The upper edge is soft by at most softplus(low - high) (1e-3 nats for [-5, 2]).

    `high - softplus(high - x)` then `low + softplus(. - low)` (as in PETS). Unlike a hard clip the
    gradient never becomes exactly zero, so a unit pushed past a bound can come back; unlike
    `low + (high-low)*sigmoid(x)` a zero-initialised head starts at log-std ~ 0, not mid-range.
    """
    x = high - jax.nn.softplus(high - raw)
    return low + jax.nn.softplus(x - low)


def _standard_normal_log_prob(eps: jnp.ndarray) -> jnp.ndarray:
    return -0.5 * (jnp.square(eps) + LOG_2PI)


@struct.dataclass
class DiagGaussian:
    """N(mean, diag(exp(log_std))^2), event axis last."""

    mean: jnp.ndarray
    log_std: jnp.ndarray

    @property
    def std(self) -> jnp.ndarray:
        return jnp.exp(self.log_std)

    def log_prob(self, x: jnp.ndarray) -> jnp.ndarray:
        eps = (x - self.mean) * jnp.exp(-self.log_std)
        return jnp.sum(_standard_normal_log_prob(eps) - self.log_std, axis=-1)

    def sample(self, key: jax.Array) -> jnp.ndarray:
        """Reparameterised: mean + std * eps, differentiable in (mean, log_std)."""
        eps = jax.random.normal(key, self.mean.shape, self.mean.dtype)
        return self.mean + self.std * eps

    def sample_and_log_prob(self, key: jax.Array) -> tuple[jnp.ndarray, jnp.ndarray]:
        eps = jax.random.normal(key, self.mean.shape, self.mean.dtype)
        x = self.mean + self.std * eps
        return x, jnp.sum(_standard_normal_log_prob(eps) - self.log_std, axis=-1)

    def mode(self) -> jnp.ndarray:
        return self.mean

    def entropy(self) -> jnp.ndarray:
        return jnp.sum(self.log_std + 0.5 * (1.0 + LOG_2PI), axis=-1)

    def kl(self, other: DiagGaussian) -> jnp.ndarray:
        """Analytic KL(self || other), summed over the event axis."""
        return gaussian_kl(self.mean, self.log_std, other.mean, other.log_std)


def gaussian_kl(mean_q, log_std_q, mean_p, log_std_p) -> jnp.ndarray:
    """KL(N(mean_q, std_q^2) || N(mean_p, std_p^2)) for diagonal Gaussians, summed over the last
    axis: log(std_p/std_q) + (std_q^2 + (mean_q - mean_p)^2) / (2 std_p^2) - 1/2 per dimension."""
    var_ratio = jnp.exp(2.0 * (log_std_q - log_std_p))
    mahalanobis = jnp.square((mean_q - mean_p) * jnp.exp(-log_std_p))
    return jnp.sum(log_std_p - log_std_q + 0.5 * (var_ratio + mahalanobis - 1.0), axis=-1)


def _tanh_log_det_jacobian(u: jnp.ndarray) -> jnp.ndarray:
    """log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)); finite for every finite u."""
    return 2.0 * (LOG_2 - u - jax.nn.softplus(-2.0 * u))


@struct.dataclass
class TanhGaussian:
    """a = tanh(u), u ~ N(mean, std): actions in (-1, 1). Rescale outside for other bounds."""

    mean: jnp.ndarray
    log_std: jnp.ndarray
    # Data at |a| = 1 are clipped to 1 - eps before atanh. In float32 1 - 1e-6 is representable
    # (spacing near 1 is 6e-8); at the clip the log-det term is -log(2e-6) = 13.1 nats per
    # dimension, large but finite, so one saturated action cannot dominate a batch with inf.
    eps: float = struct.field(pytree_node=False, default=1e-6)

    @property
    def base(self) -> DiagGaussian:
        return DiagGaussian(self.mean, self.log_std)

    def log_prob(self, action: jnp.ndarray) -> jnp.ndarray:
        """Exact density of a = tanh(u) at `action` (clipped to |a| <= 1 - eps first)."""
        a = jnp.clip(action, -1.0 + self.eps, 1.0 - self.eps)
        u = jnp.arctanh(a)
        return self.log_prob_pre_tanh(u)

    def log_prob_pre_tanh(self, u: jnp.ndarray) -> jnp.ndarray:
        """Density of tanh(u) given the pre-squash value u: avoids atanh for sampled actions."""
        return self.base.log_prob(u) - jnp.sum(_tanh_log_det_jacobian(u), axis=-1)

    def sample(self, key: jax.Array) -> jnp.ndarray:
        return jnp.tanh(self.base.sample(key))

    def sample_and_log_prob(self, key: jax.Array) -> tuple[jnp.ndarray, jnp.ndarray]:
        u = self.base.sample(key)
        return jnp.tanh(u), self.log_prob_pre_tanh(u)

    def mode(self) -> jnp.ndarray:
        """tanh(mean): the image of the base mode (the usual deterministic action)."""
        return jnp.tanh(self.mean)

    def entropy_estimate(self, key: jax.Array) -> jnp.ndarray:
        """One-sample estimate of the entropy (no closed form): -log p(a), a ~ self."""
        return -self.sample_and_log_prob(key)[1]


@struct.dataclass
class ClippedGaussian:
    """a = clip(u, low, high), u ~ N(mean, std): Gaussian density inside the bounds, point masses
    P(u <= low) and P(u >= high) at the bounds. `low`/`high` broadcast against `mean`."""

    mean: jnp.ndarray
    log_std: jnp.ndarray
    low: float = struct.field(pytree_node=False, default=-1.0)
    high: float = struct.field(pytree_node=False, default=1.0)
    # An action counts as "at a bound" within this tolerance (float32 data written by clip()
    # sit exactly on the bound; values an ulp inside are still the clipped atom).
    atol: float = struct.field(pytree_node=False, default=1e-6)

    def log_prob(self, action: jnp.ndarray) -> jnp.ndarray:
        """Log-likelihood w.r.t. Lebesgue measure + atoms at the bounds, summed over dims.

        Interior: log N(a; mean, std). At `low`: log Phi((low - mean)/std). At `high`:
        log Phi((mean - high)/std). Both tails use `log_ndtr`, accurate far into the tail."""
        inv_std = jnp.exp(-self.log_std)
        interior = _standard_normal_log_prob((action - self.mean) * inv_std) - self.log_std
        at_low = log_ndtr((self.low - self.mean) * inv_std)
        at_high = log_ndtr((self.mean - self.high) * inv_std)
        lp = jnp.where(action <= self.low + self.atol, at_low,
                       jnp.where(action >= self.high - self.atol, at_high, interior))
        return jnp.sum(lp, axis=-1)

    def sample(self, key: jax.Array) -> jnp.ndarray:
        eps = jax.random.normal(key, self.mean.shape, self.mean.dtype)
        return jnp.clip(self.mean + jnp.exp(self.log_std) * eps, self.low, self.high)

    def sample_and_log_prob(self, key: jax.Array) -> tuple[jnp.ndarray, jnp.ndarray]:
        a = self.sample(key)
        return a, self.log_prob(a)

    def mode(self) -> jnp.ndarray:
        return jnp.clip(self.mean, self.low, self.high)
