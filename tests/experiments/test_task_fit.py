"""experiments/cpu/task_fit.py: its errors against numbers computed by hand, and a task policy that
learns a z that is a function of the state."""

import jax
import numpy as np
import pytest

from experiments.cpu import task_fit as T
from opal_jax.agents.opal import OPALConfig, init_params
from opal_jax.primitives import Primitives, decode_mode, prior


def _prim():
    cfg = OPALConfig(obs_dim=3, act_dim=2, c=4, latent_dim=2, hidden=8, gru_layers=1)
    return Primitives(params=init_params(jax.random.key(0), cfg), config=cfg)


def _set(rng, n, prim):
    obs = rng.normal(size=(n, 4, 3)).astype(np.float32)
    # z a fixed linear function of the first state: learnable, so the task policy must beat the
    # constant on held-out windows
    z = (obs[:, 0, :2] * np.array([1.5, -2.0], np.float32)).astype(np.float32)
    act = np.asarray(decode_mode(prim, obs, np.broadcast_to(z[:, None], (n, 4, 2))))
    return {"obs": obs, "act": act, "z": z}


@pytest.mark.parametrize("from_prior", [False, True])
def test_fit_report_errors_by_hand_and_a_learnable_z(from_prior):
    prim, rng = _prim(), np.random.default_rng(0)
    train, test = _set(rng, 400, prim), _set(rng, 200, prim)
    out = T.fit_report(prim, train, test, seeds=(0, 1), steps=1000, hidden=(32, 32), lr=3e-3, batch_size=64,
                       from_prior=from_prior)
    assert out["task_init"] == ("prior" if from_prior else "random")
    for name, d in (("train", train), ("test", test)):
        r = out[name]
        const = np.sqrt(np.mean((d["z"] - train["z"].mean(0)) ** 2))
        assert abs(r["z_rmse"]["label_mean"] - const) < 1e-3
        pm = np.asarray(prior(prim, d["obs"][:, 0])[0])
        assert abs(r["z_rmse"]["prior_mean"] - np.sqrt(np.mean((pm - d["z"]) ** 2))) < 1e-3
        # the actions were decoded from the encoder-free labels themselves: zero error with them
        assert r["action_rmse"]["encoder_z"] < 1e-5
        assert len(r["z_rmse"]["task_policy"]) == 2 and len(r["z_rmse_per_dim"]["task_policy"]) == 2
        # a linear z is learnt: far below the constant's error on unseen windows too (the prior's
        # net here is 8 wide, the fresh MLP 32: it fits less closely)
        assert max(r["z_rmse"]["task_policy"]) < (0.3 if from_prior else 0.1) * r["z_rmse"]["label_mean"]
        if name == "train":  # each training window is its own nearest one
            assert r["z_rmse"]["nearest_demo"] == 0.0
    assert out["windows"] == {"train": 400, "test": 200}


def test_nearest_labels_scale_each_dimension_by_its_training_std():
    s0 = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 1.0]])  # std 1.89 in x, 0.47 in y
    z = np.array([[1.0], [2.0], [3.0]])
    # (3, 0.9) lies nearest (4, 0) raw (1.35 against 3.00), but scaled by the stds nearest
    # (0, 1) (1.60 against 1.98): the third row's z
    got = T.nearest_labels(s0, z, np.array([[3.0, 0.9], [0.1, 0.1], [3.9, 0.1]]))
    np.testing.assert_array_equal(got[:, 0], [3.0, 1.0, 2.0])
    const = np.array([[1.0, 5.0], [2.0, 5.0]])  # a constant dimension counts as scale 1
    np.testing.assert_array_equal(T.nearest_labels(const, z[:2], np.array([[1.9, 5.0]]))[:, 0], [2.0])


def test_labelled_uses_the_encoder_mean():
    prim = _prim()
    rng = np.random.default_rng(1)

    class W:
        observations = rng.normal(size=(5, 4, 3)).astype(np.float32)
        actions = rng.uniform(-1, 1, (5, 4, 2)).astype(np.float32)

    d = T.labelled(prim, W)
    np.testing.assert_allclose(d["z"], np.asarray(prim.encode(W.observations, W.actions)[0]), atol=1e-5)
    assert d["obs"].shape == (5, 4, 3) and d["act"].shape == (5, 4, 2) and d["z"].shape == (5, 2)


@pytest.mark.parametrize("flags", [["--steps", "0"], ["--num-train", "0"], ["--num-test", "-1"],
                                   ["--demo-noise", "-0.1"], ["--lr", "nan"]])
def test_bad_cli_values_are_config_errors_before_any_work(flags):
    from opal_jax.errors import ConfigError

    with pytest.raises(ConfigError, match=flags[0]):
        T.main(["no/such/primitives"] + flags)
