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

import functools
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
    """x: (..., T, D) -> (..., T, 2*hidden): per-step outputs of the last layer, forward and
    backward directions concatenated. Each layer's input is the previous layer's output.
    Leading axes (none, one or several) are batch axes, as for flax's nn.RNN.

    Parameters per layer `layer_{i}`: `input_kernel (D, 2, 3H)`, `input_bias (2, 3H)`,
    `recurrent_kernel (2, H, 3H)`, `recurrent_bias (2, H)` (the b_hn of the n gate);
    axis "2" is the direction (0 forward, 1 backward), "3H" the gates r, z, n side by side."""

    hidden: int
    num_layers: int = 1
    # Unroll factor of the time loop: True unrolls fully (best for short windows); an int
    # keeps a rolled loop for long sequences where compile time would grow with T.
    unroll: int | bool = True
    # Hand-written backward pass (`bigru_layer_vjp`): per step one gate-gradient fusion and one
    # batched matmul, and the weight gradients of all steps as single matmuls afterwards,
    # instead of autodiff's per-step weight-gradient matmuls. Same function, same gradients.
    custom_vjp: bool = True
    # With custom_vjp: keep only the hidden states for the backward pass and recompute the
    # gates there (all steps' recurrent matmuls as one batched matmul), so each forward step is
    # a matmul and a single gate fusion. Same values and gradients; which is faster is the
    # GPU's call (benchmarks/run.py "gru" / "opal_variants").
    recompute_gates: bool = False

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        if x.ndim < 2:
            raise ConfigError(f"BiGRU expects (..., time, features), got shape {x.shape}")
        if self.hidden <= 0 or self.num_layers <= 0:
            raise ConfigError(f"BiGRU needs hidden > 0 and num_layers > 0, got {self.hidden}, {self.num_layers}")
        h = self.hidden
        lead = x.shape[:-2]
        x = x.reshape((-1,) + x.shape[-2:])  # one flat batch axis for the layer functions
        for layer in range(self.num_layers):
            d_in = x.shape[-1]
            wi = self.param(f"layer_{layer}_input_kernel", _input_kernel_init, (d_in, 2, 3 * h))
            bi = self.param(f"layer_{layer}_input_bias", nn.initializers.zeros_init(), (2, 3 * h))
            wh = self.param(f"layer_{layer}_recurrent_kernel", _recurrent_kernel_init, (2, h, 3 * h))
            bh = self.param(f"layer_{layer}_recurrent_bias", nn.initializers.zeros_init(), (2, h))
            if self.custom_vjp:
                x = bigru_layer_vjp(x, wi, bi, wh, bh, self.unroll, self.recompute_gates)
            else:
                x = bigru_layer(x, wi, bi, wh, bh, self.unroll)
        return x.reshape(lead + x.shape[-2:])


def _time_major(xi: jnp.ndarray) -> jnp.ndarray:
    """(B, T, 2, G) -> (T, 2, B, G) with the backward direction's time reversed, so both
    directions walk the same index."""
    xi = jnp.transpose(xi, (1, 2, 0, 3))
    return jnp.stack([xi[:, 0], xi[::-1, 1]], axis=1)


def _from_time_major(a: jnp.ndarray) -> jnp.ndarray:
    """The inverse of `_time_major`: (T, 2, B, G) -> (B, T, 2, G)."""
    a = jnp.stack([a[:, 0], a[::-1, 1]], axis=1)
    return jnp.transpose(a, (2, 0, 1, 3))


def _batch_major(ys: jnp.ndarray) -> jnp.ndarray:
    """(T, 2, B, H) time-major outputs -> (B, T, 2H), [forward, backward] in true time order."""
    fwd = jnp.transpose(ys[:, 0], (1, 0, 2))
    bwd = jnp.transpose(ys[::-1, 1], (1, 0, 2))
    return jnp.concatenate([fwd, bwd], axis=-1)


def _input_projection(x, input_kernel, input_bias):
    """One GEMM for every step, direction and gate: (B*T, D) @ (D, 2*3H) -> (T, 2, B, 3H)."""
    batch, steps, d_in = x.shape
    xi = (x.reshape(batch * steps, d_in) @ input_kernel.reshape(d_in, -1)).reshape(batch, steps, 2, -1)
    return _time_major(xi + input_bias)


def _recurrence(xi, recurrent_kernel, recurrent_bias, unroll, save: bool):
    """Run both directions over time. Returns the hidden states (T, 2, B, H) and, with `save`,
    what the backward pass needs: h_{t-1}, r, z, n and W_hn h_{t-1} + b_hn per step."""
    hidden = recurrent_kernel.shape[1]
    b_hn = recurrent_bias[:, None, :]

    def step(h, xt):
        gh = jnp.einsum("kbh,khg->kbg", h, recurrent_kernel)  # both directions, one batched matmul
        r = jax.nn.sigmoid(xt[..., :hidden] + gh[..., :hidden])
        z = jax.nn.sigmoid(xt[..., hidden : 2 * hidden] + gh[..., hidden : 2 * hidden])
        hn = gh[..., 2 * hidden :] + b_hn
        n = jnp.tanh(xt[..., 2 * hidden :] + r * hn)
        h_new = (1.0 - z) * n + z * h
        return h_new, ((h_new, h, r, z, n, hn) if save else h_new)

    h0 = jnp.zeros(xi.shape[1:3] + (hidden,), xi.dtype)
    _, out = jax.lax.scan(step, h0, xi, unroll=unroll)
    return out


def bigru_layer(x, input_kernel, input_bias, recurrent_kernel, recurrent_bias, unroll: int | bool = True):
    """One bidirectional layer: (B, T, D) -> (B, T, 2H) (autodiff backward pass)."""
    xi = _input_projection(x, input_kernel, input_bias)
    return _batch_major(_recurrence(xi, recurrent_kernel, recurrent_bias, unroll, save=False))


@functools.partial(jax.custom_vjp, nondiff_argnums=(5, 6))
def bigru_layer_vjp(x, input_kernel, input_bias, recurrent_kernel, recurrent_bias, unroll=True,
                    recompute=False):
    """`bigru_layer` with a hand-written backward pass (same values, same gradients).
    `recompute`: save only the hidden states and recompute the gates in the backward pass."""
    return bigru_layer(x, input_kernel, input_bias, recurrent_kernel, recurrent_bias, unroll)


def _layer_fwd(x, input_kernel, input_bias, recurrent_kernel, recurrent_bias, unroll, recompute):
    xi = _input_projection(x, input_kernel, input_bias)
    if recompute:
        hs = _recurrence(xi, recurrent_kernel, recurrent_bias, unroll, save=False)
        return _batch_major(hs), (x, input_kernel, recurrent_kernel, recurrent_bias, xi, hs)
    hs, h_prev, r, z, n, hn = _recurrence(xi, recurrent_kernel, recurrent_bias, unroll, save=True)
    return _batch_major(hs), (x, input_kernel, recurrent_kernel, h_prev, r, z, n, hn)


def _recompute_gates(xi, recurrent_kernel, recurrent_bias, hs):
    """r, z, n, hn of every step from the saved hidden states: h_{t-1} for all steps at once."""
    hidden = recurrent_kernel.shape[1]
    h_prev = jnp.concatenate([jnp.zeros_like(hs[:1]), hs[:-1]], axis=0)
    gh = jnp.einsum("tkbh,khg->tkbg", h_prev, recurrent_kernel)
    r = jax.nn.sigmoid(xi[..., :hidden] + gh[..., :hidden])
    z = jax.nn.sigmoid(xi[..., hidden : 2 * hidden] + gh[..., hidden : 2 * hidden])
    hn = gh[..., 2 * hidden :] + recurrent_bias[:, None, :]
    n = jnp.tanh(xi[..., 2 * hidden :] + r * hn)
    return h_prev, r, z, n, hn


def _layer_bwd(unroll, recompute, res, dy):
    if recompute:
        x, input_kernel, recurrent_kernel, recurrent_bias, xi, hs = res
        h_prev, r, z, n, hn = _recompute_gates(xi, recurrent_kernel, recurrent_bias, hs)
    else:
        x, input_kernel, recurrent_kernel, h_prev, r, z, n, hn = res
    hidden = recurrent_kernel.shape[1]
    batch, steps, d_in = x.shape
    # dy (B, T, 2H) -> time-major per direction, the same reindexing as the outputs got.
    dh_out = _time_major(dy.reshape(batch, steps, 2, hidden))
    wh_t = jnp.swapaxes(recurrent_kernel, 1, 2)  # (2, 3H, H)

    def step(dh_next, inputs):
        dh_o, hp, r_t, z_t, n_t, hn_t = inputs
        dh = dh_o + dh_next
        # h = (1 - z) n + z h_prev;  n = tanh(a_n), a_n = x_n + r hn;  r, z = sigmoid(.)
        da_n = dh * (1.0 - z_t) * (1.0 - n_t * n_t)
        da_r = da_n * hn_t * r_t * (1.0 - r_t)
        da_z = dh * (hp - n_t) * z_t * (1.0 - z_t)
        d_hn = da_n * r_t
        dxi = jnp.concatenate([da_r, da_z, da_n], axis=-1)
        dgh = jnp.concatenate([da_r, da_z, d_hn], axis=-1)
        dh_prev = dh * z_t + jnp.einsum("kbg,kgh->kbh", dgh, wh_t)
        return dh_prev, (dxi, dgh)

    dh0 = jnp.zeros_like(dh_out[0])
    _, (dxi, dgh) = jax.lax.scan(step, dh0, (dh_out, h_prev, r, z, n, hn), reverse=True, unroll=unroll)
    # Weight gradients of all steps at once: one contraction over (time, batch) each.
    d_recurrent_kernel = jnp.einsum("tkbh,tkbg->khg", h_prev, dgh)
    d_recurrent_bias = jnp.sum(dgh[..., 2 * hidden :], axis=(0, 2))
    dxi = _from_time_major(dxi)  # (B, T, 2, 3H) in true time order
    d_input_bias = jnp.sum(dxi, axis=(0, 1))
    dxi_flat = dxi.reshape(batch * steps, -1)
    x_flat = x.reshape(batch * steps, d_in)
    d_input_kernel = (x_flat.T @ dxi_flat).reshape(input_kernel.shape)
    dx = (dxi_flat @ input_kernel.reshape(d_in, -1).T).reshape(x.shape)
    return dx, d_input_kernel, d_input_bias, d_recurrent_kernel, d_recurrent_bias


bigru_layer_vjp.defvjp(_layer_fwd, _layer_bwd)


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
