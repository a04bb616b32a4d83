"""The ant controller's input features and weight files (no MJX compile: fast)."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from opal_jax.agents import ppo
from opal_jax.envs import expert
from opal_jax.errors import ConfigError


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _random_obs(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    qpos = np.r_[rng.uniform(-5, 5, 2), 0.6, q, rng.uniform(-1, 1, 8)]
    return np.r_[qpos, rng.normal(size=14)].astype(np.float64)


def test_features_are_invariant_to_rotating_and_shifting_the_world():
    rng = np.random.default_rng(0)
    for _ in range(20):
        obs, wp = _random_obs(rng), rng.uniform(-5, 5, 2)
        phi, shift = rng.uniform(0, 2 * np.pi), rng.uniform(-3, 3, 2)
        c, s = np.cos(phi), np.sin(phi)
        rot = np.array([[c, -s], [s, c]])
        obs2 = obs.copy()
        obs2[:2] = rot @ obs[:2] + shift
        obs2[3:7] = _quat_mul(np.array([np.cos(phi / 2), 0, 0, np.sin(phi / 2)]), obs[3:7])
        obs2[15:17] = rot @ obs[15:17]  # world-frame linear velocity turns; body-frame angular does not
        wp2 = rot @ wp + shift
        f1 = np.asarray(expert.controller_features(jnp.asarray(obs), jnp.asarray(wp)))
        f2 = np.asarray(expert.controller_features(jnp.asarray(obs2), jnp.asarray(wp2)))
        assert f1.shape == (expert.FEATURE_SIZE,)
        np.testing.assert_allclose(f1, f2, atol=1e-4)


def test_target_vector_in_heading_frame_and_clipped():
    obs = np.zeros(29, np.float32)
    obs[3] = 1.0  # identity orientation: heading +x
    f = np.asarray(expert.controller_features(jnp.asarray(obs), jnp.array([0.0, 2.0])))
    np.testing.assert_allclose(f[-2:], [0.0, 2.0], atol=1e-6)
    f = np.asarray(expert.controller_features(jnp.asarray(obs), jnp.array([30.0, 0.0])))
    np.testing.assert_allclose(f[-2:], [expert.MAX_TARGET, 0.0], atol=1e-5)
    # yawed by +90 degrees: a waypoint straight ahead (+y in the world) is +x in the heading frame
    obs[3:7] = [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]
    f = np.asarray(expert.controller_features(jnp.asarray(obs), jnp.array([0.0, 2.0])))
    np.testing.assert_allclose(f[-2:], [2.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(f[1:5], [1, 0, 0, 0], atol=1e-6)  # the yaw is taken out


def test_controller_save_load_round_trip(tmp_path):
    hidden = (16, 8)
    net = ppo.GaussianPolicy(8, hidden, 0.0)
    params = net.init(jax.random.PRNGKey(3), jnp.zeros((1, expert.FEATURE_SIZE)))
    stats = ppo.RunningStats(jnp.arange(29.0), jnp.full(29, 2.0), jnp.asarray(7.0))
    path = str(tmp_path / "c.msgpack")
    expert.save_controller(path, params, stats, hidden)
    ctrl, loaded = expert.load_controller("medium", path=path)
    assert ctrl.hidden_sizes == hidden
    obs = jnp.asarray(_random_obs(np.random.default_rng(1)), jnp.float32)
    a1 = ctrl(loaded, obs, jnp.array([1.0, 2.0]), jax.random.PRNGKey(0))
    a2 = expert.Controller(hidden)((params, stats), obs, jnp.array([1.0, 2.0]), jax.random.PRNGKey(0))
    assert a1.shape == (8,) and np.all(np.abs(np.asarray(a1)) <= 1.0)
    np.testing.assert_allclose(np.asarray(a1), np.asarray(a2), rtol=1e-6)


def test_missing_weights_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="make expert"):
        expert.load_controller(path=str(tmp_path / "none.msgpack"))


def test_eval_only_flag_parses_and_reads_the_weights(tmp_path):
    cfg = expert._parse(["--eval-only", "--eval-maze", "umaze,large", "--weights", str(tmp_path / "none.msgpack")])
    assert cfg.eval_only is True and cfg.eval_maze == "umaze,large"
    assert expert._parse([]).eval_only is False
    with pytest.raises(ConfigError, match="make expert"):  # eval-only loads --weights, trains nothing
        expert.main(["--eval-only", "--weights", str(tmp_path / "none.msgpack"), "--out", str(tmp_path / "o")])


def test_integrator_flag_reaches_the_maze_model(monkeypatch):
    import mujoco

    assert expert._parse([]).integrator == "Euler" and expert._parse(["--integrator", "RK4"]).integrator == "RK4"
    with pytest.raises(ConfigError, match="choose one of"):
        expert._parse(["--integrator", "rk4"])
    # make_maze_evaluator hands its env to eval.make_evaluator: capture it instead of compiling a rollout
    monkeypatch.setattr("opal_jax.envs.eval.make_evaluator", lambda env, *a, **k: env)
    ctrl = expert.Controller((8,))
    env = expert.make_maze_evaluator("umaze", ctrl, 2, 5, expert.antmaze.PhysicsConfig(integrator="RK4"))
    assert env.mj_model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    env = expert.make_maze_evaluator("umaze", ctrl, 2, 5)
    assert env.mj_model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER


def test_committed_weights_load_through_the_registry():
    from opal_jax.envs.registry import make_controller

    ctrl, params = make_controller("antmaze-medium-diverse")
    assert isinstance(ctrl, expert.Controller)
    obs = jnp.asarray(_random_obs(np.random.default_rng(2)), jnp.float32)
    a = np.asarray(ctrl(params, obs, obs[:2] + jnp.array([3.0, 0.0]), jax.random.PRNGKey(0)))
    assert a.shape == (8,) and np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1.0)


def test_resume_warns_when_the_checkpoint_ran_under_another_integrator(tmp_path):
    """`expert --resume` reads the integrator from ckpt.json beside the checkpoint (written with
    every save) and warns when it differs from --integrator, or when it is not recorded."""
    import json

    ckpt = tmp_path / "ckpt.msgpack"
    ckpt.write_bytes(b"")
    assert "records no integrator" in expert.resume_warning(str(ckpt), "RK4")
    (tmp_path / "ckpt.json").write_text(json.dumps({"integrator": "Euler", "update": 40}))
    assert expert.resume_warning(str(ckpt), "Euler") is None
    message = expert.resume_warning(str(ckpt), "RK4")
    assert "trained under Euler" in message and "under RK4" in message


def test_training_leaves_the_committed_controller_alone_unless_installed(tmp_path):
    """A trial `make expert` writes into its run directory only; `--install` (or explicit
    --weights / --results) adds the other destinations, each once."""
    out = str(tmp_path / "run")
    weights, results = expert.output_paths(expert._parse(["--out", out]))
    assert weights == [os.path.join(out, "ant_controller.msgpack")]
    assert results == [os.path.join(out, "ant_controller.json")]
    weights, results = expert.output_paths(expert._parse(["--out", out, "--install"]))
    assert weights == [os.path.join(out, "ant_controller.msgpack"), expert.WEIGHTS]
    assert results == [os.path.join(out, "ant_controller.json"), expert.RESULTS]
    extra = str(tmp_path / "w.msgpack")
    weights, _ = expert.output_paths(expert._parse(["--out", out, "--weights", extra,
                                                    "--results", os.path.join(out, "ant_controller.json")]))
    assert weights == [os.path.join(out, "ant_controller.msgpack"), extra]
    assert expert.output_paths(expert._parse(["--out", out, "--results", os.path.join(out, "ant_controller.json")]))[1] \
        == [os.path.join(out, "ant_controller.json")]
    with pytest.raises(ConfigError, match="--install"):
        expert._parse(["--eval-only", "--install"])
