"""Task-policy networks for CQL / IQL / BC: an MLP trunk with Gaussian heads.

One module covers every policy the offline learners need, chosen by static fields:

* `squash=True`  -> `TanhGaussian` scaled by `action_scale`: a = action_scale * tanh(u). Raw
  actions in [-1, 1] (scale 1) and bounded latents (CQL+OPAL with `z_scale`) both use this.
* `squash=False` -> `DiagGaussian`: unbounded (latent actions in the paper's "Gaussian over z").

`PolicyDist` wraps either family with the affine rescale so callers never see the difference:
`sample_and_log_prob`, `log_prob` (exact, including log|scale| of the rescale) and `mode`.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from opal_jax.nets.distributions import LOG_STD_MAX, LOG_STD_MIN, DiagGaussian, TanhGaussian, bound_log_std
from opal_jax.nets.mlp import MLP


@struct.dataclass
class PolicyDist:
    """a = scale * f(u), u ~ N(mean, exp(log_std)); f = tanh when `squash`, identity otherwise."""

    mean: jnp.ndarray
    log_std: jnp.ndarray
    squash: bool = struct.field(pytree_node=False, default=True)
    scale: float | jnp.ndarray = 1.0
    """The bound (a leaf, so it may be traced: CQL+OPAL vmaps seeds with their own z bound)."""

    def _base(self):
        return TanhGaussian(self.mean, self.log_std) if self.squash else DiagGaussian(self.mean, self.log_std)

    def _log_scale(self) -> jnp.ndarray:
        return self.mean.shape[-1] * jnp.log(self.scale)

    def sample_and_log_prob(self, key: jax.Array) -> tuple[jnp.ndarray, jnp.ndarray]:
        a, lp = self._base().sample_and_log_prob(key)
        return self.scale * a, lp - self._log_scale()

    def sample(self, key: jax.Array) -> jnp.ndarray:
        return self.sample_and_log_prob(key)[0]

    def log_prob(self, action: jnp.ndarray) -> jnp.ndarray:
        return self._base().log_prob(action / self.scale) - self._log_scale()

    def mode(self) -> jnp.ndarray:
        return self.scale * self._base().mode()


class GaussianActor(nn.Module):
    """pi(a | s): MLP trunk (`hidden`, ReLU), linear mean and log-std heads.

    `state_dependent_std=False` gives IQL's state-independent log-std parameter;
    `tanh_mean=True` (IQL's unsquashed Gaussian) bounds only the mean by tanh."""

    action_dim: int
    hidden: Sequence[int] = (256, 256, 256)
    squash: bool = True
    action_scale: float = 1.0
    state_dependent_std: bool = True
    tanh_mean: bool = False
    log_std_min: float = LOG_STD_MIN
    log_std_max: float = LOG_STD_MAX

    @nn.compact
    def __call__(self, obs: jnp.ndarray) -> PolicyDist:
        h = MLP(tuple(self.hidden))(obs)  # trunk: last hidden activation
        init = nn.initializers.variance_scaling(1e-2, "fan_in", "truncated_normal")
        mean = nn.Dense(self.action_dim, kernel_init=init, name="mean")(h)
        if self.tanh_mean:
            mean = jnp.tanh(mean)
        if self.state_dependent_std:
            raw = nn.Dense(self.action_dim, kernel_init=init, name="log_std")(h)
        else:
            raw = jnp.broadcast_to(self.param("log_std", nn.initializers.zeros, (self.action_dim,)), mean.shape)
        log_std = bound_log_std(raw, self.log_std_min, self.log_std_max)
        return PolicyDist(mean, log_std, squash=self.squash, scale=self.action_scale)
