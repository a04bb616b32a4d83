"""The fast BiGRU computes exactly the reference's function (flax nn.RNN over GRUCell): same
outputs and gradients once the reference's parameters are mapped onto the fast layout; its own
initialisation has GRUCell's statistics; it is a true bidirectional recurrence."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from opal_jax.errors import ConfigError
from opal_jax.nets.gru import BiGRU, BiGRUReference, count_params, reference_to_fast


def _rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30)


def _random_ref_params(key, hidden, num_layers, x):
    """Reference params with every leaf random (biases too, which init leaves at zero)."""
    params = jax.jit(BiGRUReference(hidden, num_layers).init)(key, x)
    leaves, tree = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(jax.random.fold_in(key, 1), len(leaves))
    leaves = [0.4 * jax.random.normal(k, leaf.shape) for k, leaf in zip(keys, leaves, strict=True)]
    return jax.tree_util.tree_unflatten(tree, leaves)


@pytest.mark.parametrize("hidden,num_layers,steps,unroll", [(5, 2, 6, True), (4, 1, 6, 4)])
def test_outputs_equal_reference(hidden, num_layers, steps, unroll):
    key = jax.random.key(hidden * 100 + num_layers)
    x = jax.random.normal(key, (3, steps, 4))
    ref_params = _random_ref_params(jax.random.fold_in(key, 2), hidden, num_layers, x)
    fast_params = reference_to_fast(ref_params, num_layers)
    y_ref = jax.jit(BiGRUReference(hidden, num_layers).apply)(ref_params, x)
    y_fast = jax.jit(BiGRU(hidden, num_layers, unroll=unroll).apply)(fast_params, x)
    y_plain = jax.jit(BiGRU(hidden, num_layers, unroll=unroll, custom_vjp=False).apply)(fast_params, x)
    np.testing.assert_array_equal(y_fast, y_plain)
    assert y_fast.shape == (3, steps, 2 * hidden)
    assert _rel(y_fast, y_ref) < 1e-5


_H, _L = 5, 2


@pytest.fixture(scope="module")
def reference_grads():
    """Reference gradients, computed once for every fast variant to be compared against."""
    key = jax.random.key(7)
    x = jax.random.normal(key, (4, 5, 3))
    target = jax.random.normal(jax.random.fold_in(key, 9), (4, 5, 2 * _H))
    ref_params = _random_ref_params(jax.random.fold_in(key, 3), _H, _L, x)

    def loss_ref(p, x):
        return jnp.sum((BiGRUReference(_H, _L).apply(p, x) - target) ** 2)

    g_ref, gx_ref = jax.jit(jax.grad(loss_ref, argnums=(0, 1)))(ref_params, x)
    return x, target, ref_params, g_ref, gx_ref


@pytest.mark.parametrize("custom_vjp,recompute", [(True, False), (True, True), (False, False)])
def test_gradients_equal_reference(reference_grads, custom_vjp, recompute):
    x, target, ref_params, g_ref, gx_ref = reference_grads
    model = BiGRU(_H, _L, custom_vjp=custom_vjp, recompute_gates=recompute)

    def loss_fast(p, x):
        return jnp.sum((model.apply(p, x) - target) ** 2)

    g_fast, gx_fast = jax.jit(jax.grad(loss_fast, argnums=(0, 1)))(reference_to_fast(ref_params, _L), x)
    # The parameter map is linear (stack/concat), so it carries gradients over as well.
    g_ref_mapped = reference_to_fast(g_ref, _L)
    for name, g in g_fast["params"].items():
        assert _rel(g, g_ref_mapped["params"][name]) < 1e-5, name
    assert _rel(gx_fast, gx_ref) < 1e-5


def test_backward_direction_sees_the_future():
    """In one layer, output at t=0 of the backward half depends on x at the last step; the
    forward half at t=0 does not (a swapped or unidirectional recurrence fails one of the two)."""
    hidden = 4
    x = jax.random.normal(jax.random.key(0), (2, 5, 3))
    model = BiGRU(hidden, 1)
    params = model.init(jax.random.key(1), x)
    x2 = x.at[:, -1].add(1.0)
    apply = jax.jit(model.apply)
    y, y2 = apply(params, x), apply(params, x2)
    np.testing.assert_array_equal(y[:, 0, :hidden], y2[:, 0, :hidden])
    assert np.abs(np.asarray(y[:, 0, hidden:] - y2[:, 0, hidden:])).max() > 1e-4


def test_init_matches_grucell_statistics():
    hidden, d_in = 64, 48
    params = jax.jit(BiGRU(hidden, 2).init)(jax.random.key(0), jnp.zeros((1, 3, d_in)))["params"]
    wi = np.asarray(params["layer_0_input_kernel"])
    wh = np.asarray(params["layer_1_recurrent_kernel"])
    assert wi.shape == (d_in, 2, 3 * hidden) and wh.shape == (2, hidden, 3 * hidden)
    # lecun normal: variance 1 / fan_in.
    assert abs(wi.var() * d_in - 1.0) < 0.1
    assert abs(np.asarray(params["layer_1_input_kernel"]).var() * 2 * hidden - 1.0) < 0.1
    # every (direction, gate) recurrent block is orthogonal and the blocks differ.
    blocks = [wh[d, :, g * hidden : (g + 1) * hidden] for d in range(2) for g in range(3)]
    for blk in blocks:
        np.testing.assert_allclose(blk.T @ blk, np.eye(hidden), atol=1e-4)
    assert np.abs(blocks[0] - blocks[1]).max() > 0.1
    assert not np.any(params["layer_0_input_bias"]) and not np.any(params["layer_0_recurrent_bias"])
    n = sum(v.size for v in jax.tree_util.tree_leaves(params))
    assert n == count_params(hidden, 2, d_in)
    ref = jax.eval_shape(BiGRUReference(hidden, 2).init, jax.random.key(0), jnp.zeros((1, 3, d_in)))
    assert n == sum(v.size for v in jax.tree_util.tree_leaves(ref))


def test_leading_batch_axes_like_reference():
    """Any number of leading batch axes (none included), as flax's nn.RNN accepts."""
    x = jax.random.normal(jax.random.key(5), (2, 3, 4, 3))
    ref_params = _random_ref_params(jax.random.key(6), 4, 1, x)
    fast_params = reference_to_fast(ref_params, 1)
    ref, fast = jax.jit(BiGRUReference(4, 1).apply), jax.jit(BiGRU(4, 1).apply)
    for xs in (x, x[0, 0]):
        y = fast(fast_params, xs)
        assert y.shape == xs.shape[:-1] + (8,)
        assert _rel(y, ref(ref_params, xs)) < 1e-5


def test_bad_input_raises():
    with pytest.raises(ConfigError, match="time, features"):
        BiGRU(4).init(jax.random.key(0), jnp.zeros((3,)))
