"""A tiny learner with a known answer for testing the trainer: SGD on least squares
y = X w*, with minibatches sampled from `data` using the step key."""

import jax
import jax.numpy as jnp
from flax import struct

TRACES = {"step": 0}


@struct.dataclass
class ToyState:
    w: jax.Array
    lr: jax.Array
    step: jax.Array


def make_data(n=256, d=3, seed=0):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    x = jax.random.normal(k1, (n, d))
    w_true = jnp.arange(1.0, d + 1.0)
    return {"x": x, "y": x @ w_true + 0.01 * jax.random.normal(k2, (n,))}, w_true


def init_fn(key, lr=0.05):
    return ToyState(w=jax.random.normal(key, (3,)), lr=jnp.asarray(lr, jnp.float32), step=jnp.int32(0))


def init_with_hparams(key, hp):
    return init_fn(key, hp["lr"])


def step_fn(state, data, key):
    TRACES["step"] += 1  # runs once per trace, not per step
    idx = jax.random.randint(key, (16,), 0, data["x"].shape[0])
    x, y = data["x"][idx], data["y"][idx]

    def loss(w):
        return jnp.mean((x @ w - y) ** 2)

    value, grad = jax.value_and_grad(loss)(state.w)
    return state.replace(w=state.w - state.lr * grad, step=state.step + 1), {"loss": value}
