"""`python -m opal_jax table`: every results/<env>/<method>.json into markdown tables.

The offline-RL table follows the paper's Table 1 layout (one row per environment, one column
per method, success rate in % as mean +- std over seeds, seed count in brackets when it is not
4), followed by the paper's own numbers for reference; few-shot imitation (`il_<method>.json`)
and online RL (`<method>_<reward>.json`, one row per environment and reward) follow in the
layouts of the paper's Tables 3 and 4. Every other file (ablations and variants with their own
tags) goes into a last table, one row per (environment, tag).

A column of one environment can be filled from a tagged file instead of `<column>.json`:
`results/<env>/table.json` holds `{"columns": {"cql_opal": "cql_opal_r1_fixed5"}}` (the file of
record for that cell; imitation and online cells are named by their file, e.g. `"il_bc_opal"`,
`"sac_opal_dense"`), and the cell names the file it came from; the column's own file then
moves to the last table. A run that stopped before its
configured updates (a time limit) shows where it stopped, `@161k`: cells at different budgets
do not compare.

More seeds of a method run later go into their own file, `<tag>_s<first>to<last>.json` (or
`<tag>_s<seed>.json`), which is its own row; `--pool` merges such files into the `<tag>` row of
their environment (e.g. `cql_opal.json` seeds 0-3 + `cql_opal_s4to7.json` seeds 4-7 = 8 seeds).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import sys

import numpy as np

from opal_jax.train.logging import write_text

# column order of the offline table: paper order, then the modern baseline and the ablations
OFFLINE_COLUMNS = [("bc", "BC"), ("iql", "IQL"), ("cql", "CQL"), ("cql_opal", "CQL+OPAL"),
                   ("cql_opal_c1", "CQL+OPAL (c=1)"), ("cql_opal_z4", "CQL+OPAL (dim z=4)"),
                   ("cql_opal_z16", "CQL+OPAL (dim z=16)")]
OFFLINE_KEYS = frozenset(k for k, _ in OFFLINE_COLUMNS)
PAPER = {  # Table 1 (success %, 4 seeds), Table 5 ablations
    "antmaze-medium-diverse": {"bc": 0.0, "cql": 53.7, "cql_opal": 81.1, "cql_opal_c1": 55.3,
                               "cql_opal_z4": 68.7, "cql_opal_z16": 81.3},
    "antmaze-large-diverse": {"bc": 0.0, "cql": 14.9, "cql_opal": 70.3},
}


# few-shot imitation (paper Table 3) and online RL (Table 4): one row per environment (and reward),
# the cell of column `key` read from <key><suffix>.json, the default-settings run (tagged variants
# stay in "Other experiments")
IMITATION_COLUMNS = [("il_bc", "BC (demos only)"), ("il_bc_pretrained", "BC (pre-trained on the data)"),
                     ("il_bc_opal", "BC+OPAL")]
ONLINE_COLUMNS = [("sac", "SAC"), ("sac_bc", "SAC+BC"), ("sac_opal", "SAC+OPAL")]
PAPER_IMITATION = {  # Table 3: the paper's BC is pre-trained on the dataset, then fit to the demos
    "antmaze-medium-diverse": {"il_bc_pretrained": 30.1, "il_bc_opal": 81.5},
    "antmaze-large-diverse": {"il_bc_pretrained": 9.2, "il_bc_opal": 63.5},
}
PAPER_ONLINE = {  # Table 4, (env, reward): 2.5e6 env steps on medium, 17.5e6 on large
    ("antmaze-medium-diverse", "sparse"): {"sac_bc": 0.0, "sac_opal": 81.6},
    ("antmaze-medium-diverse", "dense"): {"sac_bc": 0.0, "sac_opal": 81.3},
    ("antmaze-large-diverse", "sparse"): {"sac_bc": 0.0, "sac_opal": 0.0},
    ("antmaze-large-diverse", "dense"): {"sac_bc": 0.0, "sac_opal": 81.5},
}


# the file names (tags) the imitation and online layouts read
LAYOUT_KEYS = frozenset({k for k, _ in IMITATION_COLUMNS}
                        | {f"{k}_{rw}" for k, _ in ONLINE_COLUMNS for rw in ("sparse", "dense")})
TABLE_KEYS = OFFLINE_KEYS | LAYOUT_KEYS  # every cell table.json may pick


def _by_env_with_picks(rows: list[dict], picks: dict[str, dict[str, str]] | None, keys: frozenset[str]):
    """{env: {tag: row}} with each picked cell of `keys` (table.json) replaced by its file of
    record, and {(env, column): tag} of those picks."""
    by_env: dict[str, dict[str, dict]] = {}
    for r in rows:
        by_env.setdefault(r["env"], {})[r["tag"]] = r
    picked = {}
    for env, cols in (picks or {}).items():
        for col, tag in cols.items():
            if env in by_env and tag in by_env[env] and tag != col and col in keys:
                by_env[env][col] = by_env[env][tag]
                picked[env, col] = tag
    return by_env, picked


def paper_layout(rows: list[dict], columns, reward_rows: bool, paper: dict, last: int = 1,
                 picks: dict[str, dict[str, str]] | None = None) -> str:
    """The imitation (`reward_rows` False) or online (True: one row per env and reward, files
    <key>_<reward>.json) table in the paper's layout, its reference rows after ours; '' if no
    file fills a cell. Online cells give the env steps their run reached (`@2.55M`). `picks`
    (table.json) can name another file for a cell, as in the offline table."""
    by_env, picked = _by_env_with_picks(rows, picks, LAYOUT_KEYS)
    keys = [(e, rw) for e in sorted(by_env) for rw in (("sparse", "dense") if reward_rows else (None,))]
    tag = (lambda k, rw: f"{k}_{rw}") if reward_rows else (lambda k, rw: k)
    keys = [(e, rw) for e, rw in keys if any(tag(k, rw) in by_env[e] for k, _ in columns)]
    if not keys:
        return ""
    name = (lambda e, rw: f"{e} {rw}") if reward_rows else (lambda e, rw: e)
    lines = ["| Environment | " + " | ".join(n for _, n in columns) + " |", "|---|" + "---|" * len(columns)]
    for e, rw in keys:
        cells = []
        for k, _ in columns:
            r = by_env[e].get(tag(k, rw))
            cells.append("-" if r is None else cell(seed_success(r, last)) + _steps_flag(r)
                         + (f" · {picked[e, tag(k, rw)]}.json" if (e, tag(k, rw)) in picked else ""))
        lines.append(f"| {name(e, rw)} | " + " | ".join(cells) + " |")
    for e, rw in keys:
        ref = paper.get((e, rw) if reward_rows else e)
        if ref:
            lines.append(f"| {name(e, rw)} (paper) | " + " | ".join(
                f"{ref[k]:.1f}" if k in ref else "-" for k, _ in columns) + " |")
    shown = [by_env[e][tag(k, rw)] for e, rw in keys for k, _ in columns if tag(k, rw) in by_env[e]]
    lines += ["", f"Success rate (%, final evaluation), mean +- std over seeds (number of seeds in brackets when "
                  f"not 4), {_episodes(shown)} evaluation episodes per seed. A cell reads the method's own file "
                  "(il_<method>.json, <method>_<reward>.json) unless table.json names another; tagged variants "
                  "are in \"Other experiments\"."]
    if reward_rows:
        lines.append("@N: the low-level env steps per seed the run reached (the paper: 2.5M on medium, 17.5M on large).")
    if picked:
        lines.append("· <tag>.json: the cell comes from results/<env>/<tag>.json, named in that environment's "
                     "table.json.")
    return "\n".join(lines)


def _steps_flag(r: dict) -> str:
    """' @2.55M': the env steps per seed an online run reached (mean over seeds); '' for others."""
    steps = (r.get("curves") or {}).get("env_steps")
    if not steps:
        return ""
    from opal_jax.viz.curves import short_steps  # not at the top: opal_jax.viz imports jax

    return f" @{short_steps(float(np.mean([row[-1] for row in steps])))}"


def load_results(results_dir: str) -> list[dict]:
    rows = []
    for path in sorted(glob.glob(os.path.join(results_dir, "*", "*.json"))):
        try:
            with open(path) as f:
                r = json.load(f)
        except (OSError, json.JSONDecodeError) as e:
            print(f"table: skipping {path}: {e}", file=sys.stderr)
            continue
        if "final_success" not in r:
            continue
        # the row is named by the file (results/<env>/<tag>.json), not by the env and tag stored
        # inside: a copy kept under another name (e.g. more seeds of the same method) is its own
        # row and does not silently replace the file it was copied from
        env = os.path.basename(os.path.dirname(path))
        if r.get("env", env) != env:
            print(f"table: {path} says env {r['env']!r}; listed under its directory, {env!r}", file=sys.stderr)
        r["env"] = env
        r["tag"] = os.path.splitext(os.path.basename(path))[0]
        r["_path"] = path
        rows.append(r)
    return rows


SEED_SUFFIX = re.compile(r"^(?P<base>.+)_s\d+(?:to\d+)?$")  # cql_opal_s4to7 -> cql_opal


def eval_episodes(r: dict) -> int:
    """Evaluation episodes per seed of a results file (0 when it does not say)."""
    return int(r.get("eval_episodes", r.get("num_episodes", 0)) or 0)


def wall_clock(r: dict) -> float | None:
    """A results file's wall-clock, summed over every call of a resumed run where it has that."""
    return r.get("wall_clock_s_total", r.get("wall_clock_s"))


def pool_rows(rows: list[dict]) -> list[dict]:
    """Merge every `<tag>_s<seeds>` file into the `<tag>` row of the same environment (seeds
    concatenated, in file-name order after `<tag>.json` itself). A suffixed file with no `<tag>`
    file keeps its own name. Raises ValueError when two files of one row share a seed or were
    evaluated with different episode counts: their seeds could not be pooled as one sample."""
    files = {(r["env"], r["tag"]) for r in rows}
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        m = SEED_SUFFIX.match(r["tag"])
        base = m["base"] if m and (r["env"], m["base"]) in files else r["tag"]
        groups.setdefault((r["env"], base), []).append(r)
    out = []
    for (env, base), parts in groups.items():
        if len(parts) == 1:
            out.append(parts[0])
            continue
        parts = sorted(parts, key=lambda p: (p["tag"] != base, p["tag"]))
        names = [os.path.basename(p["_path"]) for p in parts]
        seeds = [s for p in parts for s in p.get("seeds", [])]
        if len(set(seeds)) < len(seeds):
            raise ValueError(f"table --pool: {env}: {' + '.join(names)} share seeds {sorted(seeds)}; "
                             "pool only files with different seeds")
        episodes = {eval_episodes(p) for p in parts} - {0}
        if len(episodes) > 1:
            raise ValueError(f"table --pool: {env}: {' + '.join(names)} were evaluated with "
                             f"{sorted(episodes)} episodes per seed; pool only like with like")
        walls = [wall_clock(p) for p in parts]
        out.append({**parts[0], "tag": base, "_parts": parts, "_pooled_from": names,
                    "seeds": seeds, "final_success": [x for p in parts for x in p["final_success"]],
                    "device": "/".join(dict.fromkeys(str(p.get("device", "?")) for p in parts)),
                    "wall_clock_s_total": None if None in walls else float(sum(walls))})
    return out


def seed_success(r: dict, last: int = 1) -> list[float]:
    """Each seed's success: the final evaluation (`last` = 1, the paper's protocol) or the mean of
    its last `last` evaluations from the stored curves (steadier where single evaluations swing).
    Falls back to the final value when the file has fewer evaluations or no curves. A pooled row
    (`pool_rows`) takes each file's seeds from that file's own curves."""
    if "_parts" in r:
        return [x for p in r["_parts"] for x in seed_success(p, last)]
    if last <= 1:
        return list(r["final_success"])
    curve = np.asarray((r.get("curves") or {}).get("success", []), float)
    if curve.ndim != 2 or curve.shape[0] != len(r["final_success"]) or curve.shape[1] < last:
        return list(r["final_success"])
    return list(curve[:, -last:].mean(1))


def cell(success: list[float]) -> str:
    s = 100 * np.asarray(success, float)
    txt = f"{s.mean():.1f} +- {s.std():.1f}"
    return txt if s.size == 4 else f"{txt} ({s.size})"


CRITIC_NOTE = ("[Q out k/n]: in k of the n seeds, Q on the data's actions ended far outside the returns the "
               "shaped reward allows (`critic_check` in the results file): the critic diverged or its "
               "conservatism swamps the reward, so those seeds' success does not measure the method.")


def critic_flag(r: dict) -> str:
    """' [Q out k/n]' when the run's `critic_check` (experiments/offline.py) flagged k of its n
    seeds; '' otherwise and for files from before the check."""
    flags = [bool(o) for p in r.get("_parts", [r]) for o in ((p.get("critic_check") or {}).get("outside") or [])]
    return f" [Q out {sum(flags)}/{len(flags)}]" if any(flags) else ""


def budget_flag(r: dict) -> str:
    """' @161k' when the run stopped (time limit) before the updates its config asked for; '' when
    it finished or the file does not say (imitation, online). A pooled row lists its files' stops."""
    from opal_jax.viz.curves import short_steps

    stops = []
    for p in r.get("_parts", [r]):
        done, target = p.get("updates_done"), (p.get("config") or {}).get("num_updates")
        if done is not None and target is not None and done < target:
            stops.append(short_steps(int(done)))
    return f" @{'/'.join(dict.fromkeys(stops))}" if stops else ""


BUDGET_NOTE = ("@N: the run stopped at N updates, before the budget its config asked for (time-limited "
               "device calls); cells at different budgets do not compare.")


def load_picks(results_dir: str, rows: list[dict]) -> dict[str, dict[str, str]]:
    """{env: {column: tag}} from every results/<env>/table.json (`{"columns": {column: tag}}`).
    Raises ValueError naming the file when a column is not a table column or the tag has no
    results file in that environment."""
    tags = {(r["env"], r["tag"]) for r in rows}
    picks = {}
    for path in sorted(glob.glob(os.path.join(results_dir, "*", "table.json"))):
        env = os.path.basename(os.path.dirname(path))
        try:
            with open(path) as f:
                cols = json.load(f)["columns"]
        except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
            raise ValueError(f"table: {path}: expected {{\"columns\": {{column: tag}}}} ({e!r})") from None
        for col, tag in cols.items():
            if col not in TABLE_KEYS:
                raise ValueError(f"table: {path}: {col!r} is not a column (one of {sorted(TABLE_KEYS)})")
            if (env, tag) not in tags:
                raise ValueError(f"table: {path}: column {col!r} names {tag!r}, but {env}/{tag}.json "
                                 "has no results")
        picks[env] = dict(cols)
    return picks


def offline_table(rows: list[dict], last: int = 1, picks: dict[str, dict[str, str]] | None = None) -> str:
    by_env, picked = _by_env_with_picks(rows, picks, OFFLINE_KEYS)  # picked: (env, column) -> tag
    envs = sorted(e for e, m in by_env.items() if OFFLINE_KEYS & set(m))
    if not envs:
        return ""
    cols = [(k, name) for k, name in OFFLINE_COLUMNS if any(k in by_env[e] for e in envs)]
    lines = ["| Environment | " + " | ".join(name for _, name in cols) + " |",
             "|---|" + "---|" * len(cols)]
    for e in envs:
        lines.append(f"| {e} | " + " | ".join(_offline_cell(by_env[e][k], last, picked.get((e, k)))
                                           if k in by_env[e] else "-" for k, _ in cols) + " |")
    paper_envs = [e for e in envs if e in PAPER]
    if paper_envs:
        for e in paper_envs:
            lines.append(f"| {e} (paper) | " + " | ".join(
                f"{PAPER[e][k]:.1f}" if k in PAPER[e] else "-" for k, _ in cols) + " |")
    lines.append("")
    which = ("final evaluation" if last <= 1 else
             f"mean of each seed's last {last} evaluations; the final one where a file has fewer")
    lines.append(f"Success rate (%, {which}), mean +- std over seeds (number of seeds in brackets when not 4), "
                 f"{_episodes(rows)} evaluation episodes per seed.")
    shown = [by_env[e][k] for e in envs for k, _ in cols if k in by_env[e]]
    if any(budget_flag(r) for r in shown):
        lines.append(BUDGET_NOTE)
    if picked:
        lines.append("· <tag>.json: the cell comes from results/<env>/<tag>.json, named in that environment's "
                     "table.json, not from <column>.json.")
    if any(critic_flag(r) for r in shown):
        lines.append(CRITIC_NOTE)
    return "\n".join(lines)


def _offline_cell(r: dict, last: int, picked: str | None) -> str:
    return (cell(seed_success(r, last)) + budget_flag(r) + critic_flag(r)
            + (f" · {picked}.json" if picked else ""))


def _episodes(rows) -> str:
    eps = sorted({eval_episodes(r) for r in rows} - {0})
    return "/".join(str(e) for e in eps) if eps else "?"


def other_table(rows: list[dict], last: int = 1, picks: dict[str, dict[str, str]] | None = None) -> str:
    """Every file no layout table shows: tagged variants, and a column's own file where table.json
    names another file for that cell."""
    def shown(r):
        col_file = (picks or {}).get(r["env"], {}).get(r["tag"], r["tag"])
        return r["tag"] in TABLE_KEYS and col_file == r["tag"]

    other = [r for r in rows if not shown(r)]
    if not other:
        return ""
    lines = ["| Environment | Method | Success (%) | Seeds | Device | Wall-clock (s) |", "|---|---|---|---|---|---|"]
    for r in sorted(other, key=lambda r: (r["env"], r["tag"])):
        wall = wall_clock(r)
        lines.append(f"| {r['env']} | {r['tag']} | {cell(seed_success(r, last))}{budget_flag(r)}{critic_flag(r)} | "
                     f"{len(r['final_success'])} | {r.get('device', '?')} | {'-' if wall is None else f'{wall:.0f}'} |")
    notes = ([BUDGET_NOTE] if any(budget_flag(r) for r in other) else []) + \
        ([CRITIC_NOTE] if any(critic_flag(r) for r in other) else [])
    if notes:
        lines += [""] + notes
    return "\n".join(lines)


def details(rows: list[dict]) -> str:
    """One row per results file; wall-clock summed over every call of a resumed run."""
    lines = ["| Environment | Method | Device | Updates | Calls | Wall-clock (s) | Command (last call) |",
             "|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["env"], r["tag"])):
        wall = wall_clock(r)
        upd = r.get("updates_done")
        lines.append(f"| {r['env']} | {r['tag']} | {r.get('device', '?')} | {'-' if upd is None else upd} | "
                     f"{len(r.get('calls', [])) or 1} | {'-' if wall is None else f'{wall:.0f}'} | "
                     f"`{r.get('command', '')}` |")
    return "\n".join(lines)


def render(results_dir: str = "results", with_details: bool = True, last: int = 1, pool: bool = False) -> str:
    files = load_results(results_dir)
    if not files:
        return f"(no results under {results_dir}/<env>/<method>.json yet)"
    rows = pool_rows(files) if pool else files
    parts = []
    picks = load_picks(results_dir, rows)
    off = offline_table(rows, last, picks)
    if off:
        parts += ["### Offline RL (paper Table 1 layout)", "", off]
    il = paper_layout(rows, IMITATION_COLUMNS, False, PAPER_IMITATION, last, picks)
    if il:
        parts += ["", "### Few-shot imitation, 10 demos (paper Table 3 layout)", "", il]
    online = paper_layout(rows, ONLINE_COLUMNS, True, PAPER_ONLINE, last, picks)
    if online:
        parts += ["", "### Online RL (paper Table 4 layout)", "", online]
    oth = other_table(rows, last, picks)
    if oth:
        parts += ["", "### Other experiments", "", oth]
    pooled = [r for r in rows if "_parts" in r]
    if pooled:
        parts += ["", "Pooled rows (`--pool`): " + "; ".join(
            f"{r['env']} {r['tag']} = {' + '.join(r['_pooled_from'])} ({len(r['final_success'])} seeds)"
            for r in sorted(pooled, key=lambda r: (r["env"], r["tag"])))]
    if with_details:
        parts += ["", "### Runs", "", details(files)]
    return "\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m opal_jax table", description=__doc__.split("\n\n")[0])
    p.add_argument("--results-dir", default="results")
    p.add_argument("--out", default=None, help="also write the markdown here")
    p.add_argument("--no-details", action="store_true", help="omit the per-run device/command table")
    p.add_argument("--last", type=int, default=1, metavar="K",
                   help="each seed's mean over its last K evaluations instead of the final one (default 1); "
                        "a file with fewer than K evaluations keeps its final one")
    p.add_argument("--pool", action="store_true",
                   help="merge each <tag>_s<seeds>.json (more seeds run later, e.g. cql_opal_s4to7) into the "
                        "<tag> row of its environment")
    args = p.parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.last < 1:
        p.error(f"--last must be >= 1, got {args.last}")
    try:
        text = render(args.results_dir, with_details=not args.no_details, last=args.last, pool=args.pool)
    except ValueError as e:
        print(e, file=sys.stderr)
        return 2
    print(text)
    if args.out:
        write_text(args.out, text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
