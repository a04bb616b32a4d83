"""The plots' numeric helpers on known answers, and the closed-loop rollout on a toy env."""

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from opal_jax import primitives as P
from opal_jax.agents import opal
from opal_jax.data import WindowBatch
from opal_jax.viz import pca_2d
from opal_jax.viz.primitives import decoded_actions, displacement_angle, plot_decoded_rollouts, rollout_in_env


def test_pca_recovers_the_dominant_axes():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2000, 3)) * np.array([5.0, 1.0, 0.1])
    proj, var = pca_2d(x @ np.linalg.qr(rng.normal(size=(3, 3)))[0])
    assert var[0] > 0.9 and var[1] < 0.1
    np.testing.assert_allclose(np.abs(proj[:, 0]).std(), np.abs(x[:, 0]).std(), rtol=0.05)


def test_displacement_angle():
    obs = np.zeros((3, 2, 2), np.float32)
    nxt = np.asarray([[1.0, 0.0], [0.0, 2.0], [-1.0, -1.0]], np.float32)

    @struct.dataclass
    class W:
        observations: np.ndarray
        next_observation: np.ndarray

    np.testing.assert_allclose(displacement_angle(W(obs, nxt)), [0.0, np.pi / 2, -3 * np.pi / 4], atol=1e-6)


@struct.dataclass
class _PointState:
    obs: jax.Array


class _PointEnv:
    """xy += action: the closed-loop rollout must equal the start plus the decoded actions."""

    def reset(self, key):
        return _PointState(obs=jnp.asarray([1.0, -2.0]))

    def step(self, state, action):
        return _PointState(obs=state.obs + action)


def test_rollout_in_env_integrates_decoded_actions(tmp_path):
    cfg = opal.OPALConfig(obs_dim=2, act_dim=2, c=3, latent_dim=4, hidden=8, gru_layers=1)
    prim = P.Primitives(params=opal.init_params(jax.random.key(0), cfg), config=cfg)
    z = jax.random.normal(jax.random.key(1), (5, 4))
    xy = rollout_in_env(prim, _PointEnv(), z, jax.random.key(2), num_primitives=2)
    assert xy.shape == (5, 7, 2)
    np.testing.assert_allclose(xy[:, 0], np.tile([1.0, -2.0], (5, 1)))
    steps = np.diff(xy, axis=1)
    expect = np.asarray(jax.vmap(lambda s, zz: P.decode(prim, s, zz))(jnp.asarray(xy[:, 1]), z))
    np.testing.assert_allclose(steps[:, 1], expect, atol=1e-6)
    acts = decoded_actions(prim, jnp.asarray([1.0, -2.0]), z)
    assert acts.shape == (5, 3, 2)
    np.testing.assert_allclose(acts[:, 0], steps[:, 0], atol=1e-6)  # same state, same z
    windows = WindowBatch(observations=jnp.zeros((2, 3, 2)), actions=jnp.zeros((2, 3, 2)), rewards=jnp.zeros((2, 3)),
                          terminals=jnp.zeros((2, 3), bool), mask=jnp.ones((2, 3)), next_observation=jnp.zeros((2, 2)))
    for env in (None, _PointEnv()):
        path = plot_decoded_rollouts(prim, windows, str(tmp_path / f"r{env is None}.png"),
                                     key=jax.random.key(3), env=env, num_latents=4)
        assert (tmp_path / f"r{env is None}.png").stat().st_size > 1000, path
