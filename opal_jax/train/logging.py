"""Metric logs of a run: CSV files (one for training metrics, one for evaluations) and,
optionally, TensorBoard event files. Resuming truncates rows past the restored step so the
log of a resumed run reads like the log of a run that never stopped."""

from __future__ import annotations

import csv
import json
import math
import os
import time


def utc_now() -> str:
    """The `date` stamped into results and summary files: UTC, to the second."""
    return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())


class MetricsLogger:
    def __init__(self, run_dir: str, name: str, *, tensorboard: bool = False, truncate_after: int = 0):
        os.makedirs(run_dir, exist_ok=True)
        self.paths = {"train": os.path.join(run_dir, f"{name}.csv"),
                      "eval": os.path.join(run_dir, f"{name}_eval.csv")}
        for path in self.paths.values():
            _truncate(path, truncate_after)
        self._tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            self._tb = SummaryWriter(os.path.join(run_dir, "tb"), purge_step=truncate_after or None)

    def write(self, rows: list[dict]) -> None:
        for kind in ("train", "eval"):
            part = [r for r in rows if any(k.startswith("eval/") for k in r) == (kind == "eval")]
            if part:
                _append(self.paths[kind], part)
        if self._tb is not None:
            for r in rows:
                for k, v in r.items():
                    if k not in ("step", "run"):
                        self._tb.add_scalar(f"run{r['run']}/{k}", v, r["step"])

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


def _append(path: str, rows: list[dict]) -> None:
    exists = os.path.exists(path) and os.path.getsize(path) > 0
    if exists:
        with open(path, newline="") as f:
            fields = next(csv.reader(f), [])
    else:
        fields = list(rows[0].keys())
    known = len(fields)
    for r in rows:
        fields += [k for k in r if k not in fields]
    if exists and len(fields) > known:  # a new column (e.g. eval/success_sampled): widen the header
        with open(path, newline="") as f:
            old = list(csv.DictReader(f))
        _write_csv(path, fields, old)
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        if not exists:
            w.writeheader()
        w.writerows(rows)


def _truncate(path: str, after_step: int) -> None:
    if not os.path.exists(path):
        return
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
        fields = rows[0].keys() if rows else []
    keep = [r for r in rows if float(r["step"]) <= after_step]
    _write_csv(path, list(fields), keep)


def _write_csv(path: str, fields: list[str], rows: list[dict]) -> None:
    """(Over)write `path` with a header and `rows`; no rows leave it empty (no header either)."""
    with open(path, "w", newline="") as f:
        if rows:
            w = csv.DictWriter(f, fieldnames=fields)
            w.writeheader()
            w.writerows(rows)


def read_csv(path: str) -> list[dict]:
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in r.items() if v != ""} for r in csv.DictReader(f)]


def thin_csv(src: str, dst: str, every: int) -> list[dict]:
    """Copy the training CSV `src` to `dst` keeping the rows whose step is a multiple of `every`
    and those of its last step (the size to commit beside a results file: a 1e6-update run logs a
    row per seed every 1k updates); returns the rows kept, as `csv.DictReader` gives them."""
    if every < 1:
        raise ValueError(f"every={every} must be >= 1")
    with open(src, newline="") as f:
        reader = csv.DictReader(f)
        fields, rows = reader.fieldnames or [], list(reader)
    if not rows:
        raise ValueError(f"{src} holds no rows")
    last = max(int(float(r["step"])) for r in rows)
    keep = [r for r in rows if int(float(r["step"])) % every == 0 or int(float(r["step"])) == last]
    os.makedirs(os.path.dirname(os.path.abspath(dst)), exist_ok=True)
    _write_csv(dst, list(fields), keep)
    return keep


def write_text(path: str, text: str) -> None:
    """Write `text` to `path`, creating its folder (the `--out FILE` of the CLI reports)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        f.write(text)


def json_ready(obj):
    """`obj` as plain JSON values: numpy scalars and arrays become numbers and lists, tuples lists,
    and a float that is NaN or infinite becomes None (null), so a results file is strict JSON
    that any parser reads (Python's `json` would write the bare tokens NaN / Infinity, which
    `jq`, JavaScript and most other readers reject). Anything else JSON cannot hold becomes its
    `str`."""
    if isinstance(obj, dict):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if obj is None or isinstance(obj, (int, str)):  # bool is an int
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if hasattr(obj, "tolist"):  # numpy / jax scalars and arrays
        return json_ready(obj.tolist())
    return str(obj)


def json_text(obj) -> str:
    """`obj` (through `json_ready`) as indented strict JSON text: what `write_json` and
    `report_json` write."""
    return json.dumps(json_ready(obj), indent=1, allow_nan=False)


def write_json(path: str, obj) -> None:
    """`obj` as `json_text` at `path`: the results and summary files."""
    with open(path, "w") as f:
        f.write(json_text(obj))


def report_json(obj, path: str | None = None) -> None:
    """A CLI report: `obj` as `json_text` (strict, like the results files) on stdout and, with
    `path` (its `--out FILE`), in that file."""
    text = json_text(obj)
    print(text)
    if path:
        write_text(path, text + "\n")
