"""`ensemble_min`: the pessimistic minimum over a Q ensemble, with known values and gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from opal_jax.nets.critics import QEnsemble, ensemble_min


def test_values_and_gradient_match_jnp_min_where_members_differ():
    q = jnp.array([[1.0, 5.0, -2.0], [3.0, 2.0, -1.0]])
    np.testing.assert_array_equal(ensemble_min(q), [1.0, 2.0, -2.0])
    g = jax.grad(lambda x: jnp.sum(ensemble_min(x) * jnp.array([1.0, 2.0, 3.0])))(q)
    np.testing.assert_array_equal(g, [[1.0, 0.0, 3.0], [0.0, 2.0, 0.0]])  # all to the smaller member
    np.testing.assert_array_equal(g, jax.grad(lambda x: jnp.sum(jnp.min(x, axis=0) * jnp.array([1.0, 2.0, 3.0])))(q))


def test_a_tie_splits_the_gradient_and_three_members_work():
    g = jax.grad(lambda x: jnp.sum(ensemble_min(x)))(jnp.array([[2.0], [2.0]]))
    np.testing.assert_array_equal(g, [[0.5], [0.5]])  # as jnp.min's gradient at a tie of two
    q3 = jnp.array([[4.0, 0.0], [1.0, 7.0], [2.0, 3.0]])
    np.testing.assert_array_equal(ensemble_min(q3), [1.0, 0.0])
    g3 = jax.grad(lambda x: jnp.sum(ensemble_min(x)))(q3)
    np.testing.assert_array_equal(g3, [[0.0, 1.0], [1.0, 0.0], [0.0, 0.0]])
    # three tied members: pairwise, the split is 1/4, 1/4, 1/2 (the docstring says so)
    g_tie3 = jax.grad(lambda x: jnp.sum(ensemble_min(x)))(jnp.full((3, 1), 2.0))
    np.testing.assert_array_equal(g_tie3.ravel(), [0.25, 0.25, 0.5])


def test_on_a_q_ensembles_output():
    net = QEnsemble(hidden=(8,), num_qs=2)
    obs, act = jnp.ones((5, 3)), jnp.zeros((5, 2))
    params = net.init(jax.random.PRNGKey(0), obs, act)
    q = net.apply(params, obs, act)
    assert q.shape == (2, 5)
    np.testing.assert_array_equal(ensemble_min(q), jnp.min(q, axis=0))
