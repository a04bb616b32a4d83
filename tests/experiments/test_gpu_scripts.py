"""The device-call scripts reject bad input before they spend any device time: a bad plan of
experiments/gpu/offline_antmaze.sh, or an unknown INTEGRATOR in any script that sources
physics.sh, exits 2 with its message before the script's setup (wheel install, data) starts; and
physics.sh names the data file Python's `data generate` writes. Each script runs from a copy of
experiments/gpu in a temporary folder, with a `python3` that fails, so nothing is installed or
written in the checkout. The plan's loops of offline_antmaze.sh run with a `python3` that records
each call and writes the files the next step reads: the flags each item gets (its tag, $ARGS_<TAG>,
the primitives, `rest`'s seconds), EVAL_AGAIN's calls, and a second call that finds data and
primitives in place; online_antmaze.sh's and imitation_antmaze.sh's plans likewise."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")

# the scripts' settings, dropped from the caller's environment so each test sets its own
_SCRIPT_VARS = ("CALL_BUDGET", "INTEGRATOR", "PRETRAIN", "PRETRAIN_SEEDS", "PRETRAIN_ARGS", "PRETRAIN_NAME",
                "PRIMITIVES", "EVAL_AGAIN", "SEEDS",
                "EVAL_EVERY", "OUT", "JAX_COMPILATION_CACHE_DIR")


def _install_scripts(tmp_path, stubs: dict[str, str]) -> None:
    """A copy of experiments/gpu in tmp_path and executables `stubs` (name -> text) in tmp_path/stub."""
    shutil.copytree(os.path.join(ROOT, "experiments", "gpu"), tmp_path / "experiments" / "gpu")
    (tmp_path / "stub").mkdir()
    for name, text in stubs.items():
        (tmp_path / "stub" / name).write_text(text)
        (tmp_path / "stub" / name).chmod(0o755)


def _script_env(tmp_path, **env: str) -> dict[str, str]:
    full = {k: v for k, v in os.environ.items() if k not in _SCRIPT_VARS}
    full.update(env, PATH=f"{tmp_path / 'stub'}:{os.environ.get('PATH', '/usr/bin:/bin')}", OUT=str(tmp_path / "out"))
    return full


def run_plan(tmp_path, plan: str, script: str = "offline_antmaze.sh", args: tuple[str, ...] = ("antmaze-medium-diverse",),
             **env: str) -> subprocess.CompletedProcess:
    _install_scripts(tmp_path, {"python3": "#!/bin/sh\necho stub python3 \"$@\"\nexit 1\n"})
    return subprocess.run(["bash", f"experiments/gpu/{script}", *args, plan],
                          cwd=tmp_path, env=_script_env(tmp_path, **env), capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("plan, env, message", [
    ("bad-tag=cql:60", {}, "must be a shell name"),
    ("cql:sixty", {}, "give seconds, or 'rest'"),
    ("cql:rest", {}, "give seconds, or 'rest'"),  # rest without CALL_BUDGET
    ("a=cql:rest b=iql:60", {"CALL_BUDGET": "588"}, "only the last item may take 'rest'"),
    ("a=cql:rest a=cql:rest", {"CALL_BUDGET": "588"}, "only the last item may take 'rest'"),
    ("cql:60", {"INTEGRATOR": "RK4"}, "give every item a tag"),
    ("cql_opal:60", {"PRETRAIN": "100:1000", "PRIMITIVES": "/tmp"}, "set PRETRAIN or PRIMITIVES, not both"),
    ("a=cql:0 b=iql:60", {}, "0 s trains nothing; it is for EVAL_AGAIN"),
    ("a=cql:00 b=iql:60", {}, "0 s trains nothing; it is for EVAL_AGAIN"),  # a number, not a string
])
def test_bad_plans_exit_2_before_setup(tmp_path, plan, env, message):
    proc = run_plan(tmp_path, plan, **env)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert message in proc.stdout
    assert "stub python3" not in proc.stdout  # setup's pip install never ran
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("plan", ["a=cql:60 b=iql:rest", "  cql_opal:240   iql:90 "])
def test_good_plans_pass_the_checks_and_reach_setup(tmp_path, plan):
    """The checks pass; setup starts and stops at the (stub) wheel install with its own exit 1."""
    proc = run_plan(tmp_path, plan, CALL_BUDGET="588")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "offline_antmaze.sh:" not in proc.stdout
    assert "stub python3 -m pip install" in proc.stdout


@pytest.mark.parametrize("script, args, plan", [
    ("offline_antmaze.sh", ("antmaze-medium-diverse",), "a=cql:60"),
    ("online_antmaze.sh", ("prims",), "sac:dense:60:--tag,x"),
    ("pretrain_stages.sh", ("antmaze-medium-diverse",), "1000:60"),
    ("imitation_antmaze.sh", ("antmaze-medium-diverse", "prims"), "bc:x:60"),
])
def test_an_unknown_integrator_exits_2_before_setup(tmp_path, script, args, plan):
    proc = run_plan(tmp_path, plan, script, args, INTEGRATOR="rk4")
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert f"{script}: INTEGRATOR=rk4: give Euler" in proc.stdout
    assert "stub python3" not in proc.stdout


def test_integrator_euler_is_the_default_and_needs_no_tags(tmp_path):
    """INTEGRATOR=Euler names our default physics: untagged items pass (their results are the
    Euler rows), where RK4 asks for tags."""
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    proc = run_plan(tmp_path / "a", "cql:60", INTEGRATOR="Euler")
    assert proc.returncode == 1 and "stub python3 -m pip install" in proc.stdout, proc.stdout + proc.stderr
    proc = run_plan(tmp_path / "b", "sac:dense:60", "online_antmaze.sh", ("prims",), INTEGRATOR="Euler")
    assert proc.returncode == 1 and "stub python3 -m pip install" in proc.stdout, proc.stdout + proc.stderr


@pytest.mark.parametrize("integrator", ["", "Euler", "RK4"])
def test_shell_data_file_is_the_python_default(integrator):
    """physics.sh's `data_file` names the file `data generate` writes by default
    (registry.default_dataset_path), and `runs_dir` keeps RK4 runs apart."""
    from opal_jax.envs.registry import default_dataset_path

    env = {k: v for k, v in os.environ.items() if k != "INTEGRATOR"}
    if integrator:
        env["INTEGRATOR"] = integrator
    out = subprocess.run(["bash", "-c", ". experiments/gpu/physics.sh; data_file antmaze-large-diverse; "
                          "runs_dir antmaze-large-diverse"], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=30, check=True).stdout.split()
    assert out[0] == default_dataset_path("antmaze-large-diverse", integrator or None)
    assert out[1] == ("runs/gpu/antmaze-large-diverse-RK4" if integrator == "RK4" else "runs/gpu/antmaze-large-diverse")


# ----------------------------------------------------------------------------- the plan's loops
# A `python3` that records each call (argv, one JSON line) and plays the part of each command the
# script runs: pip and the wheel import succeed; `data generate` and `pretrain` write their files;
# `offline` writes a results file with `updates_done` 1234 and prints the line the script greps;
# any other `-c` code runs in this interpreter (the script reads updates_done with one).
_RECORDER = r'''#!{python}
import json, os, sys
argv = sys.argv[1:]
with open(os.environ["STUB_LOG"], "a") as f:
    f.write(json.dumps(argv) + "\n")
def flag(name):
    return argv[argv.index(name) + 1]
if argv[:2] == ["-m", "pip"] or (argv[0] == "-c" and argv[1].startswith("import mujoco")):
    sys.exit(0)
if argv[0] == "-c":
    exec(argv[1])
    sys.exit(0)
cmd = argv[2:4] if argv[2] == "data" else argv[2:3]
if cmd == ["data", "generate"]:
    open(flag("--out"), "w").close()
elif cmd == ["pretrain"]:
    run = flag("--run-dir")
    os.makedirs(os.path.join(run, "primitives", "seed_0"))
    for name in ("summary.json", "primitives/seed_0/config.json"):
        with open(os.path.join(run, name), "w") as f:
            json.dump({{"steps_done": 1000}}, f)
    open(os.path.join(run, "pretrain_train.csv"), "w").close()
elif cmd == ["imitation"]:
    print(f"[imitation] {{flag('--methods')}} success per seed [0.5, 0.5, 0.5, 0.5]")
elif cmd == ["online"]:
    print(f"[online] {{flag('--methods')}}: final success per seed [0.5, 0.5]")
elif cmd == ["offline"]:
    env, name = flag("--env"), flag("--tag") if "--tag" in argv else flag("--method")
    res = os.path.join(flag("--results-dir"), env)
    os.makedirs(res, exist_ok=True)
    if "--sweep" in argv:  # one file per value, <tag>_<NAME><value>.json, as `offline --sweep` writes
        key, values = flag("--sweep").split("=")
        for v in values.split(","):
            with open(os.path.join(res, f"{{name}}_{{key}}{{v}}.json"), "w") as f:
                json.dump({{"tag": f"{{name}}_{{key}}{{v}}", "sweep": {{"run_dir_tag": name}}, "updates_done": 4321}}, f)
    else:
        with open(os.path.join(res, name + ".json"), "w") as f:
            json.dump({{"tag": name, "updates_done": 1234}}, f)
    os.makedirs(os.path.join(flag("--run-dir"), name), exist_ok=True)
    open(os.path.join(flag("--run-dir"), name, "train.csv"), "w").close()
    print(f"[offline] {{env}} {{name}}: success 1.0 +- 0.0%")
else:
    sys.exit(f"stub: unexpected call {{argv}}")
'''


def run_recorded(tmp_path, plan: str, script: str = "offline_antmaze.sh",
                 args: tuple[str, ...] = ("antmaze-medium-diverse",), **env: str
                 ) -> tuple[subprocess.CompletedProcess, list[list[str]]]:
    """Run a device script (offline_antmaze.sh unless named) in tmp_path (reused across calls,
    like a warm machine) with the recorder for `python3` and a stub `nvidia-smi`; returns the
    process and the recorded argvs."""
    if not (tmp_path / "experiments").exists():
        _install_scripts(tmp_path, {"python3": _RECORDER.format(python=sys.executable),
                                    "nvidia-smi": "#!/bin/sh\necho 'Stub GPU, 1 MiB'\n"})
    log = tmp_path / "calls.jsonl"
    log.unlink(missing_ok=True)
    proc = subprocess.run(["bash", f"experiments/gpu/{script}", *args, plan], cwd=tmp_path,
                          env=_script_env(tmp_path, **env, STUB_LOG=str(log)), capture_output=True, text=True, timeout=120)
    calls = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    return proc, calls


def _offline_calls(calls):
    return [c for c in calls if c[:3] == ["-m", "opal_jax", "offline"]]


def _value(argv, name):
    return argv[argv.index(name) + 1]


_PER_CALL = ("--num-updates", "--time-limit", "--results-dir", "--eval-policy", "--eval-every")


def _without(argv, flags):
    """argv less the given flags and their values."""
    return [x for i, x in enumerate(argv) if x not in flags and (i == 0 or argv[i - 1] not in flags)]


def test_plan_loop_builds_each_items_flags_and_eval_again_reevaluates(tmp_path):
    """One call: data, pretraining (one set), a tagged cql_opal item with its $ARGS_<TAG> and the
    primitives, a flat cql item on `rest`, then EVAL_AGAIN evaluates each item's saved step again."""
    proc, calls = run_recorded(
        tmp_path, "cql_opal_x=cql_opal:100 cql:rest", CALL_BUDGET="400", PRETRAIN="50:1000", PRETRAIN_SEEDS="0",
        ARGS_cql_opal_x="--cql-weight 5 --lagrange false", EVAL_AGAIN="--eval-policy sample", EVAL_EVERY="7000")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    data = [c for c in calls if c[2:4] == ["data", "generate"]]
    assert len(data) == 1 and _value(data[0], "--out") == "data/antmaze-medium-diverse.hdf5"
    pre = [c for c in calls if c[2:3] == ["pretrain"]]
    assert len(pre) == 1
    assert (_value(pre[0], "--seeds"), _value(pre[0], "--num-updates"), _value(pre[0], "--time-limit")) == ("0", "1000", "50")

    off = _offline_calls(calls)
    assert len(off) == 4  # two trained, two evaluated again
    opal, flat, opal_again, flat_again = off
    assert _value(opal, "--method") == "cql_opal" and _value(opal, "--tag") == "cql_opal_x"
    assert _value(opal, "--cql-weight") == "5" and _value(opal, "--lagrange") == "false"
    assert _value(opal, "--primitives") == "runs/gpu/antmaze-medium-diverse/opal/primitives/seed_0"
    assert _value(opal, "--time-limit") == "100" and _value(opal, "--num-updates") == "1000000"
    assert _value(opal, "--eval-every") == "7000" and _value(opal, "--results-dir") == "runs/gpu/results"
    assert _value(flat, "--method") == "cql" and "--tag" not in flat and "--primitives" not in flat
    assert 300 <= int(_value(flat, "--time-limit")) <= 330  # rest: 400 - elapsed - 70
    for again, trained in ((opal_again, opal), (flat_again, flat)):
        assert _value(again, "--num-updates") == "1234"  # the results file's updates_done
        assert _value(again, "--eval-policy") == "sample" and "--time-limit" not in again
        assert _value(again, "--results-dir") == "runs/gpu/results_again"
        # the same run (method, tag, flags, primitives, run dir) as the item it evaluates again
        assert _without(again, _PER_CALL) == _without(trained, _PER_CALL)
    assert "cql_opal_x: its step 1234 evaluated again with --eval-policy sample" in proc.stdout
    assert {"results.tgz", "csv.tgz", "primitives_seed0.tgz", "card.txt"} <= set(os.listdir(tmp_path / "out"))

    # the same call again (a warm machine): data and pretraining are there, so only the plan runs
    proc, calls = run_recorded(tmp_path, "cql_opal_x=cql_opal:100", PRETRAIN="50:1000", PRETRAIN_SEEDS="0")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert not [c for c in calls if c[2:3] in (["data"], ["pretrain"])]
    assert len(_offline_calls(calls)) == 1


def test_a_zero_second_item_is_only_evaluated_again(tmp_path):
    """METHOD:0 trains nothing in the call: EVAL_AGAIN evaluates the step its earlier call saved,
    and the other items train as usual."""
    proc, calls = run_recorded(tmp_path, "a=cql_opal:60")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    proc, calls = run_recorded(tmp_path, "a=cql_opal:0 b=cql_opal_c1:60", EVAL_AGAIN="--eval-policy sample")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "a: 0 s, not trained in this call (EVAL_AGAIN only)" in proc.stdout
    trained = [c for c in _offline_calls(calls) if "--time-limit" in c]
    again = [c for c in _offline_calls(calls) if "--time-limit" not in c]
    assert [_value(c, "--tag") for c in trained] == ["b"]
    assert [_value(c, "--tag") for c in again] == ["a", "b"]
    assert _value(again[0], "--num-updates") == "1234" and _value(again[0], "--eval-policy") == "sample"
    proc, calls = run_recorded(tmp_path, "a=cql_opal:00 b=cql_opal_c1:060", EVAL_AGAIN="--eval-policy sample")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "a: 0 s, not trained in this call" in proc.stdout
    assert [_value(c, "--time-limit") for c in _offline_calls(calls) if "--time-limit" in c] == ["60"]


def test_eval_replan_is_only_run_again_for_latent_methods(tmp_path):
    """--eval-replan re-picks z: `offline` refuses it for the flat methods, so the script skips
    them instead of spending a load on a refusal; the latent items are evaluated again."""
    proc, calls = run_recorded(tmp_path, "a=cql_opal:60 b=cql:60 c=cql_opal_c1:60 iql:60",
                               EVAL_AGAIN="--eval-replan 1")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    again = [c for c in _offline_calls(calls) if "--time-limit" not in c]
    assert [_value(c, "--tag") for c in again] == ["a", "c"]
    assert all(_value(c, "--eval-replan") == "1" for c in again)
    assert "b: --eval-replan picks latents, cql has none: not evaluated again" in proc.stdout
    assert "iql: --eval-replan picks latents, iql has none: not evaluated again" in proc.stdout


def test_pretrain_args_reach_pretrain_and_pretrain_name_keeps_its_own_run(tmp_path):
    """PRETRAIN_ARGS go to `pretrain`; PRETRAIN_NAME gives those primitives their own run dir,
    handed to cql_opal, so a default pretraining on the same warm machine is not resumed."""
    proc, calls = run_recorded(tmp_path, "cql_opal_d=cql_opal:100", PRETRAIN="50:1000", PRETRAIN_SEEDS="0",
                               PRETRAIN_ARGS="--decoder-layers 3 --decoder-hidden 256", PRETRAIN_NAME="opal_dec3")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    pre = [c for c in calls if c[2:3] == ["pretrain"]]
    assert len(pre) == 1
    assert (_value(pre[0], "--decoder-layers"), _value(pre[0], "--decoder-hidden")) == ("3", "256")
    run = "runs/gpu/antmaze-medium-diverse/opal_dec3"
    assert _value(pre[0], "--run-dir") == run
    (opal,) = _offline_calls(calls)
    assert _value(opal, "--primitives") == run + "/primitives/seed_0"
    # the default name on the same machine pretrains again (its own dir), without the extra flags
    proc, calls = run_recorded(tmp_path, "cql_opal_d=cql_opal:100", PRETRAIN="50:1000", PRETRAIN_SEEDS="0")
    pre = [c for c in calls if c[2:3] == ["pretrain"]]
    assert len(pre) == 1 and "--decoder-layers" not in pre[0]
    assert _value(pre[0], "--run-dir") == "runs/gpu/antmaze-medium-diverse/opal"


def test_eval_again_finds_a_sweep_items_step_in_its_per_value_files(tmp_path):
    """A --sweep item writes <tag>_<NAME><value>.json, not <tag>.json: EVAL_AGAIN reads its step
    from them (not from another run's file that merely starts with <tag>_) and evaluates the
    whole sweep again."""
    prims = tmp_path / "prims"
    prims.mkdir()
    (prims / "config.json").write_text("{}")
    res = tmp_path / "runs/gpu/results/antmaze-medium-diverse"
    res.mkdir(parents=True)
    (res / "w_a.json").write_text(json.dumps({"tag": "w_a", "updates_done": 7}))  # sorts first, not the sweep's
    proc, calls = run_recorded(tmp_path, "w=cql_opal:100", PRIMITIVES=str(prims),
                               ARGS_w="--sweep cql_weight=1,5 --lagrange false", EVAL_AGAIN="--eval-policy sample")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    trained, again = _offline_calls(calls)
    assert _value(trained, "--sweep") == "cql_weight=1,5" and _value(trained, "--primitives") == str(prims)
    assert _value(again, "--num-updates") == "4321" and _value(again, "--eval-policy") == "sample"
    assert _without(again, _PER_CALL) == _without(trained, _PER_CALL)
    assert "w: its step 4321 evaluated again" in proc.stdout


def test_rest_with_too_little_budget_left_is_skipped(tmp_path):
    proc, calls = run_recorded(tmp_path, "cql:rest", CALL_BUDGET="100")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "cql: only" in proc.stdout and "not started" in proc.stdout
    assert not _offline_calls(calls)


# ----------------------------------------------------------------------------- online_antmaze.sh
@pytest.mark.parametrize("prims, plan, message", [
    ("sac_opal:dense:60", None, "plan, e.g."),  # the primitives word left out: the plan is not taken for them
    ("no/such/dir", "sac_opal:dense:60", "needs saved primitives: no/such/dir has no config.json"),
    ("prims", "sac_opal,sac:dense:60", "give sac_opal, sac or sac_bc, one method a run"),
    ("prims", "sac:desne:60", "the reward is sparse or dense"),
    ("prims", "sac:dense:sixty", "give the run's seconds"),
    ("prims", "sac:dense:60 sac_bc:sparse:0", "give the run's seconds"),
])
def test_online_bad_plans_exit_before_setup(tmp_path, prims, plan, message):
    """An empty primitives word (`$P` of a failed pretraining) must not shift the plan into its
    place and run a default plan: the plan is required, and sac_opal needs saved primitives."""
    (tmp_path / "prims").mkdir(parents=True, exist_ok=True)
    proc = run_plan(tmp_path, plan, "online_antmaze.sh", (prims,)) if plan else run_plan(tmp_path, prims, "online_antmaze.sh", ())
    assert proc.returncode != 0, proc.stdout + proc.stderr
    assert message in proc.stdout + proc.stderr
    assert "stub python3" not in proc.stdout
    assert not (tmp_path / "out").exists()


def test_online_plan_runs_each_method_with_its_flags_and_seeds(tmp_path):
    """sac_opal gets the primitives and its update ratio, the 4th field's flags come last (tyro:
    the last wins), sac reads no dataset, and SEEDS reaches every run's --seeds."""
    (tmp_path / "prims").mkdir()
    (tmp_path / "prims" / "config.json").write_text("{}")
    plan = "sac_opal:dense:100:--updates-per-step,2048,--tag,u2048 sac:sparse:90"
    proc, calls = run_recorded(tmp_path, plan, "online_antmaze.sh", ("prims",), SEEDS="4,5,6,7")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    runs = [c for c in calls if c[:3] == ["-m", "opal_jax", "online"]]
    assert [(_value(c, "--methods"), _value(c, "--reward"), _value(c, "--time-limit")) for c in runs] == [
        ("sac_opal", "dense", "100"), ("sac", "sparse", "90")]
    opal, flat = runs
    assert _value(opal, "--primitives") == "prims" and "--primitives" not in flat
    assert opal[-4:] == ["--updates-per-step", "2048", "--tag", "u2048"]
    # the job's own updates per loop step replace the default (one flag in the recorded command)
    assert opal.count("--updates-per-step") == 1 and _value(flat, "--updates-per-step") == "16"
    assert [_value(c, "--seeds") for c in runs] == ["4,5,6,7"] * 2
    assert [c for c in calls if c[2:4] == ["data", "generate"]] == []  # sac_opal and sac read no dataset here
    assert "online.tgz" in os.listdir(tmp_path / "out")


# ----------------------------------------------------------------------------- imitation_antmaze.sh
@pytest.mark.parametrize("plan, prims, message", [
    ("bc_opal,bc:x:60", "prims", "give bc_opal, bc or bc_pretrained, one method a run"),
    ("iql:x:60", "prims", "give bc_opal, bc or bc_pretrained"),
    ("bc_opal:x:60", "no/such/dir", "needs primitives: no/such/dir is not a folder"),
    ("bc:a-b:60", "prims", "the suffix must be letters, digits or _"),
    ("bc:x:sixty", "prims", "give the run's seconds"),
    ("bc:x:0", "prims", "give the run's seconds"),
])
def test_imitation_bad_plans_exit_2_before_setup(tmp_path, plan, prims, message):
    (tmp_path / "prims").mkdir(parents=True, exist_ok=True)
    proc = run_plan(tmp_path, plan, "imitation_antmaze.sh", ("antmaze-medium-diverse", prims))
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert message in proc.stdout
    assert "stub python3" not in proc.stdout
    assert not (tmp_path / "out").exists()


def test_imitation_plan_runs_each_method_with_its_flags_and_skips_what_does_not_fit(tmp_path):
    """bc_opal gets the primitives and the 4th field's flags, the flat methods no primitives;
    each run is tagged by its suffix; a run whose timeout does not fit in CALL_BUDGET is skipped."""
    (tmp_path / "prims").mkdir()
    plan = "bc_opal:gbest:100:--task-init,prior,--replan-every,1 bc_pretrained:gpre:90:--pretrain-bc-steps,20000 bc:big:500"
    proc, calls = run_recorded(tmp_path, plan, "imitation_antmaze.sh", ("antmaze-large-diverse", "prims"),
                               CALL_BUDGET="400")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    data = [c for c in calls if c[2:4] == ["data", "generate"]]
    assert len(data) == 1 and _value(data[0], "--out") == "data/antmaze-large-diverse.hdf5"
    il = [c for c in calls if c[:3] == ["-m", "opal_jax", "imitation"]]
    assert [_value(c, "--methods") for c in il] == ["bc_opal", "bc_pretrained"]
    opal, pre = il
    assert _value(opal, "--primitives") == "prims" and "--primitives" not in pre
    assert (_value(opal, "--task-init"), _value(opal, "--replan-every")) == ("prior", "1")
    assert _value(pre, "--pretrain-bc-steps") == "20000" and "--task-init" not in pre
    assert [_value(c, "--tag-suffix") for c in il] == ["_gbest", "_gpre"]
    for c in il:
        assert _value(c, "--env") == "antmaze-large-diverse" and _value(c, "--dataset") == "data/antmaze-large-diverse.hdf5"
        assert (_value(c, "--seeds"), _value(c, "--num-demos"), _value(c, "--eval-episodes")) == ("0,1,2,3", "10", "100")
    assert "bc big: 500 s do not fit in what is left of CALL_BUDGET=400: skipped" in proc.stdout
    assert "il.tgz" in os.listdir(tmp_path / "out")
