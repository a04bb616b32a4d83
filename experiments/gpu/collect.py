"""File what device calls brought back, the way docs/RESULTS.md cites it (CPU, seconds):
    python -m experiments.gpu.collect CALL_DIR [CALL_DIR ...] --log benchmarks/results/NAME.log \
        [--header "card, date, calls"] [--results results] [--every 10000] [--force]
CALL_DIR is a folder the `run` tool fetched ($OUT of offline_antmaze.sh / online_antmaze.sh:
results.tgz, csv.tgz, online.tgz). Their tarballs are unpacked in the order given (a later
call's files win, as the later call resumed the earlier), then:
- runs/gpu/results/<env>/*            -> <results>/<env>/  (results files, curves, heatmaps);
- runs/gpu/results_again/<env>/<tag>.*  (EVAL_AGAIN) -> <results>/<env>/eval_replan/<tag>_replan<K>.*,
  eval_policy/<tag>_<policy>.*, or eval_seed<N>/<tag>.*, named by the setting the file records;
  where an earlier call re-evaluated the same tag at another step (a later call overwrote it on
  the device), the earlier file is kept too, its name ending in _<updates>k (e.g. _110k);
- runs/gpu/<env>[-RK4]/<tag>/offline/<method>.csv (training CSVs of the collected tags)
  -> <results>/<env>/<tag>_train_every10k.csv, thinned by `thin_csv` (every `--every` updates
  and the last step);
- runs/gpu/logs/*.log -> one log, `--header` first, each file under a `# --- <name>` line,
  without the device image's 'Failed to import warp' lines.
A destination that exists with other content is an error unless `--force`: a committed results
file is never overwritten by a run that reused its tag. Prints one line per results file
(tag, success mean +- std, steps reached, device)."""

from __future__ import annotations

import argparse
import filecmp
import glob
import json
import os
import shutil
import tarfile
import tempfile

from opal_jax.train.logging import thin_csv

_NOISE = ("Failed to import warp", "Failed to import mujoco_warp")


class CollectError(ValueError):
    """A call folder without tarballs, or a destination that would be overwritten."""


def _unpack(call_dirs: list[str], into: str) -> list[str]:
    """Each call's tarballs into `into`/<i> (each extracted once), then those folders copied in
    order into `into`/merged, so a later call's files win; returns the per-call folders."""
    each = []
    for i, d in enumerate(call_dirs):
        tars = sorted(glob.glob(os.path.join(d, "*.tgz")))
        if not tars:
            raise CollectError(f"{d}: no .tgz here (a folder the run tool fetched, e.g. /work/.device/<n>)")
        each.append(os.path.join(into, str(i)))
        for t in tars:
            with tarfile.open(t) as tf:
                tf.extractall(each[-1], filter="data")
    for d in each:
        shutil.copytree(d, os.path.join(into, "merged"), dirs_exist_ok=True)
    return each


def _step_name(updates: int) -> str:
    return f"{updates // 1000}k" if updates % 1000 == 0 else str(updates)


def _again_files(per_call: list[str]) -> list[tuple[str, dict, str, str]]:
    """(env, results dict, stem, name) of each EVAL_AGAIN file to file, name being the sub-folder/stem it goes
    under: the last call's file of each name, and an earlier call's at another step as
    <name>_<updates>k."""
    latest: dict[tuple[str, str], tuple[str, dict]] = {}  # (env, name) -> (stem, r), later calls win
    earlier: dict[tuple[str, str, int], tuple[str, dict]] = {}
    for d in per_call:
        for src in sorted(glob.glob(os.path.join(d, "runs", "gpu", "results_again", "*", "*.json"))):
            env, stem, r = os.path.basename(os.path.dirname(src)), src[:-len(".json")], json.load(open(src))
            key = (env, _again_name(r, r.get("tag") or os.path.basename(stem)))
            if key in latest:
                prev_stem, prev = latest[key]
                earlier[(*key, prev.get("updates_done"))] = (prev_stem, prev)
            latest[key] = (stem, r)
    out = [(env, r, stem, name) for (env, name), (stem, r) in latest.items()]
    for (env, name, updates), (stem, r) in earlier.items():
        if updates is not None and updates != latest[(env, name)][1].get("updates_done"):
            out.append((env, r, stem, f"{name}_{_step_name(int(updates))}"))
    return sorted(out, key=lambda x: (x[0], x[3]))


def _again_name(r: dict, tag: str) -> str:
    """The sub-folder and stem an EVAL_AGAIN results file `r` of `tag` is filed under, from the
    setting it records."""
    if int(r.get("eval_replan") or 0) > 0:
        return os.path.join("eval_replan", f"{tag}_replan{int(r['eval_replan'])}")
    if r.get("eval_policy") not in (None, "mode"):
        return os.path.join("eval_policy", f"{tag}_{r['eval_policy']}")
    seed = int((r.get("config") or {}).get("eval_seed") or 0)
    return os.path.join(f"eval_seed{seed}" if seed else "eval_again", tag)


def _differs(src: str, dst: str) -> bool:
    return os.path.exists(dst) and not filecmp.cmp(src, dst, shallow=False)


def _summary(r: dict, name: str) -> str:
    """'name: mean +- std % at N updates (device)', or '... loop steps' for an online run."""
    mean, std = r.get("final_success_mean"), r.get("final_success_std")
    where = f"{r['updates_done']} updates" if "updates_done" in r else f"{r.get('iterations_done')} loop steps"
    score = f"{100 * mean:.1f} +- {100 * std:.1f} %" if mean is not None and std is not None else "no success"
    return f"{name}: {score} at {where} ({r.get('device')})"


def collect(call_dirs: list[str], log: str, header: str = "", results: str = "results", every: int = 10_000,
            force: bool = False) -> dict:
    """Files the calls' results under `results`, their logs into `log`; returns what was written
    ('files') and a line per results file ('summary'). Nothing is written if a destination
    would be overwritten (without `force`)."""
    plan: list[tuple[str, str]] = []  # (source, destination), checked before anything is copied
    summary: list[str] = []
    with tempfile.TemporaryDirectory() as tmp:
        per_call = _unpack(call_dirs, os.path.join(tmp, "calls"))
        gpu = os.path.join(tmp, "calls", "merged", "runs", "gpu")
        tags: dict[str, str] = {}  # tag -> env of every collected offline results file
        for src in sorted(glob.glob(os.path.join(gpu, "results", "*", "*"))):
            env = os.path.basename(os.path.dirname(src))
            plan.append((src, os.path.join(results, env, os.path.basename(src))))
            if src.endswith(".json"):
                r = json.load(open(src))
                tag = r.get("tag") or os.path.basename(src)[:-len(".json")]
                summary.append(_summary(r, tag))
                if "updates_done" in r:  # an offline run: its training CSV is filed below
                    tags[tag] = env
        for env, r, stem, name in _again_files(per_call):
            for ext in (".json", "_curve.png", "_heatmap.png"):
                if os.path.exists(stem + ext):
                    plan.append((stem + ext, os.path.join(results, env, name + ext)))
            summary.append(_summary(r, f"{name} (again)"))
        every_name = f"every{every // 1000}k" if every % 1000 == 0 else f"every{every}"
        for tag, env in sorted(tags.items()):
            csvs = [c for c in glob.glob(os.path.join(gpu, f"{env}*", tag, "offline", "*.csv"))
                    if not c.endswith("_eval.csv")]
            if len(csvs) != 1:  # none came back, or a sweep's several: filed by hand
                summary.append(f"{tag}: {len(csvs)} training CSVs came back, none filed")
                continue
            thinned = os.path.join(tmp, f"{tag}_thinned.csv")
            thin_csv(csvs[0], thinned, every)
            plan.append((thinned, os.path.join(results, env, f"{tag}_train_{every_name}.csv")))
        logs = sorted(glob.glob(os.path.join(gpu, "logs", "*.log")))
        if logs:
            parts = [f"# {header}\n"] if header else []
            for p in logs:
                lines = [ln for ln in open(p, errors="replace") if not ln.startswith(_NOISE)]
                parts.append(f"# --- {os.path.basename(p)}\n" + "".join(lines))
            with open(os.path.join(tmp, "log"), "w") as f:
                f.write("".join(parts))
            plan.append((os.path.join(tmp, "log"), log))
        clash = [dst for src, dst in plan if _differs(src, dst)]
        if clash and not force:
            raise CollectError(f"{', '.join(clash)} exist(s) with other content (a committed run with the same "
                               "tag, or another log of that name); give the new run another tag, or --force")
        for src, dst in plan:
            os.makedirs(os.path.dirname(os.path.abspath(dst)), exist_ok=True)
            shutil.copyfile(src, dst)
    return {"files": [dst for _, dst in plan], "summary": summary}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("call_dirs", nargs="+", help="folders the run tool fetched, earliest call first")
    ap.add_argument("--log", required=True, help="where the calls' logs go (benchmarks/results/<date>_<card>_<what>.log)")
    ap.add_argument("--header", default="", help="the log's first line: card, date, calls")
    ap.add_argument("--results", default="results", help="the results tree (default: results)")
    ap.add_argument("--every", type=int, default=10_000, help="training-CSV rows kept every this many updates")
    ap.add_argument("--force", action="store_true", help="overwrite destinations with other content")
    a = ap.parse_args(argv)
    try:
        out = collect(a.call_dirs, a.log, a.header, a.results, a.every, a.force)
    except ValueError as e:  # CollectError, or thin_csv's on --every < 1 or an empty CSV
        raise SystemExit(f"collect: {e}") from None
    print("\n".join(out["summary"]))
    print(f"wrote {len(out['files'])} files")


if __name__ == "__main__":
    main()
