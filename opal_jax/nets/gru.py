"""Bidirectional multi-layer GRU for the OPAL encoder.

Reference version (flax nn.RNN over nn.GRUCell); the benchmarks helper may replace the
internals with a faster formulation, keeping this module's signature and numerics."""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp


class BiGRU(nn.Module):
    """x: (B, T, D) -> (B, T, 2*hidden): per-step outputs of the last layer, forward and
    backward directions concatenated. Each layer's input is the previous layer's output."""

    hidden: int
    num_layers: int = 1

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        for layer in range(self.num_layers):
            fwd = nn.RNN(nn.GRUCell(self.hidden), name=f"fwd_{layer}")(x)
            bwd = nn.RNN(nn.GRUCell(self.hidden), reverse=True, keep_order=True, name=f"bwd_{layer}")(x)
            x = jnp.concatenate([fwd, bwd], axis=-1)
        return x
