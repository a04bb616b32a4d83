"""Value networks for the offline learners: an ensemble of Q(s, a) MLPs and a V(s) MLP.

`QEnsemble` stacks `num_qs` independent MLPs with `nn.vmap` (separate parameters, one fused
matmul per layer), returning shape `(num_qs, ...)`: twin Q for CQL/IQL is `num_qs=2`.
`ensemble_min` takes the pessimistic minimum over its first axis.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import flax.linen as nn
import jax.numpy as jnp

from opal_jax.nets.mlp import MLP


def ensemble_min(q: jnp.ndarray) -> jnp.ndarray:
    """min over the ensemble axis (axis 0) of `QEnsemble`'s output, as pairwise `jnp.minimum`.

    The same values as `jnp.min(q, axis=0)`, and the same gradient where the members differ or
    two of them tie (each gets half), but no division: `jnp.min`'s gradient divides by the
    number of members equal to the minimum, found by comparing each member with the min again.
    (Three or more tied members split the gradient unevenly, 1/4, 1/4, 1/2 for three, where
    `jnp.min` gives each 1/3; the twin critics here have two.)
    Where a compiler evaluates the two sides differently (XLA:CPU at -O0 did, in the fused SAC
    online step), no member compares equal and the gradient is 0/0 = NaN."""
    return functools.reduce(jnp.minimum, list(q))


class QNetwork(nn.Module):
    hidden: Sequence[int] = (256, 256, 256)

    @nn.compact
    def __call__(self, obs: jnp.ndarray, action: jnp.ndarray) -> jnp.ndarray:
        x = jnp.concatenate([obs, action], axis=-1)
        return MLP(tuple(self.hidden), output=1)(x)[..., 0]


class QEnsemble(nn.Module):
    """`num_qs` independent Q networks evaluated on the same input: output (num_qs, ...)."""

    hidden: Sequence[int] = (256, 256, 256)
    num_qs: int = 2

    @nn.compact
    def __call__(self, obs: jnp.ndarray, action: jnp.ndarray) -> jnp.ndarray:
        ensemble = nn.vmap(QNetwork, variable_axes={"params": 0}, split_rngs={"params": True},
                           in_axes=None, out_axes=0, axis_size=self.num_qs)
        return ensemble(self.hidden, name="q")(obs, action)


class VNetwork(nn.Module):
    hidden: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs: jnp.ndarray) -> jnp.ndarray:
        return MLP(tuple(self.hidden), output=1)(obs)[..., 0]
