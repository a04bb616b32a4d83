"""`python -m opal_jax bench [--quick] [--only NAME ...] [--out FILE]`: speed benchmarks.

Every figure is a JSON row {what, device, batch, seeds, updates_per_s, windows_per_s,
ratio_vs_reference, reference, command, date, ...}; rows are printed as a table and, with
--out, written to a JSON file after every benchmark (so a run cut short keeps what it measured).

Method: the timed function is ONE jit of a `lax.scan` over K updates (the way the trainer runs);
it is called once to compile and warm up, then `reps` times with `block_until_ready`; the median
call gives updates/s = K / t and windows/s = K * batch * seeds / t. Data are random (antmaze
sizes: 29-d states, 8-d actions, 1000-step episodes); the speed of an update does not depend on
the values. Default sizes are the paper's (c=10, z=8, H=200, 4-layer bi-GRU) and are meant for a
GPU; --quick uses a small network (H=32, 2 GRU layers) and few updates, for a CPU.

Registry (`--only` picks entries; default all):
  opal        opal_jax.agents.opal update (sampling included), fast BiGRU, each batch size
  opal_seeds  `--seeds` independent runs vmapped in one jit (throughput, windows/s)
  opal_refgru the same update with the reference flax nn.RNN(GRUCell) encoder GRU
  gru         the encoder GRU alone, forward+backward: reference vs fast (rolled / unrolled /
              autodiff backward / gates recomputed)
  opal_variants  ablations at the smallest batch: autodiff backward; gates recomputed
  torch       benchmarks/torch_opal.py (plain PyTorch, cuDNN GRU) if torch imports
  envs        benchmarks/envs_bench.py:run(quick) if that file exists
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime as dt
import functools
import importlib
import importlib.util
import json
import re
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """What to run and at which sizes."""

    quick: bool = False
    """Small network and few updates (CPU smoke run) instead of the paper's sizes."""
    only: tuple[str, ...] = ()
    """Registry names to run; empty: all."""
    out: str | None = None
    """Write the rows as JSON to this file."""
    batches: tuple[int, ...] = (50, 4096)
    """Batch sizes (windows per update)."""
    seeds: int = 8
    """Runs vmapped together by `opal_seeds`."""
    reps: int = 3
    """Timed calls per figure (median reported)."""
    max_seconds: float = float("inf")
    """Skip the remaining benchmarks once this much wall time has passed."""
    hlo_dir: str | None = None
    """Write the optimized HLO of each OPAL update at the smallest batch here (for reading)."""
    hidden_override: int | None = None
    """Width H instead of the default (paper 200; --quick 32)."""
    gru_layers_override: int | None = None
    """GRU layers instead of the default (paper 4; --quick 2)."""

    @property
    def hidden(self) -> int:
        return self.hidden_override or (32 if self.quick else 200)

    @property
    def gru_layers(self) -> int:
        return self.gru_layers_override or (2 if self.quick else 4)

    def updates_per_call(self, batch: int) -> int:
        if self.quick:
            return 3
        return 200 if batch <= 256 else 20


OBS_DIM, ACT_DIM, C, LATENT = 29, 8, 10, 8


@dataclasses.dataclass
class Context:
    cfg: BenchConfig
    command: str
    date: str
    device: str
    rows: list[dict] = dataclasses.field(default_factory=list)

    def row(self, what: str, batch: int, updates_per_s: float, seeds: int = 1, device: str | None = None,
            **extra: Any) -> dict:
        r = {"what": what, "device": device or self.device, "batch": batch, "seeds": seeds,
             "updates_per_s": float(updates_per_s), "windows_per_s": float(updates_per_s) * batch * seeds,
             "ratio_vs_reference": None, "reference": None, "command": self.command, "date": self.date,
             "hidden": self.cfg.hidden, "gru_layers": self.cfg.gru_layers, "c": C, **extra}
        self.rows.append(r)
        return r


def device_name() -> str:
    d = jax.devices()[0]
    return d.device_kind if d.platform != "cpu" else f"cpu ({jax.device_count()} device, jax {jax.__version__})"


# --------------------------------------------------------------------------- timing and HLO

def time_jitted(fn: Callable, args: tuple, reps: int, donate: bool = True) -> tuple[float, float, Any, Any]:
    """(median seconds per call, compile+first-call seconds, last output, compiled) for a jitted
    fn(state, *rest) -> (state, scalar). The state is threaded through the calls (donated)."""
    jfn = jax.jit(fn, donate_argnums=(0,) if donate else ())
    t0 = time.perf_counter()
    compiled = jfn.lower(*args).compile()
    out = compiled(*args)
    jax.block_until_ready(out)
    first = time.perf_counter() - t0
    state, rest = out[0], args[1:]
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = compiled(state, *rest)
        jax.block_until_ready(out)
        times.append(time.perf_counter() - t0)
        state = out[0]
    return statistics.median(times), first, out, compiled


_NOT_KERNELS = {"parameter", "get-tuple-element", "tuple", "bitcast", "constant", "while", "conditional",
                "call", "after-all", "copy-start", "copy-done", "partition-id", "replica-id", "opt-barrier",
                "add-dependency", "async-start", "async-done", "async-update"}
_INSTR = re.compile(r"^\s+(?:ROOT\s+)?%?[\w.\-]+\s*=\s*.*?\s([a-z][a-z0-9\-]*)\((.*)$")


def _part_of_name(name: str) -> str:
    if "bigru" in name:
        return "gru_backward" if "transpose(" in name else "gru_forward"
    if "jvp(" not in name and "transpose(" not in name and not name.endswith("while/body/add") and (
            "tree_" in name or name.rsplit("/", 1)[-1] in ("add", "sub", "mul", "div", "sqrt", "pow")):
        return "optimizer"  # optax's per-leaf Adam arithmetic (outside the differentiated loss)
    return "rest"


def _kernel_part(line: str, computations: dict[str, list[str]]) -> str:
    """Which part of an OPAL update a kernel belongs to, from the op_name JAX stamps on its
    root or, for a fusion XLA named itself (pads, transposes), on the ops fused inside it."""
    m = re.search(r'op_name="([^"]+)"', line)
    if m is not None:
        return _part_of_name(m.group(1))
    callee = re.search(r"calls=%?([\w.\-]+)", line)
    inner = [re.search(r'op_name="([^"]+)"', x) for x in computations.get(callee.group(1), [])] if callee else []
    parts = {_part_of_name(x.group(1)) for x in inner if x is not None}
    # A fusion holding any backward op runs in the backward pass (XLA also fuses recomputed
    # forward values into backward kernels).
    return next((p for p in ("gru_backward", "gru_forward", "optimizer", "rest") if p in parts), "xla_glue")


def count_kernels(hlo_text: str, updates: int | None = None) -> dict[str, Any]:
    """Launches per update, read off optimized HLO: in every computation that is not a fusion's
    body, each top-level instruction that is not bookkeeping (a fusion, custom-call, copy, ...)
    is one kernel on a GPU; a while loop runs its body `known_trip_count` times. The update
    loop is the while whose trip count is `updates` (K), so `kernels_per_update` counts what one
    update launches, nested time loops (the reference GRU's) multiplied out, and
    `kernels_by_part` splits that count by origin (encoder GRU forward / backward, optimizer,
    XLA-inserted glue, the rest). A rough count (cuBLAS may launch two kernels for one gemm),
    meant for comparing variants."""
    lines = hlo_text.splitlines()
    bodies: dict[str, list[str]] = {}
    for line in lines:
        if line and not line[0].isspace() and line.rstrip().endswith("{") and "(" in line:
            body = bodies.setdefault(line.split()[0].lstrip("%"), [])
        elif line.startswith("  ") and bodies:
            body.append(line)
    comps: dict[str, dict] = {}
    cur = None
    for line in lines:
        if line and not line[0].isspace() and line.rstrip().endswith("{") and "(" in line:
            name = line.split()[1] if line.startswith("ENTRY") else line.split()[0]
            cur = comps.setdefault(name.lstrip("%"), {"parts": {}, "whiles": [], "calls": []})
            continue
        m = _INSTR.match(line) if cur is not None else None
        if m is None:
            continue
        op, rest = m.group(1), m.group(2)
        if op == "while":
            body = re.search(r"body=%?([\w.\-]+)", rest).group(1)
            cond = re.search(r"condition=%?([\w.\-]+)", rest).group(1)
            trip = re.search(r'"known_trip_count":\{"n":"(\d+)"', rest)
            cur["whiles"].append((body, cond, int(trip.group(1)) if trip else 1))
        elif op in ("call", "async-start"):
            callee = re.search(r"(?:to_apply|calls)=%?([\w.\-]+)", rest)
            if callee:
                cur["calls"].append(callee.group(1))
        elif op not in _NOT_KERNELS:
            part = _kernel_part(line, bodies)
            cur["parts"][part] = cur["parts"].get(part, 0) + 1

    def executed(name: str, depth: int = 0) -> dict[str, int]:
        c = comps.get(name)
        out: dict[str, int] = {}
        if c is None or depth > 50:
            return out

        def add(parts: dict[str, int], times: int = 1):
            for k, v in parts.items():
                out[k] = out.get(k, 0) + times * v

        add(c["parts"])
        for callee in c["calls"]:
            add(executed(callee, depth + 1))
        for body, cond, trip in c["whiles"]:
            add(executed(body, depth + 1), trip)
            add(executed(cond, depth + 1), trip)
        return out

    whiles = [w for c in comps.values() for w in c["whiles"]]
    entry = next((n for n in comps if n.startswith("main")), None)
    update_loops = [w for w in whiles if w[2] == updates] if updates else []
    by_part = None
    if update_loops:
        by_part = executed(update_loops[0][0])
        for k, v in executed(update_loops[0][1]).items():
            by_part[k] = by_part.get(k, 0) + v
    return {"kernels_per_update": sum(by_part.values()) if by_part is not None else None,
            "kernels_by_part": by_part,
            "kernels_whole_call": sum(executed(entry).values()) if entry else None,
            "while_loops": len(whiles)}


# --------------------------------------------------------------------------- data and OPAL

@functools.lru_cache(maxsize=1)
def random_device_data(num_transitions: int = 100_000, episode_len: int = 1000, seed: int = 0):
    from opal_jax.data.dataset import Dataset

    rng = np.random.default_rng(seed)
    n = num_transitions
    timeouts = (np.arange(n) % episode_len) == episode_len - 1
    ds = Dataset.from_arrays(
        rng.normal(size=(n, OBS_DIM)).astype(np.float32),
        np.clip(0.6 * rng.normal(size=(n, ACT_DIM)), -1.0, 1.0).astype(np.float32),
        np.zeros(n, np.float32), np.zeros(n, bool), timeouts)
    return ds.to_device(C)


@contextlib.contextmanager
def encoder_gru(cls):
    """Trace the OPAL encoder with another BiGRU class (benchmark-only swap)."""
    import opal_jax.nets.opal as nets_opal

    saved = nets_opal.BiGRU
    nets_opal.BiGRU = cls
    try:
        yield
    finally:
        nets_opal.BiGRU = saved


def _opal_cfg(cfg: BenchConfig, batch: int):
    from opal_jax.agents import opal

    return opal.OPALConfig(obs_dim=OBS_DIM, act_dim=ACT_DIM, c=C, latent_dim=LATENT, hidden=cfg.hidden,
                           gru_layers=cfg.gru_layers, batch_size=batch)


def _opal_scan(step_fn, k: int, fold_in=jax.random.fold_in):
    """K updates in one lax.scan; step keys fold the step index in, as the trainer derives them."""

    def run(state, data, key):
        def body(s, i):
            s, metrics = step_fn(s, data, fold_in(key, i))
            return s, metrics["loss"]

        state, losses = jax.lax.scan(body, state, jnp.arange(k))
        return state, losses[-1]

    return run


def _time_opal(ctx: Context, what: str, batch: int, seeds: int = 1) -> dict:
    from opal_jax.agents import opal

    cfg = ctx.cfg
    ocfg = _opal_cfg(cfg, batch)
    data = random_device_data()
    k = cfg.updates_per_call(batch)
    step = opal.make_step_fn(ocfg)
    init = lambda key: opal.init(key, ocfg)
    if seeds == 1:
        state, key, fold_in = jax.jit(init)(jax.random.key(0)), jax.random.key(1), jax.random.fold_in
    else:  # the scan over updates outside, the vmap over seeds inside each update
        step = jax.vmap(step, in_axes=(0, None, 0))
        state = jax.jit(jax.vmap(init))(jax.random.split(jax.random.key(0), seeds))
        key, fold_in = jax.random.split(jax.random.key(1), seeds), jax.vmap(jax.random.fold_in, in_axes=(0, None))
    run = _opal_scan(step, k, fold_in)
    t, first, out, compiled = time_jitted(run, (state, data, key), cfg.reps)
    loss = np.asarray(out[1])
    if not np.all(np.isfinite(loss)):
        raise FloatingPointError(f"{what}: loss {loss}")
    hlo = compiled.as_text()
    kernels = count_kernels(hlo, k)
    if cfg.hlo_dir and batch == min(cfg.batches):
        import pathlib

        pathlib.Path(cfg.hlo_dir).mkdir(parents=True, exist_ok=True)
        (pathlib.Path(cfg.hlo_dir) / f"{what}_b{batch}_s{seeds}.hlo.txt").write_text(hlo)
    return ctx.row(what, batch, k / t, seeds=seeds, compile_s=round(first, 2), updates_timed=k,
                   final_loss=float(np.mean(loss)), **kernels)


def bench_opal(ctx: Context) -> None:
    for b in ctx.cfg.batches:
        _time_opal(ctx, "opal_jax", b)


def bench_opal_variants(ctx: Context) -> None:
    """Ablations at the smallest batch: the fast BiGRU with autodiff's backward pass instead of
    the hand-written one, and with gates recomputed in the backward pass instead of saved."""
    from opal_jax.nets.gru import BiGRU

    with encoder_gru(functools.partial(BiGRU, custom_vjp=False)):
        _time_opal(ctx, "opal_jax_autodiff_gru", min(ctx.cfg.batches))
    with encoder_gru(functools.partial(BiGRU, recompute_gates=True)):
        _time_opal(ctx, "opal_jax_recompute_gru", min(ctx.cfg.batches))


def bench_opal_refgru(ctx: Context) -> None:
    from opal_jax.nets.gru import BiGRUReference

    with encoder_gru(BiGRUReference):
        for b in ctx.cfg.batches:
            _time_opal(ctx, "opal_jax_reference_gru", b)


def bench_opal_seeds(ctx: Context) -> None:
    _time_opal(ctx, "opal_jax_seeds", min(ctx.cfg.batches), seeds=ctx.cfg.seeds)


# --------------------------------------------------------------------------- GRU alone

def bench_gru(ctx: Context) -> None:
    from opal_jax.nets.gru import BiGRU, BiGRUReference

    cfg = ctx.cfg
    batch = min(cfg.batches)
    d_in = cfg.hidden + ACT_DIM + 1  # the encoder's GRU input: state features, action, mask
    x = jax.random.normal(jax.random.key(0), (batch, C, d_in))
    k = cfg.updates_per_call(batch)
    variants = {"bigru_reference": BiGRUReference(cfg.hidden, cfg.gru_layers),
                "bigru_fast_rolled": BiGRU(cfg.hidden, cfg.gru_layers, unroll=1),
                "bigru_fast_autodiff": BiGRU(cfg.hidden, cfg.gru_layers, custom_vjp=False),
                "bigru_fast_recompute": BiGRU(cfg.hidden, cfg.gru_layers, recompute_gates=True),
                "bigru_fast": BiGRU(cfg.hidden, cfg.gru_layers)}
    for what, model in variants.items():
        params = jax.jit(model.init)(jax.random.key(1), x)

        def run(params, x, model=model):
            def loss(p):
                y = model.apply(p, x)
                return jnp.mean(y[:, -1] * y[:, 0])

            def body(p, _):
                v, g = jax.value_and_grad(loss)(p)
                return jax.tree.map(lambda a, b: a - 1e-3 * b, p, g), v

            params, vs = jax.lax.scan(body, params, None, length=k)
            return params, vs[-1]

        t, first, _, compiled = time_jitted(run, (params, x), cfg.reps)
        ctx.row(what, batch, k / t, compile_s=round(first, 2), updates_timed=k,
                note="forward+backward+SGD of the encoder GRU alone", **count_kernels(compiled.as_text(), k))


# --------------------------------------------------------------------------- torch, envs

def bench_torch(ctx: Context) -> None:
    if importlib.util.find_spec("torch") is None:
        print("torch is not importable here: PyTorch reference skipped", file=sys.stderr)
        return
    from benchmarks import torch_opal

    cfg = ctx.cfg
    for b in cfg.batches:
        k = cfg.updates_per_call(b) if cfg.quick else (50 if b <= 256 else 10)
        r = torch_opal.bench(b, k, reps=cfg.reps, hidden=cfg.hidden, gru_layers=cfg.gru_layers)
        ctx.row("torch_reference", b, r["updates_per_s"], device=r["device"], updates_timed=k,
                torch=r["torch"], final_loss=r["final_loss"])


def bench_envs(ctx: Context) -> None:
    if importlib.util.find_spec("benchmarks.envs_bench") is None:
        print("benchmarks/envs_bench.py not present: environment benchmarks skipped", file=sys.stderr)
        return
    envs_bench = importlib.import_module("benchmarks.envs_bench")
    out = envs_bench.run(ctx.cfg.quick)
    for r in out if isinstance(out, list) else [out]:
        row = {"device": ctx.device, "command": ctx.command, "date": ctx.date, "ratio_vs_reference": None,
               "reference": None, **dict(r)}
        ctx.rows.append(row)


# Most informative first: a GPU run cut short by --max-seconds keeps these.
REGISTRY: dict[str, Callable[[Context], None]] = {
    "torch": bench_torch,
    "opal": bench_opal,
    "opal_seeds": bench_opal_seeds,
    "opal_refgru": bench_opal_refgru,
    "gru": bench_gru,
    "opal_variants": bench_opal_variants,
    "envs": bench_envs,
}


def add_ratios(rows: list[dict]) -> None:
    """ratio_vs_reference = windows/s over the reference's at the same batch (for one seed
    the same as the updates/s ratio). OPAL rows: PyTorch if it ran, else the reference-GRU
    update; GRU rows: the reference GRU."""
    index = {(r["what"], r.get("batch")): r for r in rows}
    for r in rows:
        refs = {k: ["bigru_reference"] for k in ("bigru_fast", "bigru_fast_rolled", "bigru_fast_autodiff",
                                                 "bigru_fast_recompute")}.get(
            r["what"], ["torch_reference", "opal_jax_reference_gru"] if r["what"].startswith("opal_jax") else [])
        for ref in refs:
            ref_row = index.get((ref, r["batch"]))
            if ref_row is not None and ref_row is not r:
                r["ratio_vs_reference"] = round(r["windows_per_s"] / ref_row["windows_per_s"], 2)
                r["reference"] = f"{ref} ({ref_row['device']}, batch {ref_row['batch']})"
                break


def format_table(rows: list[dict]) -> str:
    head = f"{'what':<24} {'device':<26} {'batch':>5} {'seeds':>5} {'updates/s':>10} {'windows/s':>11} {'ratio':>7}"
    lines = [head, "-" * len(head)]
    for r in rows:
        if "updates_per_s" not in r:
            lines.append(f"{r.get('what', '?'):<24} {json.dumps({k: v for k, v in r.items() if k not in ('command', 'date')})}")
            continue
        ratio = "" if r.get("ratio_vs_reference") is None else f"{r['ratio_vs_reference']:.2f}x"
        lines.append(f"{r['what']:<24} {str(r['device'])[:26]:<26} {r.get('batch', ''):>5} {r.get('seeds', 1):>5} "
                     f"{r['updates_per_s']:>10.1f} {r['windows_per_s']:>11.0f} {ratio:>7}")
    return "\n".join(lines)


def parse_args(argv: list[str]) -> BenchConfig:
    p = argparse.ArgumentParser(prog="python -m opal_jax bench", description="speed benchmarks (docs/notes/bench.md)")
    p.add_argument("--quick", action="store_true", help="small network, few updates (CPU)")
    p.add_argument("--only", action="append", default=[], metavar="NAME",
                   help=f"run only these (repeat or comma-separate): {', '.join(REGISTRY)}")
    p.add_argument("--out", default=None, help="write the JSON rows here")
    p.add_argument("--batches", default=None, help="comma-separated batch sizes (default 50,4096)")
    p.add_argument("--seeds", type=int, default=8, help="vmapped runs for opal_seeds")
    p.add_argument("--reps", type=int, default=3, help="timed calls after the warm-up one; the median is reported")
    p.add_argument("--max-seconds", type=float, default=float("inf"),
                   help="skip the benchmarks not started within this many seconds")
    p.add_argument("--hlo-dir", default=None, help="write optimized HLO of the OPAL updates here")
    p.add_argument("--hidden", type=int, default=None, help="width H (default 200; --quick 32)")
    p.add_argument("--gru-layers", type=int, default=None, help="GRU layers (default 4; --quick 2)")
    a = p.parse_args(argv)
    only = tuple(n for item in a.only for n in item.split(",") if n)
    unknown = [n for n in only if n not in REGISTRY]
    if unknown:
        p.error(f"unknown benchmark(s) {unknown}; choose from {list(REGISTRY)}")
    batches = tuple(int(b) for b in a.batches.split(",")) if a.batches else (50, 4096)
    sizes = [a.seeds, a.reps] + [v for v in (a.hidden, a.gru_layers) if v is not None]
    if any(b < 1 for b in batches) or any(v < 1 for v in sizes):
        p.error("--batches, --seeds, --reps, --hidden and --gru-layers must be positive")
    return BenchConfig(quick=a.quick, only=only, out=a.out, batches=batches, seeds=a.seeds, reps=a.reps,
                       max_seconds=a.max_seconds, hlo_dir=a.hlo_dir, hidden_override=a.hidden, gru_layers_override=a.gru_layers)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    cfg = parse_args(argv)
    ctx = Context(cfg, command="python -m opal_jax bench " + " ".join(argv),
                  date=dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"), device=device_name())
    t_start = time.perf_counter()
    for name, fn in REGISTRY.items():
        if cfg.only and name not in cfg.only:
            continue
        if time.perf_counter() - t_start > cfg.max_seconds:
            print(f"[bench] {name}: skipped (--max-seconds {cfg.max_seconds} reached)", file=sys.stderr)
            continue
        t0 = time.perf_counter()
        try:
            fn(ctx)
        except Exception as e:  # one broken benchmark must not lose the others' figures
            print(f"[bench] {name} failed: {type(e).__name__}: {e}", file=sys.stderr)
            ctx.rows.append({"what": name, "error": f"{type(e).__name__}: {e}", "device": ctx.device,
                             "command": ctx.command, "date": ctx.date})
        print(f"[bench] {name}: {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
        add_ratios(ctx.rows)
        if cfg.out:
            from opal_jax.train.logging import write_json  # strict JSON, like the results files
            write_json(cfg.out, ctx.rows)
    print(format_table(ctx.rows))
    return 1 if any("error" in r for r in ctx.rows) else 0


if __name__ == "__main__":
    raise SystemExit(main())
