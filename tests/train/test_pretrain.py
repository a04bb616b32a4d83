"""`pretrain` end to end on a tiny file, as a user types it: CLI run, outputs, resume,
Primitives save/load, and the Python API."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from opal_jax import primitives as P
from opal_jax.data import Dataset, all_windows
from opal_jax.errors import CheckpointError, ConfigError
from opal_jax.train import pretrain as pt
from opal_jax.train.logging import read_csv
from tests.envs.ant_data import flipping_ant_dataset

TINY = ["--c", "3", "--hidden", "16", "--latent-dim", "4", "--batch-size", "8", "--log-every", "5",
        "--eval-every", "5", "--checkpoint-every", "5", "--no-progress"]


def _write_npz(path, n_ep=8, length=10, seed=0):
    rng = np.random.default_rng(seed)
    obs = np.cumsum(rng.normal(size=(n_ep * length, 3)), 0).astype(np.float32)
    act = np.clip(rng.normal(scale=0.6, size=(n_ep * length, 2)), -1, 1).astype(np.float32)
    timeouts = np.zeros(n_ep * length, bool)
    timeouts[length - 1::length] = True
    np.savez(path, observations=obs, actions=act, rewards=np.zeros(len(obs), np.float32),
             terminals=np.zeros(len(obs), bool), timeouts=timeouts)
    return path


def test_cli_writes_primitives_logs_plots_and_resumes(tmp_path, capsys):
    data = _write_npz(str(tmp_path / "tiny.npz"))
    run = str(tmp_path / "run")
    assert pt.main(["--dataset", data, "--seeds", "0,1", "--num-updates", "10", "--run-dir", run] + TINY) == 0
    out = capsys.readouterr().out
    assert "seed 0: primitives saved to" in out and "seed 1:" in out
    for name in ("summary.json", "opal_config.json", "pretrain.csv", "pretrain_eval.csv",
                 "latents_seed_0.png", "decoded_seed_1.png", "primitives/seed_1/params.msgpack"):
        assert os.path.exists(os.path.join(run, name)), name
    summary = json.load(open(os.path.join(run, "summary.json")))
    assert [r["seed"] for r in summary["runs"]] == [0, 1]
    assert all(np.isfinite(r["val_nll"]) and r["val_kl"] >= 0 for r in summary["runs"])
    prim0 = P.Primitives.load(os.path.join(run, "primitives", "seed_0"))
    assert prim0.config.hidden == 16 and prim0.config.c == 3 and prim0.config.gru_layers == 1

    # rerun with more updates: resumes at step 10, logs continue without duplicates
    assert pt.main(["--dataset", data, "--seeds", "0,1", "--num-updates", "20", "--run-dir", run] + TINY) == 0
    steps = [r["step"] for r in read_csv(os.path.join(run, "pretrain.csv")) if r["run"] == 0]
    assert steps == [5, 10, 15, 20]
    prim0b = P.Primitives.load(os.path.join(run, "primitives", "seed_0"))
    moved = jax.tree.map(lambda a, b: not np.array_equal(a, b), prim0.params, prim0b.params)
    assert any(jax.tree.leaves(moved))


def test_python_api_and_primitives_functions(tmp_path):
    rng = np.random.default_rng(1)
    ds = Dataset.from_episodes([{"observations": rng.normal(size=(9, 3)).astype(np.float32),
                                 "actions": rng.uniform(-2, 2, size=(9, 2)).astype(np.float32)}
                                for _ in range(5)])
    prim = pt.pretrain(ds, pt.PretrainConfig(c=3, hidden=16, latent_dim=4, batch_size=8, log_every=5,
                                             progress=False), num_updates=5, val_fraction=0.0)
    assert isinstance(prim, P.Primitives)
    # actions outside [-1, 1] and no declared bounds: the decoder is bounded by the data range
    assert prim.config.action_low == pytest.approx(tuple(ds.actions.min(0)))
    w = jax.tree.map(jnp.asarray, all_windows(ds, 3))
    z = P.encode(prim, w.observations, w.actions, w.mask)
    mu, log_std = prim.encode(w.observations, w.actions, w.mask)
    np.testing.assert_array_equal(np.asarray(z), np.asarray(mu))
    zs = P.encode(prim, w.observations, w.actions, w.mask, key=jax.random.key(0))
    assert zs.shape == z.shape and not np.allclose(zs, z)
    a = P.decode(prim, w.observations[:, 0], z)
    assert a.shape == (z.shape[0], 2)
    assert np.all(np.asarray(a) >= ds.actions.min(0) - 1e-6) and np.all(np.asarray(a) <= ds.actions.max(0) + 1e-6)
    np.testing.assert_allclose(np.asarray(prim.decode_fn(prim.decoder_params, w.observations[:, 0], z)), np.asarray(a))
    sampled = P.decode(prim, w.observations[:, 0], z, key=jax.random.key(1))
    assert not np.allclose(sampled, a)  # a key samples pi(a | s, z) ...
    mode = P.decode_mode(prim, w.observations[:, 0], z, jax.random.key(1))
    np.testing.assert_array_equal(np.asarray(mode), np.asarray(a))  # ... decode_mode ignores it
    pm, pls = P.prior(prim, w.observations[:, 0])
    assert pm.shape == z.shape and np.all(np.isfinite(np.asarray(pls)))
    path = prim.save(str(tmp_path / "prim"))
    back = P.Primitives.load(path)
    assert back.config == prim.config
    np.testing.assert_array_equal(np.asarray(P.encode(back, w.observations, w.actions, w.mask)), np.asarray(z))
    with pytest.raises(CheckpointError):
        P.Primitives.load(str(tmp_path / "nothing"))
    with pytest.raises(ConfigError):
        pt.pretrain(ds, pt.PretrainConfig(), no_such_option=1)
    # the fingerprint: the same from memory, from the files and after loading; another weight changes it
    fp = prim.fingerprint()
    assert P.Primitives.file_fingerprint(path) == fp == back.fingerprint()
    nudged = prim.replace(params=jax.tree.map(lambda x: x, prim.params))
    nudged.params["prior"] = jax.tree.map(lambda x: x + 1e-6, nudged.params["prior"])
    assert nudged.fingerprint() != fp
    # a cut-short or overwritten file is a CheckpointError that names it, from both readers
    with open(os.path.join(path, "params.msgpack"), "rb") as f:
        blob = f.read()
    for bad in (blob[: len(blob) // 2], b"\x01"):
        with open(os.path.join(path, "params.msgpack"), "wb") as f:
            f.write(bad)
        for read in (P.Primitives.file_fingerprint, P.Primitives.load):
            with pytest.raises(CheckpointError, match="params.msgpack"):
                read(path)
    with open(os.path.join(path, "config.json"), "a") as f:
        f.write("}")
    with pytest.raises(CheckpointError, match="config.json is not valid JSON"):
        P.Primitives.load_config(path)
    os.remove(os.path.join(path, "params.msgpack"))
    with pytest.raises(CheckpointError, match="params.msgpack"):
        P.Primitives.file_fingerprint(path)


def test_time_limit_saves_primitives_so_far_and_resumes(tmp_path):
    data = _write_npz(str(tmp_path / "tiny.npz"))
    run = str(tmp_path / "run")
    # a budget no chunk fits in: one chunk runs, then it stops, checkpoints and saves
    assert pt.main(["--dataset", data, "--num-updates", "30", "--run-dir", run, "--time-limit", "1e-6"] + TINY) == 0
    summary = json.load(open(os.path.join(run, "summary.json")))
    assert summary["steps_done"] == 5 and summary["num_updates"] == 30
    assert os.path.exists(os.path.join(run, "primitives", "seed_0", "params.msgpack"))
    # the same command without a limit resumes at step 5 and finishes
    assert pt.main(["--dataset", data, "--num-updates", "30", "--run-dir", run] + TINY) == 0
    assert json.load(open(os.path.join(run, "summary.json")))["steps_done"] == 30
    steps = [r["step"] for r in read_csv(os.path.join(run, "pretrain.csv")) if r["run"] == 0]
    assert steps == [5, 10, 15, 20, 25, 30]


def test_init_from_starts_every_seed_at_the_saved_weights(tmp_path):
    data = _write_npz(str(tmp_path / "tiny.npz"))
    first = str(tmp_path / "first")
    assert pt.main(["--dataset", data, "--num-updates", "10", "--run-dir", first] + TINY) == 0
    saved = os.path.join(first, "primitives", "seed_0")
    start = P.Primitives.load(saved)
    # lr 0: Adam moves nothing, so both seeds end exactly at the weights they started from (the
    # sizes of TINY's two-seed CLI run: in one process its compiled chunk serves)
    out = pt.pretrain(data, num_updates=5, lr=0.0, seeds=(3, 4), init_from=saved, c=3, hidden=16, latent_dim=4,
                      batch_size=8, log_every=5, progress=False)
    for prim in out:
        jax.tree.map(np.testing.assert_array_equal, start.params, prim.params)
    # training on from them: the held-out NLL continues from the saved run's (10 updates), below
    # where that run stood after its first 5 updates from random weights
    cont = str(tmp_path / "cont")
    assert pt.main(["--dataset", data, "--num-updates", "5", "--run-dir", cont, "--init-from", saved] + TINY) == 0
    first_at_5 = next(r["eval/val_nll"] for r in read_csv(os.path.join(first, "pretrain_eval.csv")) if r["step"] == 5)
    assert json.load(open(os.path.join(cont, "summary.json")))["runs"][0]["val_nll"] < first_at_5
    assert json.load(open(os.path.join(cont, "opal_config.json")))["pretrain"]["init_from"] == saved
    # other networks: refused, with the differing field named
    with pytest.raises(ConfigError, match="hidden"):
        pt.pretrain(data, num_updates=5, init_from=saved, c=3, hidden=32, latent_dim=4, batch_size=8,
                    progress=False, val_fraction=0.0)


def test_decoder_size_flags_reach_the_saved_primitives_and_old_files_load_as_the_paper_decoder(tmp_path):
    data = _write_npz(str(tmp_path / "tiny.npz"))
    run = str(tmp_path / "run")
    assert pt.main(["--dataset", data, "--num-updates", "5", "--run-dir", run, "--decoder-hidden", "24",
                    "--decoder-layers", "3", "--no-plots"] + TINY) == 0
    prim = P.Primitives.load(os.path.join(run, "primitives", "seed_0"))
    assert (prim.config.hidden, prim.config.decoder_hidden, prim.config.decoder_layers) == (16, 24, 3)
    assert prim.params["decoder"]["trunk"]["hidden_2"]["kernel"].shape == (24, 24)
    obs = jnp.zeros((4, 3))
    assert P.decode(prim, obs, jnp.zeros((4, 4))).shape == (4, 2)
    # a file from before these fields (no decoder_* keys) is the paper's 2 x H decoder (trained
    # as TINY's one-seed CLI runs: in one process their compiled chunk serves)
    plain = pt.pretrain(data, num_updates=5, c=3, hidden=16, latent_dim=4, batch_size=8, log_every=5,
                        progress=False)
    path = plain.save(str(tmp_path / "old"))
    meta = json.load(open(os.path.join(path, "config.json")))
    for k in ("decoder_hidden", "decoder_layers"):
        del meta["config"][k]
    json.dump(meta, open(os.path.join(path, "config.json"), "w"))
    old = P.Primitives.load(path)
    assert (old.config.decoder_hidden, old.config.decoder_layers) == (None, 2)
    np.testing.assert_array_equal(np.asarray(P.decode(old, obs, jnp.ones((4, 4)))),
                                  np.asarray(P.decode(plain, obs, jnp.ones((4, 4)))))
    with pytest.raises(ConfigError, match="decoder_layers"):  # other networks than the saved ones
        pt.pretrain(data, num_updates=5, init_from=path, c=3, hidden=16, latent_dim=4, batch_size=8,
                    log_every=5, decoder_layers=3, progress=False, val_fraction=0.0)


def test_cut_flips_trains_on_the_upright_part_of_ant_episodes(tmp_path):
    ds = flipping_ant_dataset()  # episode 1 (rows 20-39) turns over at row 25
    # wired into pretrain: only the cut training set's windows are sampled (c = 5: 16 of them,
    # the 3 kept rows of episode 1 hold no window; uncut there would be 16 + 16)
    pt.pretrain(ds, pt.PretrainConfig(c=5, hidden=8, latent_dim=2, batch_size=4, num_updates=2, log_every=2,
                                      val_fraction=0.0, eval_every=0, plots=False, progress=False, cut_flips=2),
                run_dir=str(tmp_path))
    assert json.loads((tmp_path / "opal_config.json").read_text())["train_windows"] == 16
    with pytest.raises(ConfigError, match="cut_flips=-2"):
        pt.pretrain(ds, pt.PretrainConfig(c=5, hidden=8, val_fraction=0.0, progress=False, cut_flips=-2))
