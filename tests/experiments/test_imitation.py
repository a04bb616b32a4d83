"""Few-shot imitation: demo windowing covers every offset; the expert demos are successful
episodes cut at success; BC learns a known map; a tiny end-to-end CLI run writes results."""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import imitation
from opal_jax.data import Dataset
from opal_jax.errors import ConfigError


def test_seed_evaluator_details_return_the_same_rates_and_each_episodes_path():
    env = imitation.cached_env("pointmaze-umaze")
    # action (+1, 0) for seed 0's params, (0, 0) for seed 1's: only seed 0 moves
    policy = lambda p, obs, key: jnp.stack([p, 0.0 * p])
    params = jnp.asarray([1.0, 0.0])
    rates = imitation.make_seed_evaluator(env, policy, [0, 1], 3, horizon=20)(params)
    ev = imitation.make_seed_evaluator(env, policy, [0, 1], 3, horizon=20, details=True)(params)
    xy, steps = ev["xy"], ev["steps"]
    assert ev["success"] == rates
    assert "flipped" not in ev  # the ball cannot turn over
    assert xy.shape == (2, 3, 21, 2) and steps.shape == (2, 3)
    assert np.all(steps == 20)  # nobody reaches the goal, so every episode lasts the horizon
    start = np.asarray(env.maze.reset_xy)
    assert np.all(np.linalg.norm(xy[:, :, 0] - start, axis=-1) < 0.5)
    assert np.all(xy[0, :, -1, 0] > xy[0, :, 0, 0] + 0.1)  # seed 0 pushed +x
    np.testing.assert_allclose(xy[1, :, -1], xy[1, :, 0], atol=0.05)  # seed 1 stayed
    short = imitation.make_seed_evaluator(env, policy, [0, 1], 3, horizon=20, details=True, trajectories=False)(params)
    assert short["success"] == rates and short["xy"].shape == (2, 1, 21, 2)
    np.testing.assert_allclose(short["xy"][:, 0], xy[:, 0])  # the same first episode


def test_evaluator_memo_keys_a_carry_by_value_and_a_carry_function_by_identity():
    from opal_jax.envs.hierarchical import HierarchicalCarry

    def carry(z):
        return imitation._Frozen(HierarchicalCarry(z=jnp.full(2, z), t=jnp.zeros((), jnp.int32)))

    assert carry(0.0) == carry(0.0) and hash(carry(0.0)) == hash(carry(0.0))  # new arrays, same values
    assert carry(0.0) != carry(1.0)
    fn = lambda state: state
    assert imitation._Frozen(fn) == imitation._Frozen(fn)
    assert imitation._Frozen(fn) != imitation._Frozen(lambda state: state)


def test_demo_windows_cover_every_offset():
    rng = np.random.default_rng(0)
    lengths, c = [13, 10, 25], 10
    demos = []
    for t in lengths:
        term = np.zeros(t, bool)
        term[-1] = True
        demos.append({"observations": rng.normal(size=(t, 3)).astype(np.float32),
                      "actions": rng.normal(size=(t, 2)).astype(np.float32), "terminals": term})
    ds = Dataset.from_episodes(demos)
    win = imitation.demo_windows(ds, c)
    assert win.observations.shape == (sum(t - c + 1 for t in lengths), c, 3)
    row = 0
    got = {tuple(x) for x in np.asarray(win.starts)[:, None]}
    for e, t in enumerate(lengths):
        for k in range(t - c + 1):  # k = 0 .. T-c, every one of them
            assert (row + k,) in got
            i = int(np.flatnonzero(np.asarray(win.starts) == row + k)[0])
            np.testing.assert_array_equal(win.observations[i], demos[e]["observations"][k:k + c])
            np.testing.assert_array_equal(win.actions[i], demos[e]["actions"][k:k + c])
            assert win.mask[i].min() == 1.0  # all real steps: no window runs past a demo's end
        row += t


def test_gaussian_bc_learns_a_linear_map():
    net, init_fn, step_fn = imitation.make_bc(2, 1, (32, 32), 3e-3, 128)
    x = jax.random.uniform(jax.random.PRNGKey(0), (512, 2), minval=-1, maxval=1)
    data = {"x": x, "y": 0.5 * x[:, :1] - 0.25 * x[:, 1:]}

    @jax.jit
    def go(key):
        st = init_fn(key)
        st, m = jax.lax.scan(lambda s, k: step_fn(s, data, k), st, jax.random.split(key, 1500))
        return st, m

    st, m = go(jax.random.PRNGKey(1))
    pred = net.apply(st.params, data["x"]).mode()
    assert float(jnp.mean(jnp.abs(pred - data["y"]))) < 0.03
    assert float(m["nll"][-1]) < float(m["nll"][0])


def test_bad_config():
    with pytest.raises(ConfigError):
        imitation.ImitationConfig(methods="bc,nope")
    with pytest.raises(ConfigError):
        imitation.parse_seeds("0,a")
    with pytest.raises(ConfigError, match="tag-suffix"):
        imitation.ImitationConfig(tag_suffix="a/b")
    with pytest.raises(ConfigError, match="task-init"):
        imitation.ImitationConfig(task_init="zeros")
    with pytest.raises(ConfigError, match="give one"):
        imitation.ImitationConfig(task_init="prior", task_pretrain_steps=10)
    for flag in ("obs_noise", "task_pretrain_steps", "task_pretrain_windows", "prior_radius", "z_clip", "replan_every"):
        with pytest.raises(ConfigError, match=flag.replace("_", "-")):
            imitation.ImitationConfig(**{flag: -1})


def test_replan_every_above_c_fails_before_any_demo_is_collected(tmp_path, monkeypatch):
    from opal_jax.agents.opal import OPALConfig, init_params
    from opal_jax.primitives import Primitives

    cfg = OPALConfig(obs_dim=4, act_dim=2, c=3, latent_dim=2, hidden=8, gru_layers=1)
    Primitives(params=init_params(jax.random.key(0), cfg), config=cfg).save(str(tmp_path / "prim"))
    settings = imitation.PrimitiveSettings(path=str(tmp_path / "prim"), c=10)
    assert imitation.primitives_c(settings) == 3  # the saved set's c, not the pretraining default
    assert imitation.primitives_c(dataclasses.replace(settings, path=str(tmp_path / "none"))) == 10

    def no_demos(*a, **k):
        raise AssertionError("demos collected before the check")

    monkeypatch.setattr(imitation, "collect_demos", no_demos)
    with pytest.raises(ConfigError, match="at most c = 3"):
        imitation.run(imitation.ImitationConfig(env="pointmaze-umaze", methods="bc_opal", primitives=str(tmp_path / "prim"),
                                                replan_every=4, resume=False, progress=False))


def test_task_policy_from_the_prior_starts_as_the_prior_and_fits_the_labels():
    from opal_jax.agents.opal import OPALConfig, init_params
    from opal_jax.primitives import Primitives, prior

    cfg = OPALConfig(obs_dim=3, act_dim=2, c=4, latent_dim=2, hidden=16, gru_layers=1)
    prim = Primitives(params=init_params(jax.random.key(0), cfg), config=cfg)
    net, init_fn, step_fn = imitation.make_bc_opal(prim, (8,), 3e-3, 3e-4, 64, from_prior=True)
    x = jax.random.normal(jax.random.key(1), (256, 3))
    st = init_fn(jax.random.key(2))
    # before any update: the prior itself, whatever the key
    np.testing.assert_allclose(net.apply(st.task.params, x).mode(), prior(prim, x)[0], atol=1e-6)
    y = prior(prim, x)[0] + jnp.asarray([1.0, -1.0])  # labels the prior misses by 1 in each dimension
    data = {"x": x, "y": y, "win_obs": jnp.zeros((1, 4, 3)), "win_act": jnp.zeros((1, 4, 2))}
    before = float(jnp.sqrt(jnp.mean(jnp.square(net.apply(st.task.params, x).mode() - y))))
    st, _ = jax.jit(lambda s: jax.lax.scan(lambda c, k: step_fn(c, data, k), s, jax.random.split(jax.random.key(3), 400)))(st)
    after = float(jnp.sqrt(jnp.mean(jnp.square(net.apply(st.task.params, x).mode() - y))))
    assert before == pytest.approx(1.0, abs=1e-5) and after < 0.2


def test_constrain_z_clips_after_the_prior_projection():
    from opal_jax.agents.opal import OPALConfig, init_params
    from opal_jax.primitives import Primitives, project_to_prior

    cfg = OPALConfig(obs_dim=3, act_dim=2, c=4, latent_dim=2, hidden=8, gru_layers=1)
    prim = Primitives(params=init_params(jax.random.key(0), cfg), config=cfg)
    obs, z = jnp.asarray([0.1, -0.2, 0.3]), jnp.asarray([5.0, -0.5])
    np.testing.assert_allclose(imitation.constrain_z(prim, obs, z), z)  # both off
    np.testing.assert_allclose(imitation.constrain_z(prim, obs, z, z_clip=2.0), [2.0, -0.5])
    proj = project_to_prior(prim, obs, z, 1.0)
    np.testing.assert_allclose(imitation.constrain_z(prim, obs, z, 1.0, 0.1), jnp.clip(proj, -0.1, 0.1))


def test_tag_suffix_names_the_results():
    assert imitation.result_tag("bc_opal") == "il_bc_opal"
    assert imitation.result_tag("bc", "_cpu_prim") == "il_bc_cpu_prim"



def test_resume_skips_only_methods_finished_with_the_same_settings(tmp_path, capsys):
    cfg = imitation.ImitationConfig(env="pointmaze-umaze", methods="bc,bc_opal", out=str(tmp_path), progress=False,
                                    run_dir=str(tmp_path / "runs"))
    assert imitation.finished_result(cfg, "bc") is None  # nothing written yet
    payload = {"final_success": [0.5], "config": dataclasses.asdict(cfg)}
    # a results file alone (a fresh clone's tracked file) is not a finished run
    path = imitation.write_results(str(tmp_path), "pointmaze-umaze-diverse", "il_bc", payload)
    assert imitation.finished_result(cfg, "bc") is None
    assert imitation._write_finished(cfg, "pointmaze-umaze-diverse", "il_bc", payload) == path
    record = tmp_path / "runs" / "pointmaze-umaze-diverse" / "il_bc.json"
    assert json.loads(record.read_text())["results"] == os.path.abspath(path)
    assert imitation.finished_result(cfg, "bc") == path
    assert imitation.finished_result(dataclasses.replace(cfg, run_dir=str(tmp_path / "elsewhere")), "bc") is None
    kept = record.read_text()
    record.write_text(json.dumps({**json.loads(kept), "date": "2000-01-01 00:00:00 UTC"}))
    assert imitation.finished_result(cfg, "bc") is None  # the record is of another write of that file
    record.write_text(kept)
    assert imitation.finished_result(cfg, "bc_opal") is None
    # methods, progress and resume do not matter; any other setting does
    assert imitation.finished_result(dataclasses.replace(cfg, methods="bc", progress=True), "bc") == path
    assert imitation.finished_result(dataclasses.replace(cfg, bc_steps=cfg.bc_steps + 1), "bc") is None
    assert imitation.finished_result(dataclasses.replace(cfg, tag_suffix="_x"), "bc") is None  # another file
    # every method finished: run() returns their files without collecting demos or training
    only_bc = dataclasses.replace(cfg, methods="bc")
    assert imitation.run(only_bc) == {"bc": path}
    assert "skipped" in capsys.readouterr().out
    with open(path, "w") as f:
        f.write("{not json")
    assert imitation.finished_result(cfg, "bc") is None  # a torn file is run again


@pytest.mark.slow
def test_pointmaze_demos_and_tiny_cli_run(tmp_path):
    from opal_jax.data import write_d4rl
    from opal_jax.envs.controllers import PointPD
    from opal_jax.envs.planner import get_planner

    env = imitation.cached_env("pointmaze-umaze")
    demos, rate = imitation.collect_demos(env, PointPD(), None, get_planner("umaze"), 6, jax.random.PRNGKey(0),
                                          action_noise=0.1, batch=4)  # main's defaults: one compile
    assert len(demos) == 6 and rate > 0.5
    goal = np.asarray(env.maze.eval_goal_xy)
    for d in demos:
        assert d["terminals"][-1] and not d["terminals"][:-1].any()
        assert len(d["observations"]) < env.horizon
        assert np.linalg.norm(d["observations"][0, :2] - np.asarray(env.maze.reset_xy)) < 0.2
        assert np.linalg.norm(d["observations"][-1, :2] - goal) < 3.0  # one step before success
    # the same episodes kept 5 steps past success: the cut demos are their prefixes
    longer, rate_l = imitation.collect_demos(env, PointPD(), None, get_planner("umaze"), 6, jax.random.PRNGKey(0),
                                             action_noise=0.1, batch=4, extend=5)
    assert rate_l == rate
    for d, e in zip(demos, longer, strict=True):
        t = len(d["observations"])
        assert len(e["observations"]) == t + 5 and e["terminals"][-1] and not e["terminals"][:-1].any()
        for k in ("observations", "actions", "rewards"):
            np.testing.assert_array_equal(e[k][:t], d[k])
        # the expert stays by the goal: the extra states are near the one before success
        assert np.linalg.norm(e["observations"][t:, :2] - d["observations"][-1, :2], axis=1).max() < 0.6
    with pytest.raises(ConfigError):
        imitation.collect_demos(env, PointPD(), None, get_planner("umaze"), 1, jax.random.PRNGKey(0), extend=-1)
    # stands in for the undirected dataset: enough for a tiny OPAL and the BC pre-training
    path = str(tmp_path / "umaze.hdf5")
    write_d4rl(Dataset.from_episodes(demos), path)
    out = tmp_path / "results"
    # bc_pretrained runs the code of bc too (BC on the demos), after the pre-training phase
    argv = ["--env", "pointmaze-umaze", "--num-demos", "2", "--seeds", "0,1", "--methods", "bc_opal,bc_pretrained",
            "--dataset", path,
            "--primitives", str(tmp_path / "prim"), "--c", "5", "--latent-dim", "2", "--opal-hidden", "16",
            "--gru-layers", "1", "--opal-steps", "20", "--finetune-steps", "5", "--policy-hidden", "16", "16", "--bc-steps", "20",
            "--pretrain-bc-steps", "20", "--batch-size", "32",
            "--obs-noise", "0.1", "--demo-extend", "3", "--task-pretrain-steps", "10", "--task-pretrain-windows", "40", "--eval-sampled", "--prior-radius", "2.0", "--z-clip", "3.0", "--replan-every", "2", "--eval-episodes", "4", "--eval-horizon", "100", "--out", str(out),
            "--tag-suffix", "_tiny", "--no-progress", "--run-dir", str(tmp_path / "runs")]
    assert imitation.main(argv) == 0
    for m in ("bc_opal", "bc_pretrained"):  # each finished method's record in the run dir
        assert (tmp_path / "runs" / "pointmaze-umaze-diverse" / f"il_{m}_tiny.json").exists()
    files = {m: out / "pointmaze-umaze-diverse" / f"il_{m}_tiny.json" for m in ("bc_opal", "bc_pretrained")}
    written = {m: f.read_text() for m, f in files.items()}
    assert imitation.main(argv) == 0  # the same command again: both methods are done, nothing reruns
    assert {m: f.read_text() for m, f in files.items()} == written
    for method in ("bc_opal", "bc_pretrained"):
        res = json.loads((out / "pointmaze-umaze-diverse" / f"il_{method}_tiny.json").read_text())
        assert res["method"] == method and res["seeds"] == [0, 1] and res["tag"] == f"il_{method}_tiny"
        assert len(res["final_success"]) == 2 and all(0.0 <= s <= 1.0 for s in res["final_success"])
        assert (out / "pointmaze-umaze-diverse" / f"il_{method}_tiny_heatmap.png").stat().st_size > 0
    assert (tmp_path / "prim" / "config.json").exists()
    res = json.loads((out / "pointmaze-umaze-diverse" / "il_bc_opal_tiny.json").read_text())
    assert res["task_pretrain_windows"] == 40 and res["config"]["obs_noise"] == 0.1
    assert res["config"]["replan_every"] == 2
    for method in ("bc_opal", "bc_pretrained"):  # --eval-sampled: the stochastic policy too, same episodes
        res = json.loads((out / "pointmaze-umaze-diverse" / f"il_{method}_tiny.json").read_text())
        assert len(res["final_success_sampled"]) == 2 and all(0.0 <= s <= 1.0 for s in res["final_success_sampled"])
        assert res["final_success_sampled_mean"] == pytest.approx(np.mean(res["final_success_sampled"]))
        assert (out / "pointmaze-umaze-diverse" / f"il_{method}_tiny_sampled_heatmap.png").stat().st_size > 0


def test_rollouts_use_the_integrator_the_dataset_records(tmp_path):
    """imitation and online share DataAndPrimitivesConfig.physics: the flag, or the dataset's."""
    from experiments.online import OnlineExpConfig
    from opal_jax.data.writers import write_d4rl

    rng = np.random.default_rng(0)
    ds = Dataset.from_arrays(rng.normal(size=(20, 29)).astype(np.float32), rng.uniform(-1, 1, (20, 8)),
                             np.zeros(20), np.zeros(20, bool), np.arange(20) % 10 == 9, source="mem")
    rk4 = write_d4rl(ds, str(tmp_path / "rk4.hdf5"), metadata={"integrator": "RK4"})
    env = "antmaze-umaze-diverse"
    for cls in (imitation.ImitationConfig, OnlineExpConfig):
        assert cls(env=env, dataset=rk4).physics(env) == "RK4"
        assert cls(env=env, dataset=str(tmp_path / "not-yet.hdf5")).physics(env) is None  # Euler
        assert cls(env=env, dataset=str(tmp_path / "not-yet.hdf5"), integrator="RK4").physics(env) == "RK4"
        with pytest.raises(ConfigError, match="collected with RK4"):
            cls(env=env, dataset=rk4, integrator="Euler").physics(env)
    assert imitation.cached_env("antmaze-umaze", integrator="RK4").physics.integrator == "RK4"


def test_default_dataset_is_the_one_of_the_integrator_asked_for(tmp_path, monkeypatch):
    """Without --dataset, imitation and online look where `data generate` writes by default:
    data/<env>-diverse.hdf5 for Euler and data/<env>-diverse-RK4.hdf5 for RK4, so asking for RK4
    next to an Euler file neither loads nor trips on the Euler data."""
    from experiments.online import OnlineExpConfig
    from opal_jax.data.writers import write_d4rl

    monkeypatch.chdir(tmp_path)
    rng = np.random.default_rng(0)

    def tiny(n):
        return Dataset.from_arrays(rng.normal(size=(n, 29)).astype(np.float32), rng.uniform(-1, 1, (n, 8)),
                                   np.zeros(n), np.zeros(n, bool), np.arange(n) % 10 == 9, source="mem")

    (tmp_path / "data").mkdir()
    write_d4rl(tiny(20), "data/antmaze-umaze-diverse.hdf5", metadata={"integrator": "Euler"})
    env = "antmaze-umaze"
    for cls in (imitation.ImitationConfig, OnlineExpConfig):
        assert cls(env=env).physics(env) is None
        assert cls(env=env, integrator="RK4").physics(env) == "RK4"  # no RK4 file yet: the flag
    with pytest.raises(ConfigError, match="antmaze-umaze-diverse-RK4.hdf5 not found"):
        imitation.load_dataset_for(env, None, integrator="RK4")
    write_d4rl(tiny(30), "data/antmaze-umaze-diverse-RK4.hdf5", metadata={"integrator": "RK4"})
    assert len(imitation.load_dataset_for(env, None, integrator="RK4")) == 30
    assert len(imitation.load_dataset_for(env, None)) == 20
    assert imitation.ImitationConfig(env=env, integrator="RK4").physics(env) == "RK4"


@pytest.mark.slow
def test_a_run_cut_inside_a_phase_resumes_from_its_checkpoint_on_the_same_demos(tmp_path, monkeypatch, capsys):
    """BC cut by an interrupt after its checkpoint at 20 of 40 updates: the same command resumes
    at 20 with the demos stored by the cut call, and logs the losses of an uncut run bit for bit;
    another setting empties the method's run dir, --no-resume collects the demos again."""
    from opal_jax.train import loop

    def argv(name, *extra):
        return ["--env", "pointmaze-umaze", "--num-demos", "2", "--seeds", "0,1", "--methods", "bc",
                "--dataset", str(tmp_path / "none.hdf5"), "--policy-hidden", "16", "16", "--bc-steps", "40",
                "--checkpoint-every", "10", "--batch-size", "32", "--eval-episodes", "2", "--eval-horizon", "30",
                "--out", str(tmp_path / name / "results"), "--run-dir", str(tmp_path / name / "runs"), "--no-progress",
                *extra]

    def losses(name):  # the BC phase's CSV: step, run and the metrics, one row per (step, run)
        return (tmp_path / name / "runs" / "pointmaze-umaze-diverse" / "il_bc" / "bc" / "bc.csv").read_text()

    def result(name):
        return json.loads((tmp_path / name / "results" / "pointmaze-umaze-diverse" / "il_bc.json").read_text())

    assert imitation.main(argv("uncut")) == 0
    save = loop.Checkpointer.save

    def save_then_stop(self, step, state):
        save(self, step, state)
        if step == 20:
            raise KeyboardInterrupt

    monkeypatch.setattr(loop.Checkpointer, "save", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        imitation.main(argv("cut"))
    monkeypatch.undo()
    demos = list((tmp_path / "cut" / "runs" / "pointmaze-umaze-diverse" / "demos").glob("*.npz"))
    assert len(demos) == 1
    assert [int(r.split(",")[0]) for r in losses("cut").splitlines()[1:]] == [10, 10, 20, 20]
    assert not (tmp_path / "cut" / "results" / "pointmaze-umaze-diverse" / "il_bc.json").exists()
    capsys.readouterr()
    assert imitation.main(argv("cut")) == 0
    assert "demos read from" in capsys.readouterr().out
    assert losses("cut") == losses("uncut")
    cut, uncut = result("cut"), result("uncut")
    assert cut["demos_reused"] and not uncut["demos_reused"]
    assert cut["demo_lengths"] == uncut["demo_lengths"] and cut["final_success"] == uncut["final_success"]
    # another setting: the method's checkpoints are not resumed (a fresh 20-update run)
    assert imitation.main([*argv("cut"), "--bc-steps", "20"]) == 0
    assert [int(r.split(",")[0]) for r in losses("cut").splitlines()[1:]] == [10, 10, 20, 20]
    assert result("cut")["config"]["bc_steps"] == 20
    capsys.readouterr()
    assert imitation.main([*argv("cut"), "--no-resume"]) == 0
    assert "demos read from" not in capsys.readouterr().out and not result("cut")["demos_reused"]
    assert losses("cut") == losses("uncut")  # trained again from scratch: the same 40 updates
    # and recorded again, so a later call resumes this run rather than discarding it
    meta = tmp_path / "cut" / "runs" / "pointmaze-umaze-diverse" / "il_bc" / "settings.json"
    assert json.loads(meta.read_text())["bc_steps"] == 40


def test_method_dir_keeps_a_bc_opal_run_only_on_the_primitives_it_started_with(tmp_path):
    """The --primitives path can be overwritten with other weights: their fingerprint is part of
    the method's settings, so its checkpoints are discarded rather than resumed onto them."""
    from opal_jax.agents.opal import OPALConfig, init_params
    from opal_jax.primitives import Primitives

    ocfg = OPALConfig(obs_dim=4, act_dim=2, c=5, latent_dim=2, hidden=8, gru_layers=1)
    prim = Primitives(params=init_params(jax.random.PRNGKey(0), ocfg), config=ocfg)
    other = Primitives(params=init_params(jax.random.PRNGKey(1), ocfg), config=ocfg)
    cfg = imitation.ImitationConfig(env="pointmaze-umaze", run_dir=str(tmp_path))

    def kept(p):  # a checkpoint left by the call before survives this one
        path = imitation.method_dir(cfg, "il_bc_opal", [30, 40], p)
        survived = os.path.exists(os.path.join(path, "bc", "ckpt"))
        os.makedirs(os.path.join(path, "bc", "ckpt"), exist_ok=True)
        return survived

    assert not kept(prim) and kept(prim)
    assert not kept(other) and kept(other)  # other weights: emptied, then theirs is kept
    record = json.loads((tmp_path / "pointmaze-umaze-diverse" / "il_bc_opal" / "settings.json").read_text())
    assert record["primitives_fingerprint"] == other.fingerprint() != prim.fingerprint()


def test_stored_demos_round_trip_and_a_torn_file_reads_as_none(tmp_path):
    rng = np.random.default_rng(0)
    demos = [{"observations": rng.normal(size=(t, 4)).astype(np.float32), "actions": rng.normal(size=(t, 2)),
              "terminals": np.arange(t) == t - 1} for t in (3, 12, 5)]
    path = str(tmp_path / "d" / "demos.npz")
    imitation.save_demos(path, demos, 0.75)
    back, rate = imitation.load_demos(path)
    assert rate == 0.75 and len(back) == 3
    for a, b in zip(demos, back, strict=True):
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
            assert a[k].dtype == b[k].dtype
    assert os.listdir(tmp_path / "d") == ["demos.npz"]  # no temporary file left
    with open(path, "r+b") as f:
        f.truncate(100)
    assert imitation.load_demos(path) is None
    assert imitation.load_demos(str(tmp_path / "missing.npz")) is None
    cfg = imitation.ImitationConfig(env="pointmaze-umaze", run_dir=str(tmp_path))
    p = imitation.demos_path(cfg, None)
    assert p == imitation.demos_path(dataclasses.replace(cfg, bc_steps=1, methods="bc"), None)  # not demo settings
    assert p != imitation.demos_path(dataclasses.replace(cfg, demo_extend=3), None)
    assert p != imitation.demos_path(cfg, "RK4")


def test_primitives_path_is_loaded_pretrained_into_when_missing_or_empty_and_refused_otherwise(tmp_path):
    """`--primitives` names one saved set. A missing or empty directory is pre-trained into; a
    pretraining run's folder of per-seed sets (or any other non-empty directory, or a file) is
    refused before any pretraining, naming the sets it holds."""
    from opal_jax.agents.opal import OPALConfig, init_params
    from opal_jax.primitives import Primitives

    ocfg = OPALConfig(obs_dim=4, act_dim=2, c=5, latent_dim=2, hidden=8, gru_layers=1)
    run = tmp_path / "pretrain" / "primitives"
    Primitives(params=init_params(jax.random.PRNGKey(0), ocfg), config=ocfg).save(str(run / "seed_0"))

    def no_data():
        raise AssertionError("pretraining was started")

    settings = lambda p: imitation.PrimitiveSettings(path=str(p), c=10)
    assert imitation.get_primitives(settings(run / "seed_0"), no_data, progress=False).c == 5
    assert imitation.primitives_c(settings(run / "seed_0")) == 5
    assert not imitation.saved_primitives_at(str(tmp_path / "missing"))
    (tmp_path / "empty").mkdir()
    assert not imitation.saved_primitives_at(str(tmp_path / "empty"))
    assert imitation.primitives_c(settings(tmp_path / "empty")) == 10  # what pretraining would use
    with pytest.raises(ConfigError, match=r"holds the sets seed_0: give one of them, e\.g\. --primitives .*seed_0"):
        imitation.get_primitives(settings(run), no_data, progress=False)
    with pytest.raises(ConfigError, match="holds the sets seed_0"):
        imitation.primitives_c(settings(run))
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("x")
    with pytest.raises(ConfigError, match="has no saved primitives .*holds notes.txt"):
        imitation.get_primitives(settings(tmp_path / "other"), no_data, progress=False)
    with pytest.raises(ConfigError, match="is a file"):
        imitation.get_primitives(settings(tmp_path / "other" / "notes.txt"), no_data, progress=False)
    assert sorted(os.listdir(run)) == ["seed_0"]  # nothing was written into the refused folder
