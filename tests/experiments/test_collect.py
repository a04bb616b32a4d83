"""experiments/gpu/collect.py files two device calls' tarballs as docs/RESULTS.md cites them: the
later call's results win, an EVAL_AGAIN file goes under the setting it records, the training CSV
is thinned to every 10k updates plus the last step, the logs become one file without the device
image's warp lines, and a destination with other content stops it before anything is written."""

from __future__ import annotations

import csv
import json
import os
import tarfile

import pytest

from experiments.gpu.collect import CollectError, collect

ENV = "antmaze-medium-diverse"


def _call(tmp_path, name: str, files: dict[str, str]) -> str:
    """A folder like the run tool's files_at: results.tgz holding `files` (path under runs/gpu -> text)."""
    src, out = tmp_path / f"{name}_tree", tmp_path / name
    for rel, text in files.items():
        p = src / "runs" / "gpu" / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    out.mkdir()
    with tarfile.open(out / "results.tgz", "w:gz") as tf:
        tf.add(src / "runs", arcname="runs")
    return str(out)


def _result(tag: str, success: list[float], updates: int, **extra) -> str:
    mean = sum(success) / len(success)
    std = (sum((s - mean) ** 2 for s in success) / len(success)) ** 0.5
    return json.dumps({"tag": tag, "final_success": success, "final_success_mean": mean, "final_success_std": std,
                       "updates_done": updates, "device": "gpu:test", **extra})


def _train_csv(last: int) -> str:
    rows = ["step,run,q_data"] + [f"{s},{r},{-s / 1000}" for s in range(1000, last + 1, 1000) for r in (0, 1)]
    return "\n".join(rows) + "\n"


def test_two_calls_are_filed_as_results_cites_them(tmp_path):
    first = _call(tmp_path, "c1", {
        f"results/{ENV}/arm.json": _result("arm", [0.1, 0.2], 84_000),
        f"{ENV}/arm/offline/cql_opal.csv": _train_csv(84_000),
        f"logs/{ENV}_arm.log": "Failed to import warp: x\n[offline] first call\n"})
    second = _call(tmp_path, "c2", {
        f"results/{ENV}/arm.json": _result("arm", [0.5, 0.7], 205_000),
        f"results/{ENV}/arm_heatmap.png": "png",
        f"results_again/{ENV}/arm.json": _result("arm", [0.6, 0.8], 205_000, eval_replan=1),
        f"results_again/{ENV}/arm_heatmap.png": "png again",
        f"{ENV}/arm/offline/cql_opal.csv": _train_csv(205_000),
        f"{ENV}/arm/offline/cql_opal_eval.csv": "step,run\n",
        f"logs/{ENV}_arm.log": "Failed to import mujoco_warp: x\n[offline] first call\n[offline] second call\n"})
    res, log = tmp_path / "results", tmp_path / "bench" / "call.log"
    out = collect([first, second], str(log), header="H100, test", results=str(res))

    filed = json.load(open(res / ENV / "arm.json"))
    assert filed["updates_done"] == 205_000  # the later call wins
    assert (res / ENV / "arm_heatmap.png").read_text() == "png"
    again = json.load(open(res / ENV / "eval_replan" / "arm_replan1.json"))
    assert again["eval_replan"] == 1 and again["final_success"] == [0.6, 0.8]
    assert (res / ENV / "eval_replan" / "arm_replan1_heatmap.png").read_text() == "png again"
    rows = list(csv.DictReader(open(res / ENV / "arm_train_every10k.csv")))
    steps = sorted({int(r["step"]) for r in rows})
    assert steps == list(range(10_000, 200_001, 10_000)) + [205_000]
    assert len(rows) == 2 * len(steps)
    assert log.read_text() == f"# H100, test\n# --- {ENV}_arm.log\n[offline] first call\n[offline] second call\n"
    assert out["summary"][0] == "arm: 60.0 +- 10.0 % at 205000 updates (gpu:test)"
    assert out["summary"][1] == "eval_replan/arm_replan1 (again): 70.0 +- 10.0 % at 205000 updates (gpu:test)"
    assert not any(f.endswith("_eval.csv") for f in out["files"])

    # the same calls again: every destination holds the same content, so it passes
    collect([first, second], str(log), header="H100, test", results=str(res))


def test_an_earlier_calls_again_file_at_another_step_is_kept_by_its_step(tmp_path):
    """Two calls re-evaluated one tag, at 110k and at 200k: the device kept only the second, but
    the first call's tarball has the first, so it is filed as <name>_110k beside <name>. The same
    step evaluated twice keeps the later file only."""
    first = _call(tmp_path, "c1", {
        f"results_again/{ENV}/arm.json": _result("arm", [0.5, 0.6], 110_000, eval_replan=1),
        f"results_again/{ENV}/arm_heatmap.png": "png 110k",
        f"results_again/{ENV}/flat.json": _result("flat", [0.1], 50_000, eval_policy="sample")})
    second = _call(tmp_path, "c2", {
        f"results_again/{ENV}/arm.json": _result("arm", [0.8, 0.8], 200_000, eval_replan=1),
        f"results_again/{ENV}/arm_heatmap.png": "png 200k",
        f"results_again/{ENV}/flat.json": _result("flat", [0.2], 50_000, eval_policy="sample")})
    res = tmp_path / "results"
    out = collect([first, second], str(tmp_path / "x.log"), results=str(res))
    rep = res / ENV / "eval_replan"
    assert json.load(open(rep / "arm_replan1.json"))["updates_done"] == 200_000
    assert json.load(open(rep / "arm_replan1_110k.json"))["updates_done"] == 110_000
    assert (rep / "arm_replan1_110k_heatmap.png").read_text() == "png 110k"
    assert (rep / "arm_replan1_heatmap.png").read_text() == "png 200k"
    assert json.load(open(res / ENV / "eval_policy" / "flat_sample.json"))["final_success"] == [0.2]
    assert sorted(os.listdir(res / ENV / "eval_policy")) == ["flat_sample.json"]
    assert "eval_replan/arm_replan1_110k (again): 55.0 +- 5.0 % at 110000 updates (gpu:test)" in out["summary"]


def test_a_committed_file_is_not_overwritten(tmp_path):
    call = _call(tmp_path, "c1", {f"results/{ENV}/arm.json": _result("arm", [0.5], 10_000),
                                  f"results/{ENV}/new.json": _result("new", [0.0], 10_000)})
    res = tmp_path / "results"
    (res / ENV).mkdir(parents=True)
    (res / ENV / "arm.json").write_text(_result("arm", [0.9], 999_000))
    with pytest.raises(CollectError, match="arm.json exist"):
        collect([call], str(tmp_path / "x.log"), results=str(res))
    assert json.load(open(res / ENV / "arm.json"))["updates_done"] == 999_000
    assert not os.path.exists(res / ENV / "new.json")  # nothing written before the check
    out = collect([call], str(tmp_path / "x.log"), results=str(res), force=True)
    assert json.load(open(res / ENV / "arm.json"))["updates_done"] == 10_000
    assert "new: 0 training CSVs came back, none filed" in out["summary"]  # said, not skipped silently


@pytest.mark.parametrize("extra, name", [
    ({"eval_policy": "sample"}, "eval_policy/arm_sample"),
    ({"config": {"eval_seed": 1}}, "eval_seed1/arm"),
    ({"eval_policy": "mode", "eval_replan": 0}, "eval_again/arm")])
def test_again_files_are_named_by_their_setting(tmp_path, extra, name):
    call = _call(tmp_path, "c1", {f"results_again/{ENV}/arm.json": _result("arm", [0.5], 10_000, **extra)})
    collect([call], str(tmp_path / "x.log"), results=str(tmp_path / "results"))
    assert os.path.exists(tmp_path / "results" / ENV / f"{name}.json")


def test_a_folder_without_tarballs_is_an_error(tmp_path):
    with pytest.raises(CollectError, match="no .tgz"):
        collect([str(tmp_path)], str(tmp_path / "x.log"))
