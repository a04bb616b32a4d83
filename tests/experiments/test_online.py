"""Online RL experiment: config checks and a tiny CPU run of the CLI on PointMaze umaze."""

from __future__ import annotations

import dataclasses
import json
import os
import warnings

import jax
import numpy as np
import pytest

from experiments import online
from opal_jax.errors import ConfigError


def test_bad_config():
    with pytest.raises(ConfigError):
        online.OnlineExpConfig(methods="sac,ppo")
    with pytest.raises(ConfigError):
        online.OnlineExpConfig(reward="shaped")
    with pytest.raises(ConfigError):
        online.OnlineExpConfig(num_envs=0)
    with pytest.raises(ConfigError):
        online.OnlineExpConfig(time_limit=-1.0)
    with pytest.raises(ConfigError):
        online.OnlineExpConfig(gamma=1.5)
    with pytest.raises(ConfigError):
        online.OnlineExpConfig(reward_scale=0.0)
    with pytest.raises(ConfigError):
        online.OnlineExpConfig(tag="a/b")
    with pytest.raises(ConfigError):
        online.OnlineExpConfig(checkpoint_every=-1)
    assert online.OnlineExpConfig(reward="dense", tag="kl0.01").result_name("sac_opal") == "sac_opal_dense_kl0.01"
    assert online.OnlineExpConfig(reward="sparse").result_name("sac") == "sac_sparse"


def test_updates_per_env_step_gives_every_method_the_same_updates_per_env_step():
    """The default 0.2 per env step: SAC+OPAL's 2 048 per loop step of 1 024 latent transitions
    of c = 10 steps (the antmaze runs' setting), 205 for the flat methods; --updates-per-step
    replaces it for every method; the record holds the resolved number either way."""
    cfg = online.OnlineExpConfig(num_envs=1024)
    assert (cfg.loop_updates(10), cfg.loop_updates(1)) == (2048, 205)
    assert online.OnlineExpConfig(num_envs=64).loop_updates(10) == 128  # PointMaze's 97.2 % run
    assert online.OnlineExpConfig(num_envs=2, updates_per_env_step=0.01).loop_updates(1) == 1  # at least one
    fixed = online.OnlineExpConfig(num_envs=1024, updates_per_step=16)
    assert (fixed.loop_updates(10), fixed.loop_updates(1)) == (16, 16)
    same = online.OnlineExpConfig(num_envs=1024, updates_per_step=2048)
    assert online.method_config(cfg, "sac_opal", 10)["updates_per_step"] == 2048
    strip = lambda d: {k: v for k, v in d.items() if k not in online._NOT_RESULTS}  # noqa: E731
    assert strip(online.method_config(cfg, "sac_opal", 10)) == strip(online.method_config(same, "sac_opal", 10))
    assert online.method_config(cfg, "sac", None)["updates_per_step"] == 205
    with pytest.raises(ConfigError, match="c"):
        online.method_config(cfg, "sac_opal")
    for bad in (0.0, -0.1, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match="updates-per-env-step"):
            online.OnlineExpConfig(updates_per_env_step=bad)
    with pytest.raises(ConfigError, match="updates-per-step"):
        online.OnlineExpConfig(updates_per_step=0)


def test_flip_terminal_is_checked_and_warns_above_the_return_of_never_reaching_the_goal():
    from opal_jax.envs.maps import get_maze

    with pytest.raises(ConfigError, match="flip"):
        online.OnlineExpConfig(env="pointmaze-medium", flip_terminal=-10.0)  # a ball cannot flip
    with pytest.raises(ConfigError, match="finite"):
        online.OnlineExpConfig(env="antmaze-medium", flip_terminal=float("nan"))
    # never reaching the goal: 0 sparse; dense at worst the maze's diagonal (4 per cell) every step
    medium = get_maze("medium")
    diagonal = 4.0 * np.hypot(*medium.shape)
    assert online.never_reached_return("sparse", medium, 0.99) == 0.0
    assert online.never_reached_return("dense", medium, 0.99) == pytest.approx(-diagonal / 0.01)
    assert online.never_reached_return("dense", medium, 1.0) == pytest.approx(-diagonal * medium.horizon)
    with pytest.warns(UserWarning, match="above the return of never reaching the goal"):
        online.OnlineExpConfig(env="antmaze-medium", reward="sparse", flip_terminal=1.0)
    with pytest.warns(UserWarning, match="above the return of never reaching the goal"):
        online.OnlineExpConfig(env="antmaze-medium", reward="dense", flip_terminal=-100.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        online.OnlineExpConfig(env="antmaze-medium", reward="sparse", flip_terminal=-1.0)
        online.OnlineExpConfig(env="antmaze-medium", reward="dense", flip_terminal=-2.0 * diagonal / 0.01)


def test_the_training_env_has_the_flip_terminal_inside_the_time_limit_and_evaluation_has_none():
    from opal_jax.envs.core import EpisodeWrapper, FlipTerminalWrapper

    plain = online.training_env("antmaze-umaze", "sparse")
    assert isinstance(plain, EpisodeWrapper) and not isinstance(plain.env, FlipTerminalWrapper)
    flip = online.training_env("antmaze-umaze", "sparse", flip_terminal=-1.0)
    assert isinstance(flip, EpisodeWrapper) and isinstance(flip.env, FlipTerminalWrapper)
    assert flip.env.reward == -1.0 and flip.episode_length == flip.env.env.horizon
    # the evaluation env is the cached bare env, the same object the wrapper holds
    assert flip.env.env is online.cached_env("antmaze-umaze", reward_type="sparse", integrator=None)


def test_iterations_count_low_level_steps():
    """Latent transitions count c env steps each, so SAC+OPAL runs c times fewer loop steps."""
    from opal_jax.agents.opal import OPALConfig, init_params
    from opal_jax.primitives import Primitives

    cfg = online.OnlineExpConfig(env="pointmaze-umaze", env_steps=1000, num_envs=10)
    prim = Primitives(params=init_params(jax.random.PRNGKey(0), OPALConfig(obs_dim=4, act_dim=2, c=5, latent_dim=2,
                                                                            hidden=8, gru_layers=1)),
                      config=OPALConfig(obs_dim=4, act_dim=2, c=5, latent_dim=2, hidden=8, gru_layers=1))
    assert online.build(cfg, "sac_opal", prim)[-1] == 20
    assert online.build(cfg, "sac", None)[-1] == 100
    # the same setting builds the same function objects (train's memoised jit then reuses its
    # compilation); another training setting builds new ones
    init_fn, step_fn = online.build(cfg, "sac", None)[:2]
    assert online.build(cfg, "sac", None)[:2] == (init_fn, step_fn)
    assert online.build(dataclasses.replace(cfg, lr=1e-3), "sac", None)[1] is not step_fn
    assert online.build(cfg, "sac_bc", None)[1] is not step_fn
    # SAC+BC's BC warm-up likewise: one pair of functions per (actor, lr, batch size)
    sac_cfg = online.build(cfg, "sac_bc", None)[3]
    warm = online._bc_warmup_fns(sac_cfg, cfg.lr, cfg.batch_size)
    assert online._bc_warmup_fns(sac_cfg, cfg.lr, cfg.batch_size) == warm
    assert online._bc_warmup_fns(sac_cfg, cfg.lr, cfg.batch_size * 2)[1] is not warm[1]


# One tiny setting for the CLI run and the time-limit test: the time-limit test's sac_bc then
# compiles the very programs the CLI run compiled, and the session's compilation cache
# (tests/conftest.py) serves them.
TINY = dict(env="pointmaze-umaze", reward="dense", seeds="0,1", env_steps=400, num_envs=4, updates_per_step=1,
            batch_size=16, buffer_size=256, learning_starts=16, actor_hidden=(16, 16), critic_hidden=(16,),
            bc_steps=10, evals=2, eval_episodes=2, eval_horizon=30, log_every=5, progress=False)


def _tiny_inputs(tmp_path):
    """Random-init primitives (c=5, dim z 2) and a 200-transition random dataset, saved."""
    from opal_jax.agents.opal import OPALConfig, init_params
    from opal_jax.data import Dataset, write_d4rl
    from opal_jax.primitives import Primitives

    ocfg = OPALConfig(obs_dim=4, act_dim=2, c=5, latent_dim=2, hidden=16, gru_layers=1)
    Primitives(params=init_params(jax.random.PRNGKey(0), ocfg), config=ocfg).save(str(tmp_path / "prim"))
    rng = np.random.default_rng(0)
    ds = Dataset.from_arrays(rng.normal(size=(200, 4)).astype(np.float32),
                             rng.uniform(-1, 1, size=(200, 2)).astype(np.float32))
    write_d4rl(ds, str(tmp_path / "d.hdf5"))
    return str(tmp_path / "prim"), str(tmp_path / "d.hdf5"), ds


def _argv(settings: dict) -> list[str]:
    argv = []
    for k, v in settings.items():
        if k == "progress":
            argv += [] if v else ["--no-progress"]
        else:
            argv += [f"--{k.replace('_', '-')}", *map(str, v if isinstance(v, tuple) else (v,))]
    return argv


@pytest.mark.slow
def test_tiny_cli_run(tmp_path):
    prim, data, _ = _tiny_inputs(tmp_path)
    out = tmp_path / "results"
    argv = _argv(TINY) + ["--methods", "sac_opal,sac_bc", "--dataset", data, "--primitives", prim, "--out", str(out),
                            "--tag", "t1", "--run-dir", str(tmp_path / "runs")]
    assert online.main(argv) == 0
    for name, transitions_per_step in (("sac_opal_dense_t1", 5), ("sac_bc_dense_t1", 1)):
        r = json.loads((out / "pointmaze-umaze-diverse" / f"{name}.json").read_text())
        assert r["seeds"] == [0, 1] and len(r["final_success"]) == 2
        steps = np.asarray(r["curves"]["env_steps"])
        assert steps.shape[0] == 2 and np.all(np.diff(steps, axis=1) > 0)
        # low-level steps: 4 envs x (5 per latent transition | 1) per loop step, fewer only when
        # an episode ends inside a latent action
        assert steps[0, -1] <= r["iterations"] * 4 * transitions_per_step
        assert steps[0, -1] >= 0.5 * r["iterations"] * 4 * transitions_per_step
        assert np.all(np.isfinite(r["train_curves"]["critic_loss"]))
        # the episode counts per loop step (means over each logged window): wins among the
        # finished episodes, each win at least one low-level step long
        tc = {k: np.asarray(r["train_curves"][k]) for k in ("finished", "successes", "success_steps")}
        assert np.all(tc["successes"] <= tc["finished"]) and np.all(tc["success_steps"] >= tc["successes"])
    assert (out / "pointmaze-umaze-diverse" / "online_dense_t1.png").exists()
    assert not (out / "pointmaze-umaze-diverse" / "sac_opal_dense.json").exists()  # the tag names the files
    for name in ("sac_opal_dense_t1", "sac_bc_dense_t1"):  # each method's checkpoints and logs
        assert (tmp_path / "runs" / name / "checkpoints").is_dir()
        assert (tmp_path / "runs" / name / "online_settings.json").exists()
    # sac_opal's run dir records its primitives; other weights saved at the same path are not
    # this run: its results are not read back, and the run dir refuses to resume onto them
    from opal_jax.primitives import Primitives

    record = json.loads((tmp_path / "runs" / "sac_opal_dense_t1" / "primitives.json").read_text())
    assert record == {"primitives": Primitives.file_fingerprint(prim)}
    cfg = online.OnlineExpConfig(**TINY, methods="sac_opal,sac_bc", dataset=data, primitives=prim, out=str(out), tag="t1",
                                 run_dir=str(tmp_path / "runs"))
    assert online.finished_run(cfg, "sac_opal") is not None
    old = Primitives.load(prim)
    old.replace(params=jax.tree.map(lambda x: -x, old.params)).save(prim)
    assert online.finished_run(cfg, "sac_opal") is None
    with pytest.raises(ConfigError, match="other settings \\(primitives"):
        online.main(argv)
    assert online.finished_run(cfg, "sac_bc") is not None  # the flat method does not read the primitives


@pytest.mark.slow
def test_a_run_cut_by_the_time_limit_resumes_to_the_uninterrupted_result(tmp_path):
    """A budget below one chunk: each call runs one chunk, checkpoints and evaluates; the same
    command again resumes. Cut into two calls, sac_bc ends where one uninterrupted call ends."""
    _, data, _ = _tiny_inputs(tmp_path)
    base = _argv({**TINY, "env_steps": 60}) + ["--methods", "sac_bc", "--dataset", data, "--tag", "r"]  # 15 loop steps
    whole = base + ["--out", str(tmp_path / "a"), "--run-dir", str(tmp_path / "ra")]
    cut = base + ["--out", str(tmp_path / "b"), "--run-dir", str(tmp_path / "rb")]

    def result(root):
        return json.loads((tmp_path / root / "pointmaze-umaze-diverse" / "sac_bc_dense_r.json").read_text())

    assert online.main(whole) == 0
    assert online.main(cut + ["--time-limit", "1e-6"]) == 0
    first = result("b")
    assert first["iterations_done"] == 5 and first["stopped_by_time_limit"] and len(first["calls"]) == 1
    assert online.main(cut) == 0  # the same command; the time limit is not a training setting
    a, b = result("a"), result("b")
    assert a["resumed_from"] == 0 and b["resumed_from"] == 5
    assert a["iterations_done"] == b["iterations_done"] == 15 and not b["stopped_by_time_limit"]
    assert [c["resumed_from"] for c in b["calls"]] == [0, 5] and [c["iterations_reached"] for c in b["calls"]] == [5, 15]
    assert b["wall_clock_s_total"] == pytest.approx(sum(c["wall_clock_s"] for c in b["calls"]))
    assert b["final_success"] == a["final_success"]
    np.testing.assert_allclose(b["train_curves"]["critic_loss"], a["train_curves"]["critic_loss"], rtol=1e-6)
    assert b["curves"]["loop_step"] == [5, 10, 15] and a["curves"]["loop_step"] == [10, 15]  # the cut's evaluation stays
    # the finished run again (another time limit): skipped, its results read back untouched
    assert online.main(cut + ["--time-limit", "600"]) == 0
    assert result("b") == b
    same = online.OnlineExpConfig(**{**TINY, "env_steps": 60}, methods="sac_bc", dataset=data, tag="r",
                                  out=str(tmp_path / "b"), run_dir=str(tmp_path / "rb"))
    assert online.finished_run(same, "sac_bc") == b
    assert online.finished_run(dataclasses.replace(same, eval_episodes=3), "sac_bc") is None  # evaluates again
    assert online.finished_run(dataclasses.replace(same, resume=False), "sac_bc") is None
    (tmp_path / "rb" / "sac_bc_dense_r" / "checkpoints").rename(tmp_path / "ckpts_aside")
    assert online.finished_run(same, "sac_bc") is None  # rb without its checkpoint: trains from scratch
    (tmp_path / "ckpts_aside").rename(tmp_path / "rb" / "sac_bc_dense_r" / "checkpoints")
    with pytest.raises(ConfigError, match="other settings"):  # another training setting in that run dir
        online.main(cut + ["--lr", "1e-3"])
    other = online.OnlineExpConfig(**{**TINY, "env_steps": 60}, methods="sac_bc", dataset=data, tag="r", lr=1e-3,
                                   run_dir=str(tmp_path / "rb"), resume=False)
    run_dir, resuming = online.prepare_run_dir(other, "sac_bc", [0, 1])  # --no-resume: deleted, started again
    assert not resuming and os.listdir(run_dir) == ["online_settings.json"]
    assert json.loads((tmp_path / "rb" / "sac_bc_dense_r" / "online_settings.json").read_text())["lr"] == 1e-3


def test_time_limit_stops_evaluates_and_reports_the_sampled_policy_too(tmp_path):
    """A budget no chunk fits in: one chunk of loop steps runs, then the final evaluation; with
    --eval-sampled, a second success curve of the stochastic policy on the same episodes."""
    _, _, ds = _tiny_inputs(tmp_path)
    cfg = online.OnlineExpConfig(**TINY, time_limit=1e-6, eval_sampled=True, run_dir=str(tmp_path / "runs"))
    r = online.run_method(cfg, "sac_bc", [0, 1], dataset_fn=lambda: ds)
    assert r["iterations"] == 100 and r["iterations_done"] == 5 and r["stopped_by_time_limit"]
    assert r["curves"]["loop_step"] == [5] and len(r["final_success"]) == 2
    assert [c[-1] for c in r["curves"]["env_steps"]] == [20, 20]  # 5 loop steps x 4 envs, flat actions
    sampled = np.asarray(r["curves"]["success_sampled"])
    assert sampled.shape == np.asarray(r["curves"]["success"]).shape == (2, 1)
    assert np.all((sampled >= 0) & (sampled <= 1))
    assert r["final_success_sampled"] == list(sampled[:, -1])


def test_plain_sac_runs_from_scratch_without_the_dataset(tmp_path):
    """The flat SAC baseline starts from random weights: it never asks for the dataset."""
    def no_dataset():
        raise AssertionError("plain SAC read the dataset")

    cfg = online.OnlineExpConfig(**TINY, time_limit=1e-6, run_dir=str(tmp_path / "runs"))
    r = online.run_method(cfg, "sac", [0, 1], dataset_fn=no_dataset)
    assert r["iterations_done"] == 5 and r["stopped_by_time_limit"]
    assert [c[-1] for c in r["curves"]["env_steps"]] == [20, 20]
    assert len(r["final_success"]) == 2 and np.all(np.isfinite(r["train_curves"]["critic_loss"]))
    assert "success_sampled" not in r["curves"]  # without --eval-sampled
