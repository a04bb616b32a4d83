"""experiments/cpu/latent_stats.py against the encoder and prior called by hand."""

import json

import jax
import numpy as np
import pytest

from experiments.cpu import latent_stats as L
from opal_jax.agents.opal import OPALConfig, init_params
from opal_jax.data.dataset import Dataset
from opal_jax.data.windows import all_windows, window_starts
from opal_jax.errors import ConfigError
from opal_jax.primitives import Primitives
from tests.envs.ant_data import flipping_ant_dataset


def test_latent_stats_match_the_encoder_on_every_window(tmp_path):
    rng = np.random.default_rng(0)
    eps = [{"observations": rng.normal(size=(30, 4)).astype(np.float32),
            "actions": rng.uniform(-1, 1, (30, 2)).astype(np.float32), "rewards": np.zeros(30, np.float32),
            "terminals": np.zeros(30, bool), "timeouts": np.arange(30) == 29} for _ in range(3)]
    ds = Dataset.from_episodes(eps)
    cfg = OPALConfig(obs_dim=4, act_dim=2, c=5, latent_dim=3, hidden=8, gru_layers=1)
    prim = Primitives(params=init_params(jax.random.key(0), cfg), config=cfg)
    out = L.latent_stats(prim, ds, num_windows=10**6, chunk=7)  # more than there are: all of them, in chunks
    w = all_windows(ds, 5)
    mu, log_std = prim.encode(w.observations, w.actions)
    mu, sd = np.asarray(mu), np.exp(np.asarray(log_std))
    assert out["windows"] == window_starts(ds, 5).size == mu.shape[0]
    np.testing.assert_allclose(out["posterior_mean_mean"], mu.mean(0), atol=1e-3)
    np.testing.assert_allclose(out["posterior_mean_std"], mu.std(0), atol=1e-3)
    np.testing.assert_allclose(out["posterior_std_mean"], sd.mean(0), atol=1e-3)
    q = [out[f"abs_posterior_mean_q{x}"] for x in ("0.5", "0.9", "0.99", "0.999")]
    assert np.all(np.diff(np.asarray(q), axis=0) >= 0)  # quantiles rise with q, per dimension
    np.testing.assert_allclose(out["abs_posterior_mean_q0.9"], np.quantile(np.abs(mu), 0.9, axis=0), atol=1e-3)
    assert len(out["prior_std_mean"]) == 3
    # the command line: the same numbers, written as JSON
    from opal_jax.data.writers import write_d4rl

    write_d4rl(ds, str(tmp_path / "d.hdf5"))
    prim.save(str(tmp_path / "prim"))
    assert L.main([str(tmp_path / "prim"), str(tmp_path / "d.hdf5"), "--windows", "1000", "--out", str(tmp_path / "s.json")]) == 0
    assert json.load(open(tmp_path / "s.json")) == json.loads(json.dumps(out))


def test_by_flips_splits_the_windows_at_each_episodes_first_flip():
    rng = np.random.default_rng(1)
    # episode 1 (rows 20-39) turns over at row 25, and back at row 28 for a step: still after the first flip
    ds = flipping_ant_dataset(actions=rng.uniform(-1, 1, (40, 8)).astype(np.float32), upright_again=(28,))
    cfg = OPALConfig(obs_dim=29, act_dim=8, c=5, latent_dim=3, hidden=8, gru_layers=1)
    prim = Primitives(params=init_params(jax.random.key(0), cfg), config=cfg)
    out = L.latent_stats(prim, ds, num_windows=10**6, chunk=7, by_flips=True, beyond=0.0)
    # 16 windows per episode; episode 1's starts 21..24 run into row 25, 25..35 start after it
    split = out["by_flips"]
    assert [split[k]["windows"] for k in ("upright", "into_flip", "after_flip")] == [17, 4, 11]
    assert split["after_flip"]["fraction_abs_beyond_0"] == 1.0  # every |mu| > 0
    assert split["after_flip"]["share_of_all_abs_beyond_0"] == round(11 / 32, 4)
    w = all_windows(ds, 5)
    mu = np.asarray(prim.encode(w.observations, w.actions)[0])
    into = (window_starts(ds, 5) + 4 >= 25) & (window_starts(ds, 5) < 25)
    np.testing.assert_allclose(split["into_flip"]["abs_posterior_mean_q0.999_all_dims"],
                               np.quantile(np.abs(mu[into]), 0.999), atol=1e-3)
    with pytest.raises(ConfigError, match="AntMaze"):
        L.latent_stats(prim, Dataset.from_arrays(ds.observations[:, :4], np.zeros((40, 8), np.float32)), by_flips=True)
