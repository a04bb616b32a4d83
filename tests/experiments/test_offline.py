"""`python -m opal_jax offline` and `table`: flag resolution, and CLI smoke runs as a user types them."""

import dataclasses
import json
import os
import shutil
import warnings

import jax
import numpy as np
import pytest

from experiments import offline, table
from opal_jax.data.dataset import Dataset
from opal_jax.errors import ConfigError
from tests.envs.ant_data import flipping_ant_dataset


def test_presets_fill_unset_flags_and_user_flags_win():
    cfg = offline.resolve(offline.parse_args(["--env", "antmaze-medium-diverse", "--method", "cql_opal",
                                              "--seeds", "0,1,2,3", "--num-updates", "7"]))
    assert cfg.seeds == (0, 1, 2, 3) and cfg.num_updates == 7
    # the paper's settings for CQL+OPAL on antmaze
    assert (cfg.c, cfg.latent_dim, cfg.pretrain_hidden, cfg.pretrain_gru_layers) == (10, 8, 200, 4)
    assert (cfg.actor_lr, cfg.critic_lr, cfg.primitive_lr, cfg.target_gap, cfg.lagrange) == (3e-5, 3e-4, 3e-4, 5.0, True)
    c1 = offline.resolve(offline.parse_args(["--env", "antmaze-medium-diverse", "--method", "cql_opal_c1"]))
    assert c1.c == 1
    z4 = offline.resolve(offline.parse_args(["--method", "cql_opal", "--latent-dim", "4"]))
    assert offline.result_tag(z4) == "cql_opal_z4"
    iql = offline.resolve(offline.parse_args(["--env", "antmaze-large-diverse", "--method", "iql"]))
    assert (iql.expectile, iql.beta, iql.reward_shift) == (0.9, 10.0, -1.0)


@pytest.mark.parametrize("argv", [["--method", "sac"], ["--seeds", "1,1"], ["--z-mode", "median"],
                                  ["--num-updates", "0"], ["--time-limit", "-5"], ["--eval-reserve", "-1"],
                                  ["--eval-policy", "mean"], ["--discount", "1.0"], ["--discount", "0"],
                                  ["--method", "cql", "--eval-policy", "prior_q"],
                                  ["--method", "cql_opal", "--eval-policy", "prior_q", "--eval-candidates", "0"],
                                  ["--method", "cql_opal", "--actor-bc-weight", "-0.1"],
                                  ["--method", "cql", "--actor-bc-weight", "nan"],
                                  ["--method", "cql_opal", "--z-scale", "0"],
                                  ["--method", "cql", "--cql-weight", "-1"], ["--method", "cql", "--actor-lr", "0"],
                                  ["--method", "iql", "--expectile", "1"], ["--method", "iql", "--beta", "-1"],
                                  ["--method", "cql_opal", "--primitive-lr=-3e-4"],
                                  ["--method", "cql", "--eval-replan", "1"], ["--method", "cql_opal", "--eval-replan", "11"]])
def test_bad_flags_raise_config_error(argv):
    with pytest.raises(ConfigError):
        offline.resolve(offline.parse_args(argv))


@pytest.mark.parametrize("sweep", ["cql_weight", "cql_weight=5", "cql_weight=1,1", "cql_weight=1,x",
                                   "discount=0.9,0.99", "beta=1,3", "cql_weight=1,nan"])
def test_bad_sweeps_raise_config_error(sweep):
    with pytest.raises(ConfigError, match="--sweep"):
        offline.resolve(offline.parse_args(["--method", "cql", "--sweep", sweep]))


@pytest.mark.parametrize("sweep", ["z_scale=0,2", "z_scale=-1,2", "actor_bc_weight=-1,0", "polyak=0.5,1.5",
                                   "cql_weight=-1,1", "actor_lr=0,1e-4", "init_temperature=0,1", "alpha_floor=-1,0"])
def test_swept_values_meet_the_flags_bounds(sweep):
    with pytest.raises(ConfigError, match="--sweep"):
        offline.resolve(offline.parse_args(["--method", "cql_opal", "--sweep", sweep]))


@pytest.mark.parametrize("method,sweep", [("iql", "expectile=0.5,1"), ("iql", "max_weight=0,10"), ("iql", "beta=-1,3"),
                                          ("bc", "lr=-1e-3,1e-3")])
def test_swept_values_meet_their_bounds_for_every_method(method, sweep):
    with pytest.raises(ConfigError, match=sweep.split("=")[0]):
        offline.resolve(offline.parse_args(["--method", method, "--sweep", sweep]))


def test_every_sweepable_hyperparameter_but_the_target_gap_has_a_bound_and_the_bounds_admit_the_presets():
    names = {n for m in offline.METHODS for n in offline.sweepable(m)}
    assert names - set(offline._BOUNDED) == {"target_gap"}  # the Lagrange target may be any finite number
    # edge values: polyak 1 (a hard copy) and weights of 0 are allowed, as is every preset
    offline.resolve(offline.parse_args(["--method", "cql_opal", "--sweep", "polyak=0.5,1"]))
    offline.resolve(offline.parse_args(["--method", "cql", "--sweep", "cql_weight=0,1"]))
    for env in ("pointmaze-umaze-diverse", "pointmaze-large-diverse", "antmaze-medium-diverse", "antmaze-large-diverse"):
        for m in offline.METHODS:
            offline.resolve(offline.parse_args(["--env", env, "--method", m]))


def test_each_evaluation_setting_logs_under_its_own_metric():
    names = {offline.eval_metric_suffix(p, k) for p in offline.EVAL_POLICIES for k in (0, 1, 2)}
    assert len(names) == 9 and offline.eval_metric_suffix("mode", 0) == ""  # the paper's: eval/success
    assert offline.eval_metric_suffix("mode", 1) == "_replan1"
    assert offline.eval_metric_suffix("sample", 2) == "_sampled_replan2"


def test_a_sweep_names_one_run_dir_and_one_results_file_per_value():
    cfg = offline.resolve(offline.parse_args(["--method", "cql_opal", "--sweep", "cql-weight=1,2.5,5"]))
    assert offline.parse_sweep(cfg) == ("cql_weight", (1.0, 2.5, 5.0))
    assert offline.result_tag(cfg) == "cql_opal_sweep_cql_weight"  # not the plain run's dir
    assert offline.result_tags(cfg) == ["cql_opal_cql_weight1", "cql_opal_cql_weight2.5", "cql_opal_cql_weight5"]
    tagged = dataclasses.replace(cfg, tag="w")
    assert offline.result_tag(tagged) == "w" and offline.result_tags(tagged)[0] == "w_cql_weight1"
    iql = offline.resolve(offline.parse_args(["--method", "iql", "--sweep", "expectile=0.7,0.9"]))
    assert offline.parse_sweep(iql) == ("expectile", (0.7, 0.9))
    assert "cql_weight" in offline.sweepable("cql_opal") and "reward_shift" not in offline.sweepable("cql")
    assert offline.result_tags(offline.resolve(offline.parse_args(["--method", "bc"]))) == ["bc"]
    assert "actor_bc_weight" in offline.sweepable("cql_opal")


def test_actor_bc_weight_defaults_off_and_the_flag_reaches_the_learner():
    import jax

    base = ["--method", "cql_opal", "--actor-hidden", "8", "--critic-hidden", "8", "--batch-size", "16"]
    for argv, want in ((base, 0.0), (base + ["--actor-bc-weight", "0.4"], 0.4)):
        cfg = offline.resolve(offline.parse_args(argv))
        assert cfg.actor_bc_weight == want
        init = offline.build_learner(cfg, 3, 2, latent=True, z_scales=[1.0])[0]
        assert float(init(jax.random.PRNGKey(0), 0).hparams.actor_bc_weight) == pytest.approx(want)
    assert offline.resolve(offline.parse_args(["--method", "cql"])).actor_bc_weight == 0.0


def test_integrator_comes_from_the_dataset_and_a_mismatch_is_refused(tmp_path):
    from opal_jax.data.dataset import Dataset
    from opal_jax.data.writers import write_d4rl

    rng = np.random.default_rng(0)
    ds = Dataset.from_arrays(rng.normal(size=(30, 29)).astype(np.float32), rng.uniform(-1, 1, (30, 8)),
                             np.zeros(30), np.zeros(30, bool), np.arange(30) % 10 == 9, source="mem")
    rk4, bare = str(tmp_path / "rk4.hdf5"), str(tmp_path / "bare.hdf5")
    write_d4rl(ds, rk4, metadata={"integrator": "RK4"})
    write_d4rl(ds, bare)
    ant = ["--env", "antmaze-umaze-diverse", "--method", "bc"]
    res = lambda *a: offline.resolve(offline.parse_args([*ant, *a]))
    assert res().integrator is None and res("--integrator", "Euler").integrator is None  # ours: Euler
    assert res("--dataset", rk4).integrator == "RK4"  # evaluated with the physics of the data
    assert res("--dataset", rk4, "--integrator", "RK4").integrator == "RK4"
    assert res("--dataset", bare, "--integrator", "RK4").integrator == "RK4"  # the file does not say
    assert res("--dataset", bare).integrator is None
    with pytest.raises(ConfigError, match="collected with RK4"):
        res("--dataset", rk4, "--integrator", "Euler")
    with pytest.raises(ConfigError, match="not an ant"):
        offline.resolve(offline.parse_args(["--method", "bc", "--integrator", "RK4"]))  # PointMaze


def test_main_reports_bad_flags_with_exit_code_2(capsys):
    from opal_jax.cli import main as cli

    assert cli(["offline", "--method", "nope"]) == 2
    assert "choose one of" in capsys.readouterr().err


def test_help_prints_each_flags_docstring_and_default(capsys):
    with pytest.raises(SystemExit):
        offline.parse_args(["--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "IQL expectile tau of the value loss. (default: the env/method preset)" in out
    assert "99.9% quantile" in out  # a literal % survives argparse's formatting
    assert "--eval-seed EVAL_SEED key of the evaluation episodes" in out and "(default: 12345)" in out
    assert "--seeds SEEDS seeds, trained together in one vmapped jit. (default: 0)" in out
    assert "--tag TAG results file name; default: the method (+ _z<dim> when dim z != 8). " in out


def _tiny_pointmaze_dataset(path):
    """A few short random-walk episodes in PointMaze's layout (obs xy+vel, 2-d actions)."""
    from opal_jax.data.dataset import Dataset
    from opal_jax.data.writers import write_d4rl

    rng = np.random.default_rng(0)
    eps = []
    for e in range(6):
        T = 40
        a = np.clip(rng.normal(0, 0.5, (T, 2)), -1, 1).astype(np.float32)
        xy = np.array([0.0, 0.0]) + np.cumsum(0.1 * a, 0)
        obs = np.concatenate([xy, a], 1).astype(np.float32)
        r = np.zeros(T, np.float32)
        term = np.zeros(T, bool)
        if e % 2 == 0:
            r[-1], term[-1] = 1.0, True
        eps.append({"observations": obs, "actions": a, "rewards": r, "terminals": term,
                    "timeouts": ~term & (np.arange(T) == T - 1)})
    write_d4rl(Dataset.from_episodes(eps), path)
    return path


TINY = ["--num-updates", "20", "--eval-every", "10", "--eval-episodes", "3", "--log-every", "10",
        "--batch-size", "16", "--actor-hidden", "16", "--critic-hidden", "16", "--no-progress"]


@pytest.mark.slow
@pytest.mark.timeout(1800)  # ~1 min of CPU; generous for a machine shared with other jobs
def test_cli_smoke_cql_opal_and_bc_then_table(tmp_path):
    from opal_jax.cli import main as cli

    data = _tiny_pointmaze_dataset(str(tmp_path / "tiny.hdf5"))
    res = str(tmp_path / "results")
    common = ["--env", "pointmaze-umaze-diverse", "--dataset", data, "--results-dir", res, *TINY]
    # two methods in one call: the dataset is loaded once
    assert cli(["offline", "--method", "cql_opal,bc", "--seeds", "0,1", "--c", "4", "--latent-dim", "2",
                "--pretrain-updates", "10", "--pretrain-batch", "8", "--pretrain-hidden", "8",
                "--finetune-updates", "10", "--run-dir", str(tmp_path / "runs"), *common]) == 0
    out = json.load(open(os.path.join(res, "pointmaze-umaze-diverse", "cql_opal_z2.json")))
    assert out["seeds"] == [0, 1] and len(out["final_success"]) == 2
    assert out["curves"]["step"] == [10, 20] and np.shape(out["curves"]["success"]) == (2, 2)
    assert out["high_level_discount"] == pytest.approx(0.99 ** 4)
    assert all(os.path.exists(p) for p in out["plots"])
    assert out["command"].startswith("python -m opal_jax offline")
    lo, hi = out["critic_check"]["return_bounds"]  # the preset's r - 1 with gamma 0.99
    assert (lo, hi) == pytest.approx((-100.0, 0.0)) and len(out["critic_check"]["q"]) == 2
    # beside Q: the data's own return under r - 1, over the window starts the critic trains on (c = 4)
    from opal_jax.data.loaders import load_dataset
    from opal_jax.data.relabel import behaviour_returns, high_level_starts

    ds = load_dataset(data)
    mc = behaviour_returns(ds, 0.99, 1.0, -1.0, rows=high_level_starts(ds, 4))
    assert out["critic_check"]["behaviour_return"] == pytest.approx(float(np.mean(mc)))
    assert -100.0 < out["critic_check"]["behaviour_return"] < 0.0

    bc = json.load(open(os.path.join(res, "pointmaze-umaze-diverse", "bc.json")))
    assert bc["method"] == "bc" and len(bc["final_success"]) == 2
    assert bc["critic_check"] is None  # BC has no critic
    assert bc["integrator"] is None and bc["config"]["integrator"] is None  # the ball has no integrator choice
    md = table.render(res)
    assert "| pointmaze-umaze-diverse |" in md and "BC" in md and "cql_opal_z2" in md

    # the finished CQL+OPAL run evaluated again with z picked by the critic among prior samples
    res2 = str(tmp_path / "results_prior_q")
    assert cli(["offline", "--method", "cql_opal", "--seeds", "0,1", "--c", "4", "--latent-dim", "2",
                "--pretrain-updates", "10", "--pretrain-batch", "8", "--pretrain-hidden", "8",
                "--finetune-updates", "10", "--run-dir", str(tmp_path / "runs"), *common,
                "--eval-policy", "prior_q", "--eval-candidates", "4", "--eval-replan", "2", "--results-dir", res2]) == 0
    pq = json.load(open(os.path.join(res2, "pointmaze-umaze-diverse", "cql_opal_z2.json")))
    assert pq["eval_policy"] == "prior_q" and pq["config"]["eval_candidates"] == 4 and pq["eval_replan"] == 2
    assert pq["updates_done"] == 20 and pq["curves"]["step"] == [20]
    assert all(0.0 <= x <= 1.0 for x in pq["final_success"]) and len(pq["final_success"]) == 2
    assert json.load(open(os.path.join(res, "pointmaze-umaze-diverse", "cql_opal_z2.json"))) == out
    # one shared set of primitives (--primitives DIR) for both seeds, evaluated with prior_q from the start
    # (the evaluation flags of the call above: the same evaluator, compiled once)
    shared = os.path.join(tmp_path, "runs", "cql_opal_z2", "pretrain", "primitives", "seed_0")
    assert cli(["offline", "--method", "cql_opal", "--seeds", "0,1", "--tag", "shared", "--primitives", shared,
                "--c", "4", "--latent-dim", "2",
                "--finetune-updates", "10", "--run-dir", str(tmp_path / "runs"), *common, "--num-updates", "10",
                "--eval-policy", "prior_q", "--eval-candidates", "4", "--eval-replan", "2", "--results-dir", res2]) == 0
    sh = json.load(open(os.path.join(res2, "pointmaze-umaze-diverse", "shared.json")))
    assert sh["eval_policy"] == "prior_q" and sh["curves"]["step"] == [10] and len(sh["final_success"]) == 2
    assert sh["eval_replan"] == 2 and sh["config"]["eval_candidates"] == 4
    # the task policy's bound of z swept (seed 0): each value's runs train in their own box, and
    # the 2-box file equals seed 0 of a plain run with --z-scale 2 (seeds 0 and 1: two runs, as the
    # sweep and the call above, so its programs have their shapes)
    zs = ["offline", "--method", "cql_opal", "--primitives", shared, "--c", "4", "--latent-dim", "2",
          "--finetune-updates", "10", "--run-dir", str(tmp_path / "runs"), *common, "--num-updates", "10"]
    assert cli([*zs, "--seeds", "0", "--tag", "zs", "--sweep", "z_scale=0.5,2"]) == 0
    assert cli([*zs, "--seeds", "0,1", "--tag", "z2", "--z-scale", "2"]) == 0
    got = {v: json.load(open(os.path.join(res, "pointmaze-umaze-diverse", f"{t}.json")))
           for v, t in ((0.5, "zs_z_scale0.5"), (2.0, "zs_z_scale2"), ("solo", "z2"))}
    for v in (0.5, 2.0):
        assert got[v]["z_scale"] == [v] and got[v]["learner_hparams"]["action_scale"] == v
        assert got[v]["seeds"] == [0]
    assert got["solo"]["z_scale"] == [2.0, 2.0] and got["solo"]["seeds"] == [0, 1]
    np.testing.assert_allclose(got[2.0]["critic_check"]["q"], got["solo"]["critic_check"]["q"][:1], rtol=1e-4)
    assert not np.allclose(got[0.5]["critic_check"]["q"], got[2.0]["critic_check"]["q"])
    with pytest.raises(ConfigError, match="--sweep"):
        offline.resolve(offline.parse_args(["--method", "cql", "--sweep", "z_scale=1,2"]))  # raw actions stay in [-1, 1]
    # other weights saved at the same --primitives path: the finished 'shared' run is not read back
    # or resumed onto them; the run dir refuses, naming the record (its own pretrained set is recorded too)
    rec = json.load(open(os.path.join(tmp_path, "runs", "cql_opal_z2", "primitives.json")))["primitives"]
    assert len(rec) == 2 and rec[0] != rec[1]  # one set per seed
    shutil.copytree(os.path.join(os.path.dirname(shared), "seed_1"), shared, dirs_exist_ok=True)
    again = ["offline", "--method", "cql_opal", "--seeds", "0,1", "--tag", "shared", "--primitives", shared, "--c", "4",
             "--latent-dim", "2", "--finetune-updates", "10", "--run-dir", str(tmp_path / "runs"), *common,
             "--num-updates", "10", "--eval-policy", "prior_q", "--eval-candidates", "4", "--eval-replan", "2",
             "--results-dir", res2]
    with pytest.raises(ConfigError, match="other settings \\(primitives: \\["):
        offline.run(offline.parse_args(again[1:]))


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_a_sweep_trains_each_value_with_every_seed_in_one_jit_and_each_equals_its_solo_run(tmp_path, capsys):
    """--sweep cql_weight=0.5,5 with seeds 0, 1 (fixed weight): four runs in one jit, one results file per value.
    The weight-5 file equals the plain run with --cql-weight 5 (same seeds, keys and batches);
    each run's critic loss carries its own weight; the same command again is a finished run."""
    from opal_jax.cli import main as cli

    data = _tiny_pointmaze_dataset(str(tmp_path / "tiny.hdf5"))
    res = str(tmp_path / "results")
    common = ["offline", "--env", "pointmaze-umaze-diverse", "--dataset", data, "--results-dir", res,
              "--method", "cql", "--seeds", "0,1", "--lagrange", "false", "--run-dir", str(tmp_path / "runs"), *TINY]
    sweep = [*common, "--tag", "w", "--sweep", "cql_weight=0.5,5"]
    assert cli(sweep) == 0
    env_dir = os.path.join(res, "pointmaze-umaze-diverse")
    lo, hi = (json.load(open(os.path.join(env_dir, f"w_cql_weight{v}.json"))) for v in ("0.5", "5"))
    assert cli([*common, "--tag", "solo5", "--cql-weight", "5"]) == 0
    solo = json.load(open(os.path.join(env_dir, "solo5.json")))
    for r, w in ((lo, 0.5), (hi, 5.0)):
        assert r["seeds"] == [0, 1] and len(r["final_success"]) == 2 and r["learner_hparams"]["cql_weight"] == w
        assert r["sweep"] == {"name": "cql_weight", "value": w, "files": ["w_cql_weight0.5", "w_cql_weight5"],
                              "run_dir_tag": "w"}
        assert np.shape(r["curves"]["success"]) == (2, 2) and len(r["critic_check"]["q"]) == 2
        assert r["timings"]["runs_in_one_jit"] == 4 and all(os.path.exists(p) for p in r["plots"])
    assert os.path.exists(os.path.join(env_dir, "w_sweep.png"))  # both values' curves in one picture
    assert solo["learner_hparams"]["cql_weight"] == 5.0 and "sweep" not in solo
    np.testing.assert_allclose(hi["critic_check"]["q"], solo["critic_check"]["q"], rtol=1e-4)
    assert hi["curves"] == solo["curves"] and hi["final_success"] == solo["final_success"]
    # each run trained with its own weight: with a fixed weight the critic loss is the TD loss plus
    # w * (the gap summed over the twin Qs), so (critic_loss - td_loss) / (2 * cql_gap) = w (the
    # chunk averages keep that ratio: every term is linear)
    from opal_jax.train.logging import read_csv

    rows = [r for r in read_csv(str(tmp_path / "runs" / "w" / "offline" / "cql.csv")) if int(r["step"]) == 20]
    w = {int(r["run"]): (float(r["critic_loss"]) - float(r["td_loss"])) / (2 * float(r["cql_gap"])) for r in rows}
    assert [w[i] for i in range(4)] == pytest.approx([0.5, 0.5, 5.0, 5.0], rel=1e-3)
    capsys.readouterr()
    assert cli(sweep) == 0
    out = capsys.readouterr().out
    assert "w_cql_weight0.5: " in out and "w_cql_weight5: " in out and out.count("nothing to do") == 2
    assert offline.run(offline.parse_args(sweep[1:]), sweep[1:])["results"][1] == hi
    assert "w_cql_weight5" in table.render(res)


def test_success_curves_merge_earlier_calls_from_the_eval_csv(tmp_path):
    from experiments.offline import success_curves

    path = tmp_path / "m_eval.csv"
    path.write_text("step,run,eval/success,eval/final_distance\n10,0,0.0,5\n10,1,0.5,4\n20,0,0.25,3\n20,1,0.75,2\n")
    this_call = {20: {"success": np.array([[1.0, 0.0], [1.0, 1.0]])}, 30: {"success": np.array([[1.0], [0.0]])}}
    out = success_curves(str(path), this_call, 2)
    assert out["step"] == [10, 20, 30]
    assert out["success"] == [[0.0, 0.5, 1.0], [0.5, 1.0, 0.0]]  # this call's step 20 wins over the CSV's
    assert success_curves(str(tmp_path / "missing.csv"), this_call, 2)["step"] == [20, 30]
    # a run evaluated both ways: each curve reads its own column, blanks (the other policy's rows) skipped
    both = tmp_path / "both_eval.csv"
    both.write_text("step,run,eval/success,eval/success_sampled\n10,0,0.5,\n10,1,0.25,\n20,0,,1.0\n20,1,,0.75\n")
    assert success_curves(str(both), {}, 2) == {"step": [10], "success": [[0.5], [0.25]]}
    assert success_curves(str(both), {}, 2, key="eval/success_sampled") == {"step": [20], "success": [[1.0], [0.75]]}


def test_table_last_k_averages_each_seeds_last_evaluations(tmp_path):
    d = tmp_path / "res" / "pointmaze-umaze-diverse"
    d.mkdir(parents=True)
    r = {"final_success": [0.2, 0.6], "curves": {"step": [1, 2, 3], "success": [[1.0, 0.0, 0.2], [0.0, 1.0, 0.6]]}}
    (d / "cql_opal.json").write_text(json.dumps(r))
    (d / "bc.json").write_text(json.dumps({"final_success": [0.5, 0.5]}))  # no curves: the final value
    assert table.seed_success(r) == [0.2, 0.6]
    assert table.seed_success(r, 2) == pytest.approx([0.1, 0.8])
    assert table.seed_success(r, 4) == [0.2, 0.6]  # fewer evaluations than asked: the final value
    md = table.render(str(tmp_path / "res"), with_details=False, last=2)
    assert "| 45.0 +- 35.0 (2) |" in md and "| 50.0 +- 0.0 (2) |" in md and "last 2 evaluations" in md
    assert "| 40.0 +- 20.0 (2) |" in table.render(str(tmp_path / "res"), with_details=False)
    with pytest.raises(SystemExit):
        table.main(["--results-dir", str(tmp_path / "res"), "--last", "0"])


def test_table_names_rows_by_file_so_a_renamed_copy_does_not_replace_the_original(tmp_path, capsys):
    d = tmp_path / "res" / "pointmaze-umaze-diverse"
    d.mkdir(parents=True)
    (d / "cql_opal.json").write_text(json.dumps({"tag": "cql_opal", "final_success": [0.2, 0.6]}))
    # more seeds of the same method, copied under another name: the tag inside is still cql_opal
    (d / "cql_opal_s4to7.json").write_text(json.dumps({"tag": "cql_opal", "final_success": [1.0, 0.0]}))
    md = table.render(str(tmp_path / "res"), with_details=False)
    offline_part, other_part = md.split("### Other experiments")
    assert "| pointmaze-umaze-diverse | 40.0 +- 20.0 (2) |" in offline_part
    assert "| pointmaze-umaze-diverse | cql_opal_s4to7 | 50.0 +- 50.0 (2) | 2 |" in other_part
    # a file copied into another env's directory is listed under that directory, with a warning
    d2 = tmp_path / "res" / "pointmaze-large-diverse"
    d2.mkdir()
    (d2 / "bc.json").write_text(json.dumps({"env": "pointmaze-umaze-diverse", "final_success": [0.5]}))
    md = table.render(str(tmp_path / "res"), with_details=False)
    assert "| pointmaze-large-diverse | 50.0 +- 0.0 (1) |" in md
    assert "says env 'pointmaze-umaze-diverse'" in capsys.readouterr().err


def test_table_pool_merges_later_seed_files_into_their_method_row(tmp_path, capsys):
    d = tmp_path / "res" / "pointmaze-umaze-diverse"
    d.mkdir(parents=True)

    def write(name, seeds, final, curve, episodes=100):
        (d / name).write_text(json.dumps({"tag": "cql_opal", "seeds": seeds, "final_success": final,
                                          "eval_episodes": episodes, "wall_clock_s": 10.0,
                                          "curves": {"step": [1, 2], "success": curve}}))

    write("cql_opal.json", [0, 1], [0.2, 0.6], [[0.0, 0.2], [0.2, 0.6]])
    write("cql_opal_s2to3.json", [2, 3], [1.0, 0.0], [[0.6, 1.0], [1.0, 0.0]])
    write("iql_s5.json", [5], [0.5], [[0.5, 0.5]])  # no iql.json to pool into: its own row
    res = str(tmp_path / "res")
    unpooled = table.render(res, with_details=False)
    assert "| 40.0 +- 20.0 (2) |" in unpooled and "| cql_opal_s2to3 | 50.0 +- 50.0 (2) |" in unpooled
    md = table.render(res, with_details=False, pool=True)
    # 4 seeds: 0.2, 0.6, 1.0, 0.0 -> mean 45, population std sqrt(0.1475) = 38.4
    assert "| pointmaze-umaze-diverse | 45.0 +- 38.4 |" in md and "cql_opal_s2to3 |" not in md.split("Pooled")[0]
    assert "| iql_s5 | 50.0 +- 0.0 (1) |" in md
    assert "cql_opal = cql_opal.json + cql_opal_s2to3.json (4 seeds)" in md
    # last 2 evaluations from each file's own curves: 0.1, 0.4, 0.8, 0.5
    assert "| pointmaze-umaze-diverse | 45.0 +- 25.0 |" in table.render(res, with_details=False, last=2, pool=True)
    # the per-run table still lists every file
    assert table.render(res, pool=True).count("| cql_opal") == 2
    write("cql_opal_s1to2.json", [1, 2], [0.0, 0.0], [[0.0, 0.0], [0.0, 0.0]])  # seed 1 twice
    assert table.main(["--results-dir", res, "--pool"]) == 2
    assert "share seeds" in capsys.readouterr().err
    (d / "cql_opal_s1to2.json").unlink()
    write("cql_opal_s8.json", [8], [0.0], [[0.0, 0.0]], episodes=20)
    with pytest.raises(ValueError, match="episodes"):
        table.render(res, pool=True)


def _no_bare_constants(token):
    raise AssertionError(f"results file holds the non-JSON token {token}")


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_cli_time_limit_stops_early_and_the_same_command_resumes(tmp_path, capsys):
    from opal_jax.cli import main as cli

    data = _tiny_pointmaze_dataset(str(tmp_path / "tiny.hdf5"))
    res = str(tmp_path / "results")
    # BC on the smoke test's data, seeds and TINY flags: in one process its chunk and evaluator
    # (memoised on the setting) are the ones that test compiled. Evaluated at the end only.
    argv = ["offline", "--env", "pointmaze-umaze-diverse", "--dataset", data, "--results-dir", res,
            "--method", "bc", "--seeds", "0,1", "--run-dir", str(tmp_path / "runs"), *TINY, "--num-updates", "40",
            "--eval-every", "40"]
    # a budget the evaluation's reserve already spends (however fast the compiled programs come):
    # one chunk (10 updates), evaluated, checkpointed
    assert cli([*argv, "--time-limit", "0.001", "--eval-reserve", "5"]) == 0
    cut = json.load(open(os.path.join(res, "pointmaze-umaze-diverse", "bc.json")))
    assert cut["updates_done"] == 10 and cut["stopped_by_time_limit"] is True
    assert cut["curves"]["step"] == [10]
    assert cli(argv) == 0
    done = json.load(open(os.path.join(res, "pointmaze-umaze-diverse", "bc.json")))
    assert done["updates_done"] == 40 and done["stopped_by_time_limit"] is False
    assert done["curves"]["step"] == [10, 40]  # the cut call's evaluation is kept
    assert [c["updates_reached"] for c in done["calls"]] == [10, 40]  # both calls on record
    assert done["wall_clock_s_total"] == pytest.approx(sum(c["wall_clock_s"] for c in done["calls"]))
    assert "| bc | cpu" in table.render(res) and "| 40 | 2 |" in table.render(res)
    # the finished run again, under another time limit: nothing to train or evaluate, the file stays
    capsys.readouterr()
    assert cli([*argv, "--time-limit", "600"]) == 0
    assert "finished at 40 updates; nothing to do" in capsys.readouterr().out
    assert json.load(open(os.path.join(res, "pointmaze-umaze-diverse", "bc.json"))) == done
    assert offline.finished_run(offline.parse_args(argv[1:]))[0][1] == done
    assert offline.finished_run(offline.parse_args([*argv[1:], "--eval-episodes", "4"])) is None  # evaluates again
    assert offline.finished_run(offline.parse_args([*argv[1:], "--num-updates", "50"])) is None  # trains on
    # the finished run evaluated again with sampled actions, into another results dir: one curve
    # point (the mode's evaluations in the CSV are not mixed in), nothing trained, the CSV untouched
    csv = tmp_path / "runs" / "bc" / "offline" / "bc_eval.csv"
    before = csv.read_text()
    res2 = str(tmp_path / "results_sampled")
    assert offline.finished_run(offline.parse_args([*argv[1:], "--eval-policy", "sample"])) is None
    assert cli([*argv, "--eval-policy", "sample", "--results-dir", res2]) == 0
    again_text = open(os.path.join(res2, "pointmaze-umaze-diverse", "bc.json")).read()
    again = json.loads(again_text, parse_constant=_no_bare_constants)  # strict JSON: no NaN token
    assert again["timings"]["updates_per_s_per_seed"] is None  # nothing trained: no rate, null
    assert again["eval_policy"] == "sample" and again["config"]["eval_policy"] == "sample"
    assert again["updates_done"] == 40 and again["curves"]["step"] == [40]
    assert csv.read_text() == before
    assert json.load(open(os.path.join(res, "pointmaze-umaze-diverse", "bc.json"))) == done
    # another training setting under the same tag is refused, not resumed; the results stay
    assert cli([*argv, "--num-updates", "50", "--actor-lr", "0.01"]) == 2
    assert json.load(open(os.path.join(res, "pointmaze-umaze-diverse", "bc.json"))) == done
    # the results file with no run behind it (a fresh clone's tracked results): trains from scratch
    shutil.rmtree(tmp_path / "runs")
    assert offline.finished_run(offline.parse_args(argv[1:])) is None


def test_relabel_all_samples_each_seeds_z_from_its_own_seed(tmp_path):
    """With z_mode="sample" and one set of primitives per seed, seed 3's D_hi is the same whether
    it runs alone or beside seed 1 (its key is folded with the seed, not with its list position);
    a shared set gives the same D_hi whatever the number of seeds."""
    from opal_jax.agents.opal import OPALConfig, init_params
    from opal_jax.data.dataset import Dataset
    from opal_jax.primitives import Primitives

    rng = np.random.default_rng(0)
    eps = [{"observations": rng.normal(size=(12, 4)).astype(np.float32),
            "actions": rng.uniform(-1, 1, (12, 2)).astype(np.float32),
            "rewards": np.zeros(12, np.float32), "terminals": np.zeros(12, bool),
            "timeouts": np.arange(12) == 11} for _ in range(2)]
    ds = Dataset.from_episodes(eps)
    ocfg = OPALConfig(obs_dim=4, act_dim=2, c=4, latent_dim=2, hidden=8, gru_layers=1)
    prim = {s: Primitives(params=init_params(jax.random.PRNGKey(s), ocfg), config=ocfg) for s in (1, 3)}
    key = jax.random.PRNGKey(7)
    cfg = lambda seeds, **kw: offline.OfflineConfig(seeds=seeds, c=4, latent_dim=2, z_mode="sample", z_scale=2.0,
                                                    discount=0.99, **kw)
    solo, _, _ = offline.relabel_all([prim[3]], ds, cfg((3,)), key)
    pair, _, _ = offline.relabel_all([prim[1], prim[3]], ds, cfg((1, 3)), key)
    np.testing.assert_array_equal(np.asarray(pair.z[1]), np.asarray(solo.z[0]))
    # and the samples are samples: seed 1 and seed 3 (different encoders, different keys) differ
    assert not np.allclose(np.asarray(pair.z[0]), np.asarray(pair.z[1]))
    # one shared set (--primitives naming a saved set): the same D_hi for one seed as for two
    prim[3].save(str(tmp_path / "shared"))
    one, _, _ = offline.relabel_all([prim[3]], ds, cfg((3,), primitives=str(tmp_path / "shared")), key)
    two, _, _ = offline.relabel_all([prim[3]], ds, cfg((1, 3), primitives=str(tmp_path / "shared")), key)
    np.testing.assert_array_equal(np.asarray(one.z), np.asarray(two.z))


def test_data_rows_map_runs_to_their_own_or_the_shared_set_of_primitives():
    assert offline.data_rows(4, 4).tolist() == [0, 1, 2, 3]  # one set per seed
    assert offline.data_rows(4, 1).tolist() == [0, 0, 0, 0]  # one shared set
    assert offline.data_rows(3, 1).dtype == np.int32


def test_each_set_of_primitives_gets_its_own_z_bound(monkeypatch):
    """The default --z-scale is per set of primitives (the 99.9 % quantile of its own |z|, rounded
    up to 0.5), so a seed's bound does not depend on its companions; --z-scale sets every bound."""
    from types import SimpleNamespace

    import opal_jax.data.relabel as R

    rng = np.random.default_rng(0)
    M = 2000

    def fake_relabel(prim, ds, c, discount, z_mode, key):  # prim = the half-width of its latents
        z = rng.uniform(-prim, prim, (M, 2)).astype(np.float32)
        hi = SimpleNamespace(observations=np.zeros((M, 3), np.float32), actions=z, rewards=np.zeros(M),
                             next_observations=np.zeros((M, 3)), dones=np.zeros(M), discount_sum=np.ones(M))
        lo = SimpleNamespace(observations=np.zeros((M, 3)), actions=np.zeros((M, 2)),
                             index=np.zeros((M, 4), int), mask=np.ones((M, 4)))
        return hi, lo

    monkeypatch.setattr(R, "relabel", fake_relabel)
    cfg = offline.OfflineConfig(seeds=(1, 3), c=4, latent_dim=2, discount=0.99)
    key = jax.random.PRNGKey(0)
    assert offline.relabel_all([3.7, 0.8], None, cfg, key)[2] == [4.0, 1.0]  # pooled would be [4, 4]
    assert offline.relabel_all([0.8], None, dataclasses.replace(cfg, seeds=(3,)), key)[2] == [1.0]
    assert offline.relabel_all([3.7, 0.8], None, dataclasses.replace(cfg, z_scale=2.5), key)[2] == [2.5, 2.5]


def test_cql_opal_seed_with_its_own_bound_in_a_vmap_equals_its_solo_run():
    """Two seeds with latent bounds 4 and 1 in one vmapped init + update: seed 1's state and its
    policy's actions equal seed 1 built alone with bound 1; each policy stays inside its own box."""
    import jax.numpy as jnp

    from opal_jax.data.relabel import Transitions

    cfg = offline.resolve(offline.parse_args(["--method", "cql_opal", "--actor-hidden", "8", "--critic-hidden", "8",
                                              "--batch-size", "16", "--latent-dim", "2"]))
    init_p, update_p, params_of, act, _, _ = offline.build_learner(cfg, 3, 2, latent=True, z_scales=[4.0, 1.0])
    init_s, update_s, params_of_s, act_s, _, _ = offline.build_learner(cfg, 3, 2, latent=True, z_scales=[1.0])
    rng = np.random.default_rng(0)
    B = 16
    batch = Transitions(observations=jnp.asarray(rng.normal(size=(B, 3)), jnp.float32),
                        actions=jnp.asarray(rng.uniform(-1, 1, (B, 2)), jnp.float32),
                        rewards=jnp.asarray(rng.random(B), jnp.float32),
                        next_observations=jnp.asarray(rng.normal(size=(B, 3)), jnp.float32),
                        dones=jnp.zeros(B), discount_sum=jnp.full(B, 3.0))
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    # each side one jit, as training runs them (op by op, the update alone took ~40 s of compiles)
    many = jax.jit(jax.vmap(init_p))(keys, jnp.arange(2))
    solo = jax.jit(init_s)(keys[1], 0)
    np.testing.assert_allclose(np.asarray(many.hparams.action_scale), [4.0, 1.0])
    k = jax.random.PRNGKey(5)
    many, _ = jax.jit(jax.vmap(update_p, in_axes=(0, None, None)))(many, batch, k)
    solo, _ = jax.jit(update_s)(solo, batch, k)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a[1], b, rtol=1e-5, atol=1e-6), many, solo)
    obs = jnp.asarray(rng.normal(size=(50, 3)) * 30, jnp.float32)  # far out: the tanh saturates
    a_many = jax.jit(lambda m: jax.vmap(lambda p: act(p, obs))(jax.vmap(params_of)(m)))(many)
    np.testing.assert_allclose(a_many[1], jax.jit(lambda s: act_s(params_of_s(s), obs))(solo), rtol=1e-5, atol=1e-6)
    assert float(jnp.max(jnp.abs(a_many[1]))) <= 1.0 and float(jnp.max(jnp.abs(a_many[0]))) <= 4.0
    assert float(jnp.max(jnp.abs(a_many[0]))) > 1.0  # seed 0's box really is wider


@pytest.mark.parametrize("method,latent", [("cql_opal", True), ("cql", False), ("iql", False), ("bc", False)])
def test_act_takes_the_mode_without_a_key_and_samples_in_the_box_with_one(method, latent):
    """--eval-policy sample: `act(params, obs, key)` draws from the policy (reproducibly under a
    key, spread around the mode), inside the action box (the latent bound 3 for CQL+OPAL, [-1, 1]
    for raw actions); without a key it is the mode, as every default evaluation acts."""
    import jax.numpy as jnp

    cfg = offline.resolve(offline.parse_args(["--method", method, "--actor-hidden", "8", "--critic-hidden", "8",
                                              "--batch-size", "16", "--latent-dim", "2"]))
    init, _, params_of, act, _, _ = offline.build_learner(cfg, 3, 2, latent=latent, z_scales=[3.0])
    params = params_of(init(jax.random.PRNGKey(0), 0))
    obs = jnp.asarray(np.random.default_rng(0).normal(size=(2000, 3)), jnp.float32)
    mode = np.asarray(act(params, obs))
    k = jax.random.PRNGKey(1)
    drawn = np.asarray(jax.vmap(lambda o, kk: act(params, o, kk))(obs, jax.random.split(k, obs.shape[0])))
    again = np.asarray(jax.vmap(lambda o, kk: act(params, o, kk))(obs, jax.random.split(k, obs.shape[0])))
    np.testing.assert_array_equal(drawn, again)
    bound = 3.0 if latent else 1.0
    assert np.abs(drawn).max() <= bound + 1e-5 and np.abs(mode).max() <= bound + 1e-5
    assert np.abs(drawn - mode).mean() > 0.05  # really drawn (a fresh policy's std is ~1)
    assert np.abs(np.mean(drawn - mode)) < 0.1 * bound  # around the mode, not off to one side


def test_prior_q_picks_the_prior_sample_the_critic_rates_highest_inside_the_box():
    """--eval-policy prior_q: the z returned is one of the K prior samples (the same draws under
    the same key), clipped to the task policy's bound, and no other sample has a higher min-Q."""
    import jax.numpy as jnp

    from opal_jax.agents import cql, opal

    cfg = offline.resolve(offline.parse_args(["--method", "cql_opal", "--actor-hidden", "8", "--critic-hidden", "8",
                                              "--batch-size", "16", "--latent-dim", "2"]))
    init, _, _, _, lcfg, _ = offline.build_learner(cfg, 3, 2, latent=True, z_scales=[0.7])
    state = init(jax.random.PRNGKey(0), 0)
    pcfg = opal.OPALConfig(obs_dim=3, act_dim=2, c=4, latent_dim=2, hidden=8, gru_layers=1)
    prior = opal.init_params(jax.random.key(1), pcfg)["prior"]
    K = 32
    act = offline.prior_q_act(lcfg, pcfg, K)
    assert offline.prior_q_act(lcfg, pcfg, K) is act  # memoised: one evaluator compile per setting
    obs, key = jnp.asarray([0.3, -1.2, 2.0]), jax.random.PRNGKey(5)
    z = np.asarray(act((state.critic_params, state.hparams.action_scale, prior), obs, key))
    mu, log_std = opal.prior({"prior": prior}, pcfg, obs)
    cands = np.clip(np.asarray(mu + jnp.exp(log_std) * jax.random.normal(key, (K, 2))), -0.7, 0.7)
    _, critic = cql.networks(lcfg)
    q = np.asarray(cql._q_min(critic, state.critic_params, jnp.broadcast_to(obs, (K, 3)), jnp.asarray(cands)))
    assert np.abs(z).max() <= 0.7 + 1e-6
    i = int(np.argmin(np.abs(cands - z).sum(-1)))
    np.testing.assert_allclose(z, cands[i], atol=1e-6)  # one of the draws ...
    assert q[i] >= q.max() - 1e-5  # ... the best-rated one
    assert len({tuple(np.round(c, 5)) for c in cands}) > 1 and q.max() > q.min()  # a real choice


def test_the_same_setting_builds_the_same_functions_so_a_resume_reuses_its_compilation():
    """build_learner, the step and init wrappers, the evaluator and the fine-tuning step are
    memoised on their setting: train/loop's jit memo is keyed on these function objects, so a
    second `run` with the same training flags (a resume in one process) compiles nothing new.
    Flags that do not train (time limit, tag) share them; a training flag gets new ones."""
    from opal_jax.agents.opal import OPALConfig

    cfg = offline.resolve(offline.parse_args(["--method", "cql_opal", "--latent-dim", "2", "--eval-episodes", "2"]))
    init, update, _, act, _, _ = offline.build_learner(cfg, 3, 2, latent=True, z_scales=[4.0, 1.0])
    cut = dataclasses.replace(cfg, time_limit=5.0, tag="other")
    again = offline.build_learner(cut, 3, 2, latent=True, z_scales=(4.0, 1.0))
    assert again[:4] == offline.build_learner(cfg, 3, 2, latent=True, z_scales=[4.0, 1.0])[:4]
    assert (again[0], again[1], again[3]) == (init, update, act)
    assert offline.run_state_init(init) is offline.run_state_init(again[0])
    assert offline.stacked_step_fn(update, 16) is offline.stacked_step_fn(again[1], 16)
    assert offline.stacked_step_fn(update, 32) is not offline.stacked_step_fn(update, 16)
    pcfg = OPALConfig(obs_dim=3, act_dim=2, c=4, latent_dim=2, hidden=8, gru_layers=1)
    assert offline.make_evaluator(cfg, act, prim_config=pcfg)[0] is offline.make_evaluator(
        cut, again[3], prim_config=dataclasses.replace(pcfg))[0]
    assert offline._finetune_step(pcfg, 8) is offline._finetune_step(dataclasses.replace(pcfg), 8)
    # another training setting: new functions (and so a new compilation)
    other = offline.build_learner(dataclasses.replace(cfg, critic_lr=1e-3), 3, 2, latent=True, z_scales=[4.0, 1.0])
    assert other[1] is not update and other[0] is not init
    assert offline.build_learner(cfg, 3, 2, latent=True, z_scales=[2.0, 1.0])[0] is not init
    assert offline.make_evaluator(dataclasses.replace(cfg, eval_episodes=3), act, prim_config=pcfg)[0] is not \
        offline.make_evaluator(cfg, act, prim_config=pcfg)[0]


def test_return_bounds_of_the_shaped_sparse_reward():
    assert offline.return_bounds(1.0, -1.0, 0.99) == pytest.approx((-100.0, 0.0))
    assert offline.return_bounds(10.0, -5.0, 0.99) == pytest.approx((-500.0, 500.0))
    assert offline.return_bounds(1.0, 0.0, 0.9) == pytest.approx((0.0, 10.0))  # 0 to 1 per step
    assert offline.return_bounds(-2.0, 0.0, 0.5) == pytest.approx((-4.0, 0.0))  # a negated reward
    # a terminal step worth -200 (--flip-terminal): the returns that end with it reach down to it
    assert offline.return_bounds(1.0, -1.0, 0.99, -200.0) == pytest.approx((-200.0, 0.0))
    assert offline.return_bounds(10.0, -5.0, 0.99, -50.0) == pytest.approx((-500.0, 500.0))


def _ant_dataset():
    """Two AntMaze-shaped episodes of 20 rows; the second turns over at row 25 (a reward at row 30
    comes after it)."""
    rewards = np.zeros(40, np.float32)
    rewards[[10, 30]] = 1.0
    return flipping_ant_dataset(rewards=rewards)


def test_flip_terminal_ends_the_flipping_episode_with_the_shaped_reward_asked_for():
    from opal_jax.data.relabel import behaviour_returns

    ds = _ant_dataset()
    cfg = offline.OfflineConfig(env="antmaze-medium-diverse", method="cql", reward_scale=10.0, reward_shift=-5.0,
                                flip_terminal=-200.0)
    cut = offline.end_at_flips(cfg, ds)
    np.testing.assert_array_equal(cut.episode_lengths, [20, 5])  # rows 20-24: 24 steps into the flip
    assert cut.terminals[24] and cut.terminals.sum() == 1
    assert 10.0 * cut.rewards[24] - 5.0 == pytest.approx(-200.0)  # shaped, the flag's value
    np.testing.assert_array_equal(cut.rewards[:24], ds.rewards[:24])
    # the data's own return from the flipping episode's first row: four steps of -5, then -200
    g = behaviour_returns(cut, 0.99, 10.0, -5.0)[20]
    assert g == pytest.approx(-5 * (1 + 0.99 + 0.99**2 + 0.99**3) - 200 * 0.99**4)
    assert offline.end_at_flips(dataclasses.replace(cfg, flip_terminal=None), ds) is ds
    # the results file's reward line names the flip's value; BC has no critic, so no line
    assert offline.reward_shaping(cfg) == "r' = 10.0 * r + -5.0; the step into a flip ends the episode with r' = -200"
    assert offline.reward_shaping(dataclasses.replace(cfg, flip_terminal=None)) == "r' = 10.0 * r + -5.0"
    assert offline.reward_shaping(dataclasses.replace(cfg, method="bc")) is None
    for bad, match in ((dict(flip_terminal=float("nan")), "finite"), (dict(method="bc"), "bc"),
                       (dict(reward_scale=0.0), "reward-scale 0")):
        with pytest.raises(ConfigError, match=match):
            offline.resolve(dataclasses.replace(cfg, **bad))
    with pytest.raises(ConfigError, match="AntMaze"):
        offline.end_at_flips(cfg, Dataset.from_arrays(np.zeros((10, 4), np.float32), np.zeros((10, 2), np.float32)))
    # under 10 r - 5 with discount 0.99 never reaching the goal is worth -500: -200 would make a
    # flip the better failure, so resolve warns; -1000 (and -200 under r - 1, where it is -100) does not
    with pytest.warns(UserWarning, match="above the return of never reaching the goal"):
        offline.resolve(dataclasses.replace(cfg, discount=0.99))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        offline.resolve(dataclasses.replace(cfg, discount=0.99, flip_terminal=-1000.0))
        offline.resolve(dataclasses.replace(cfg, discount=0.99, reward_scale=1.0, reward_shift=-1.0))


def test_critic_check_flags_only_the_runs_whose_last_q_is_far_outside_the_bounds():
    hist = [{"step": 1000, "run": 0, "q_data": -5000.0}, {"step": 1000, "run": 1, "q_data": -3000.0},
            {"step": 2000, "run": 0, "q_data": -102.0}, {"step": 2000, "run": 1, "q_data": -3000.0},
            {"step": 2000, "run": 0, "eval/success": 0.5}]
    out = offline.critic_check(hist, 2, (-100.0, 0.0))
    assert "behaviour_return" not in out
    assert offline.critic_check(hist, 2, (-100.0, 0.0), behaviour_return=-99.5)["behaviour_return"] == -99.5
    assert out["metric"] == "q_data" and out["step"] == 2000
    assert out["q"] == [-102.0, -3000.0]  # each run's last logged value, not its worst
    assert out["outside"] == [False, True]  # -102 is inside the 50-unit slack, -3000 is not
    assert offline.critic_check(hist, 2, (-100.0, 0.0), tolerance=0.0)["outside"] == [True, True]
    iql = [{"step": 10, "run": 0, "q": 60.0}]
    assert offline.critic_check(iql, 1, (-100.0, 0.0))["outside"] == [True]  # above the best return
    assert offline.critic_check([{"step": 10, "run": 0, "q": float("nan")}], 1, (-100.0, 0.0))["outside"] == [True]
    assert offline.critic_check([{"step": 10, "run": 0, "bc_loss": 1.0}], 1, (-1.0, 0.0)) is None
    assert offline.critic_check(hist[:1], 2, (-100.0, 0.0)) is None  # run 1 logged nothing


def test_table_marks_a_row_whose_critic_left_the_reward_bounds(tmp_path):
    d = tmp_path / "res" / "pointmaze-umaze-diverse"
    d.mkdir(parents=True)
    check = {"metric": "q_data", "step": 10, "q": [-3000.0, -90.0], "return_bounds": [-100.0, 0.0],
             "tolerance": 0.5, "outside": [True, False]}
    (d / "cql_opal_c1.json").write_text(json.dumps({"final_success": [0.0, 0.0], "critic_check": check}))
    (d / "cql_opal.json").write_text(json.dumps({"final_success": [0.5, 0.5], "critic_check": {**check,
                                                 "outside": [False, False]}}))
    (d / "cql.json").write_text(json.dumps({"final_success": [0.1, 0.1]}))  # a file from before the check
    md = table.render(str(tmp_path / "res"), with_details=False)
    assert "| 0.0 +- 0.0 (2) [Q out 1/2] |" in md and table.CRITIC_NOTE in md
    assert "| 50.0 +- 0.0 (2) |" in md and "| 10.0 +- 0.0 (2) |" in md  # unflagged rows carry no mark
    (d / "cql_opal_c1.json").unlink()
    assert table.CRITIC_NOTE not in table.render(str(tmp_path / "res"), with_details=False)


def test_table_shows_where_a_time_limited_run_stopped(tmp_path):
    d = tmp_path / "res" / "pointmaze-umaze-diverse"
    d.mkdir(parents=True)
    (d / "cql.json").write_text(json.dumps({"final_success": [0.1, 0.3], "updates_done": 161000,
                                            "config": {"num_updates": 1000000}}))
    (d / "iql.json").write_text(json.dumps({"final_success": [0.5, 0.5], "updates_done": 1000000,
                                            "config": {"num_updates": 1000000}}))
    (d / "bc.json").write_text(json.dumps({"final_success": [0.0, 0.0]}))  # says nothing: no mark
    md = table.render(str(tmp_path / "res"), with_details=False)
    assert "| 20.0 +- 10.0 (2) @161k |" in md and table.BUDGET_NOTE in md
    assert "| 50.0 +- 0.0 (2) |" in md and "| 0.0 +- 0.0 (2) |" in md  # finished, or no budget recorded
    assert table.budget_flag({"updates_done": 2_500_000, "config": {"num_updates": 3_000_000}}) == " @2.5M"
    (d / "cql.json").unlink()
    assert table.BUDGET_NOTE not in table.render(str(tmp_path / "res"), with_details=False)


def test_table_json_picks_the_file_of_record_for_a_cell(tmp_path):
    d = tmp_path / "res" / "pointmaze-umaze-diverse"
    d.mkdir(parents=True)
    (d / "cql_opal.json").write_text(json.dumps({"final_success": [0.1, 0.1]}))
    (d / "cql_opal_fixed5.json").write_text(json.dumps({"final_success": [0.9, 0.7]}))
    res = str(tmp_path / "res")
    assert "| 10.0 +- 0.0 (2) |" in table.render(res, with_details=False)
    (d / "table.json").write_text(json.dumps({"columns": {"cql_opal": "cql_opal_fixed5"}}))
    md = table.render(res, with_details=False)
    offline_part, other_part = md.split("### Other experiments")
    assert "| pointmaze-umaze-diverse | 80.0 +- 10.0 (2) · cql_opal_fixed5.json |" in offline_part
    assert "10.0 +- 0.0" not in offline_part and "the cell comes from" in offline_part
    assert "| cql_opal_fixed5 | 80.0 +- 10.0 (2) |" in other_part  # still listed as its own row
    # a bad table.json is an error that names the file, not a silently different table
    (d / "table.json").write_text(json.dumps({"columns": {"cql_opal": "cql_opal_typo"}}))
    with pytest.raises(ValueError, match="table.json.*cql_opal_typo"):
        table.render(res)
    assert table.main(["--results-dir", res]) == 2
    (d / "table.json").write_text(json.dumps({"columns": {"sac": "cql_opal_fixed5"}}))
    with pytest.raises(ValueError, match="'sac' is not a column"):
        table.render(res)
    (d / "table.json").write_text("{not json")
    with pytest.raises(ValueError, match="expected"):
        table.render(res)
