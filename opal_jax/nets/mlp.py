"""The multi-layer perceptron every network here is built from."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import flax.linen as nn
import jax.numpy as jnp


class MLP(nn.Module):
    """x (..., d_in) -> (..., output) through `hidden_sizes` Dense+activation layers.

    `output=None` returns the last hidden activation (a trunk to put heads on).
    `output_scale` multiplies the init of the output layer: a small value (e.g. 0.01) starts a
    policy/critic head near zero, which keeps early log-probs and targets tame.
    """

    hidden_sizes: Sequence[int]
    output: int | None = None
    activation: Callable[[jnp.ndarray], jnp.ndarray] = nn.relu
    activate_final: bool = False
    output_scale: float = 1.0

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        for i, width in enumerate(self.hidden_sizes):
            x = self.activation(nn.Dense(width, name=f"hidden_{i}")(x))
        if self.output is not None:
            init = nn.initializers.variance_scaling(self.output_scale ** 2, "fan_avg", "uniform")
            x = nn.Dense(self.output, kernel_init=init, name="out")(x)
            if self.activate_final:
                x = self.activation(x)
        return x
