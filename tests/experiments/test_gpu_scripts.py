"""The device-call scripts reject bad input before they spend any device time: a bad plan of
experiments/gpu/offline_antmaze.sh, or an unknown INTEGRATOR in any script that sources
physics.sh, exits 2 with its message before the script's setup (wheel install, data) starts; and
physics.sh names the data file Python's `data generate` writes. Each script runs from a copy of
experiments/gpu in a temporary folder, with a `python3` that fails, so nothing is installed or
written in the checkout."""

from __future__ import annotations

import os
import shutil
import subprocess

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


def run_plan(tmp_path, plan: str, script: str = "offline_antmaze.sh", args: tuple[str, ...] = ("antmaze-medium-diverse",),
             **env: str) -> subprocess.CompletedProcess:
    shutil.copytree(os.path.join(ROOT, "experiments", "gpu"), tmp_path / "experiments" / "gpu")
    stub = tmp_path / "stub"
    stub.mkdir()
    (stub / "python3").write_text("#!/bin/sh\necho stub python3 \"$@\"\nexit 1\n")
    (stub / "python3").chmod(0o755)
    full = {k: v for k, v in os.environ.items()
            if k not in ("CALL_BUDGET", "INTEGRATOR", "PRETRAIN", "PRIMITIVES", "OUT")}
    full.update(env, PATH=f"{stub}:{os.environ.get('PATH', '/usr/bin:/bin')}", OUT=str(tmp_path / "out"))
    return subprocess.run(["bash", f"experiments/gpu/{script}", *args, plan],
                          cwd=tmp_path, env=full, capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("plan, env, message", [
    ("bad-tag=cql:60", {}, "must be a shell name"),
    ("cql:sixty", {}, "give seconds, or 'rest'"),
    ("cql:rest", {}, "give seconds, or 'rest'"),  # rest without CALL_BUDGET
    ("a=cql:rest b=iql:60", {"CALL_BUDGET": "588"}, "only the last item may take 'rest'"),
    ("a=cql:rest a=cql:rest", {"CALL_BUDGET": "588"}, "only the last item may take 'rest'"),
    ("cql:60", {"INTEGRATOR": "RK4"}, "give every item a tag"),
    ("cql_opal:60", {"PRETRAIN": "100:1000", "PRIMITIVES": "/tmp"}, "set PRETRAIN or PRIMITIVES, not both"),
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
