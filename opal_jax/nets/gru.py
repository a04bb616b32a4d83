"""Bidirectional multi-layer GRU for the OPAL encoder.

`BiGRU` is the fast formulation; `BiGRUReference` (flax `nn.RNN` over `nn.GRUCell`) is the plain
one it must equal (`reference_to_fast` maps the reference's parameters onto the fast layout;
tests/nets/test_gru.py checks outputs and gradients).

Why the fast one is fast (OPAL windows are short, c = 10, so the paper-size encoder is bound by
the number of small sequential kernels, not by arithmetic):
- the input projections of all time steps, both directions and all three gates are ONE matmul
  per layer, (B*T, D) @ (D, 2*3H), instead of 3 per step per direction;
- both directions advance in the same step: the hidden state is (2, B, H) and the recurrent
  matmul is one batched (2 x) matmul against the stacked (2, H, 3H) recurrent kernels;
- the time loop is a fully unrolled `lax.scan`, so XLA sees straight-line code and fuses each
  step's gate arithmetic into one kernel.

The cell is flax's GRUCell exactly (gates r, z, n; only the hidden `n` projection has a bias):
    r = sigmoid(W_ir x + b_ir + W_hr h)
    z = sigmoid(W_iz x + b_iz + W_hz h)
    n = tanh(W_in x + b_in + r * (W_hn h + b_hn))
    h' = (1 - z) * n + z * h,      h_0 = 0.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from opal_jax.errors import ConfigError

_GATES = ("r", "z", "n")


def _input_kernel_init(key: jax.Array, shape: tuple[int, ...], dtype: Any = jnp.float32) -> jax.Array:
    """(D, 2, 3H): lecun-normal over fan_in = D, as flax's GRUCell initialises each (D, H) gate."""
    return nn.initializers.variance_scaling(1.0, "fan_in", "truncated_normal", in_axis=0, out_axis=(1, 2))(
        key, shape, dtype
    )


def _recurrent_kernel_init(key: jax.Array, shape: tuple[int, ...], dtype: Any = jnp.float32) -> jax.Array:
    """(2, H, 3H): an independent orthogonal (H, H) matrix per direction and gate, as GRUCell."""
    n_dir, hidden, three_h = shape
    n_gates = three_h // hidden
    keys = jax.random.split(key, n_dir * n_gates)
    ortho = jax.vmap(lambda k: nn.initializers.orthogonal()(k, (hidden, hidden), dtype))(keys)
    # (dir*gate, H, H) -> (dir, H, gate*H): gate blocks side by side along the output axis.
    return ortho.reshape(n_dir, n_gates, hidden, hidden).transpose(0, 2, 1, 3).reshape(shape)


class BiGRU(nn.Module):
    """x: (B, T, D) -> (B, T, 2*hidden): per-step outputs of the last layer, forward and
    backward directions concatenated. Each layer's input is the previous layer's output.

    Parameters per layer `layer_{i}`: `input_kernel (D, 2, 3H)`, `input_bias (2, 3H)`,
    `recurrent_kernel (2, H, 3H)`, `recurrent_bias (2, H)` (the b_hn of the n gate);
    axis "2" is the direction (0 forward, 1 backward), "3H" the gates r, z, n side by side."""

    hidden: int
    num_layers: int = 1
    # Unroll factor of the time loop: True unrolls fully (best for short windows); an int
    # keeps a rolled loop for long sequences where compile time would grow with T.
    unroll: int | bool = True

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        if x.ndim != 3:
            raise ConfigError(f"BiGRU expects (batch, time, features), got shape {x.shape}")
        if self.hidden <= 0 or self.num_layers <= 0:
            raise ConfigError(f"BiGRU needs hidden > 0 and num_layers > 0, got {self.hidden}, {self.num_layers}")
        h = self.hidden
        for layer in range(self.num_layers):
            d_in = x.shape[-1]
            wi = self.param(f"layer_{layer}_input_kernel", _input_kernel_init, (d_in, 2, 3 * h))
            bi = self.param(f"layer_{layer}_input_bias", nn.initializers.zeros_init(), (2, 3 * h))
            wh = self.param(f"layer_{layer}_recurrent_kernel", _recurrent_kernel_init, (2, h, 3 * h))
            bh = self.param(f"layer_{layer}_recurrent_bias", nn.initializers.zeros_init(), (2, h))
            x = bigru_layer(x, wi, bi, wh, bh, unroll=self.unroll)
        return x


def bigru_layer(
    x: jnp.ndarray,
    input_kernel: jnp.ndarray,
    input_bias: jnp.ndarray,
    recurrent_kernel: jnp.ndarray,
    recurrent_bias: jnp.ndarray,
    unroll: int | bool = True,
) -> jnp.ndarray:
    """One bidirectional layer: (B, T, D) -> (B, T, 2H)."""
    hidden = recurrent_kernel.shape[1]
    batch, steps, d_in = x.shape
    # One GEMM for every step, direction and gate: (B*T, D) @ (D, 2*3H).
    xi = (x.reshape(batch * steps, d_in) @ input_kernel.reshape(d_in, -1)).reshape(batch, steps, 2, 3 * hidden)
    xi = xi + input_bias
    # Time-major, and the backward direction's inputs reversed so both walk the same index.
    xi = jnp.transpose(xi, (1, 2, 0, 3))  # (T, 2, B, 3H)
    xi = jnp.stack([xi[:, 0], xi[::-1, 1]], axis=1)
    b_hn = recurrent_bias[:, None, :]

    def step(h: jnp.ndarray, xt: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        gh = jnp.einsum("kbh,khg->kbg", h, recurrent_kernel)  # both directions, one batched matmul
        r = jax.nn.sigmoid(xt[..., :hidden] + gh[..., :hidden])
        z = jax.nn.sigmoid(xt[..., hidden : 2 * hidden] + gh[..., hidden : 2 * hidden])
        n = jnp.tanh(xt[..., 2 * hidden :] + r * (gh[..., 2 * hidden :] + b_hn))
        h = (1.0 - z) * n + z * h
        return h, h

    h0 = jnp.zeros((2, batch, hidden), xi.dtype)
    _, ys = jax.lax.scan(step, h0, xi, unroll=unroll)  # (T, 2, B, H)
    fwd = jnp.transpose(ys[:, 0], (1, 0, 2))
    bwd = jnp.transpose(ys[::-1, 1], (1, 0, 2))
    return jnp.concatenate([fwd, bwd], axis=-1)


class BiGRUReference(nn.Module):
    """The plain formulation (flax nn.RNN over nn.GRUCell): the numerics `BiGRU` must match.
    Its cells are named GRUCell_{2*layer + direction} (direction 0 forward, 1 backward)."""

    hidden: int
    num_layers: int = 1

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        for layer in range(self.num_layers):
            fwd = nn.RNN(nn.GRUCell(self.hidden), name=f"fwd_{layer}")(x)
            bwd = nn.RNN(nn.GRUCell(self.hidden), reverse=True, keep_order=True, name=f"bwd_{layer}")(x)
            x = jnp.concatenate([fwd, bwd], axis=-1)
        return x


def reference_to_fast(ref_params: Mapping[str, Any], num_layers: int) -> dict[str, Any]:
    """Map `BiGRUReference` parameters (the `params` collection) onto `BiGRU`'s layout."""
    ref = ref_params.get("params", ref_params)
    out = {}
    for layer in range(num_layers):
        cells = [ref[f"GRUCell_{2 * layer + d}"] for d in range(2)]
        out[f"layer_{layer}_input_kernel"] = jnp.stack(
            [jnp.concatenate([c[f"i{g}"]["kernel"] for g in _GATES], axis=-1) for c in cells], axis=1
        )
        out[f"layer_{layer}_input_bias"] = jnp.stack(
            [jnp.concatenate([c[f"i{g}"]["bias"] for g in _GATES], axis=-1) for c in cells]
        )
        out[f"layer_{layer}_recurrent_kernel"] = jnp.stack(
            [jnp.concatenate([c[f"h{g}"]["kernel"] for g in _GATES], axis=-1) for c in cells]
        )
        out[f"layer_{layer}_recurrent_bias"] = jnp.stack([c["hn"]["bias"] for c in cells])
    return {"params": out} if "params" in ref_params else out


def count_params(hidden: int, num_layers: int, d_in: int) -> int:
    """Parameter count of either formulation (they hold the same numbers)."""
    total = 0
    for layer in range(num_layers):
        d = d_in if layer == 0 else 2 * hidden
        total += 2 * (d * 3 * hidden + 3 * hidden + hidden * 3 * hidden + hidden)
    return total
