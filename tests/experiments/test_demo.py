"""`make demo` (experiments/demo.py): a --quick run writes its results under runs/demo/results
and leaves the committed results/ alone; the committed-reference lines read results/<env>/."""

from __future__ import annotations

import json
import os

from experiments import demo


def test_quick_demo_writes_under_runs_and_leaves_results_alone(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert demo.main(["--quick", "--methods", "cql", "--seeds", "0", "--num-transitions", "1000", "--no-progress"]) == 0
    out = capsys.readouterr().out
    path = os.path.join("runs", "demo", "results", "pointmaze-umaze-diverse", "cql.json")
    with open(path) as f:
        r = json.load(f)
    assert r["method"] == "cql" and len(r["final_success"]) == 1 and 0.0 <= r["final_success"][0] <= 1.0
    assert not os.path.exists("results")  # the committed results dir is not written
    assert os.path.exists(os.path.join("data", "pointmaze-umaze-diverse-1000.hdf5"))
    assert "pointmaze-umaze-diverse" in out and "[demo] done in" in out


def test_committed_reference_reads_the_committed_files(tmp_path):
    committed = tmp_path / "results" / "pointmaze-umaze-diverse"
    mine = tmp_path / "runs" / "pointmaze-umaze-diverse"
    committed.mkdir(parents=True), mine.mkdir(parents=True)
    run = {"seeds": [0, 1], "data": {"dataset": "data/pointmaze-umaze-diverse-20000.hdf5"}}
    (committed / "cql.json").write_text(json.dumps({"final_success": [0.75, 0.25], "device": "cpu:cpu",
                                                    "date": "2026-12-17", **run}))
    for method in ("cql", "cql_opal"):
        (mine / f"{method}.json").write_text(json.dumps({"final_success": [0.5, 0.5], **run}))
    lines = demo.committed_reference("pointmaze-umaze-diverse", ["cql_opal", "cql"], str(tmp_path / "runs"),
                                     committed=str(tmp_path / "results"))
    assert len(lines) == 1  # no cql_opal.json committed: no line for it
    assert "50.0 +- 25.0 % over 2 seeds (75, 25;" in lines[0] and "2026-12-17" in lines[0]
    # this run on other seeds (or data): the committed file is not its command's result
    (mine / "cql.json").write_text(json.dumps({"final_success": [0.5], **run, "seeds": [3]}))
    assert demo.committed_reference("pointmaze-umaze-diverse", ["cql"], str(tmp_path / "runs"),
                                    committed=str(tmp_path / "results")) == []
    # writing into the committed dir itself: nothing to compare with
    assert demo.committed_reference("pointmaze-umaze-diverse", ["cql"], str(tmp_path / "results"),
                                    committed=str(tmp_path / "results")) == []
