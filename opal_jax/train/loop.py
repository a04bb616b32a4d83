"""The one trainer every phase runs through (OPAL pretraining, latent CQL, BC, IQL, ...).

A learner is two pure functions (docs/DESIGN.md):

    init_fn(key)                      -> state        (or init_fn(key, hparams) for sweeps)
    step_fn(state, data, key)         -> (state, metrics)   one update, samples its own batch

`train` vmaps both over runs (seeds, and optionally rows of a hyperparameter pytree), jits a
`lax.scan` over `log_every` updates once (`donate_argnums` on the state), and drives it from a
Python loop that owns everything with side effects: the progress bar, CSV/TensorBoard logs,
evaluation callbacks and orbax checkpoints. Step keys are `fold_in(run_key, step)`, so a run that
is killed and resumed from its last checkpoint ends with exactly the parameters of a run that
never stopped.

With `mesh=` (opal_jax/train/sharding.py) the same chunk is jitted with `in_shardings`/
`out_shardings`: runs spread over the mesh's 'seeds' axis, the dataset replicated, and batches a
learner passes through `shard_batch` split over its 'data' axis. Without a mesh (the default)
nothing here changes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import time
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from opal_jax.errors import CheckpointError, ConfigError
from opal_jax.train import sharding
from opal_jax.train.logging import MetricsLogger, json_ready


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Static settings of a training run (all hashable; nothing here is traced)."""

    num_steps: int
    """Total number of updates per run."""
    log_every: int = 100
    """Updates per jitted `lax.scan` chunk; metrics are averaged over a chunk and logged."""
    checkpoint_every: int = 0
    """Save a checkpoint every this many updates (rounded up to whole chunks); 0 = only at the end."""
    eval_every: int = 0
    """Call `eval_fn` every this many updates (rounded up to whole chunks); 0 = only at the end."""
    keep_checkpoints: int = 2
    """How many checkpoints to keep on disk."""
    progress: bool = True
    """Show a tqdm progress bar."""
    tensorboard: bool = False
    """Also write TensorBoard event files (tensorboardX) next to the CSV log."""
    desc: str = "train"
    """Label of the progress bar and the log files."""
    time_limit_s: float = 0.0
    """Wall-clock budget of this call in seconds (0 = none). Training stops at the first chunk
    boundary after which the next chunk plus the final evaluation would not fit, checkpoints,
    evaluates and returns with `TrainResult.steps_done < num_steps`; calling again resumes."""
    eval_reserve_s: float = 60.0
    """Seconds kept for the final evaluation under `time_limit_s` until an evaluation has been
    timed (afterwards: the longest evaluation so far)."""

    def __post_init__(self):
        if self.num_steps < 0:
            raise ConfigError(f"num_steps must be >= 0, got {self.num_steps}")
        if self.log_every < 1:
            raise ConfigError(f"log_every must be >= 1, got {self.log_every}")
        if self.time_limit_s < 0:
            raise ConfigError(f"time_limit_s must be >= 0, got {self.time_limit_s}")


@dataclasses.dataclass
class TrainResult:
    state: Any
    """Final state of every run, stacked on axis 0 (one row per seed / hyperparameter row)."""
    history: list[dict]
    """One row per logged chunk: {'step', 'run', metric: value}, plus eval rows {'step','run','eval/...'}."""
    steps_per_second: float
    """Updates per second per run, over the chunks this call ran (compile time excluded)."""
    resumed_from: int
    """Step the run resumed from (0 for a fresh run)."""
    steps_done: int = 0
    """Updates per run done so far (== the rounded-up num_steps unless time_limit_s stopped it)."""


def run_keys(seeds: Sequence[int]) -> jax.Array:
    """One PRNG key per run; seed i's key does not depend on which other seeds run beside it."""
    return jax.vmap(jax.random.PRNGKey)(jnp.asarray(list(seeds), dtype=jnp.uint32))


def _ceil_to(n: int, k: int) -> int:
    return -(-n // k) * k


def _in_mesh(mesh: Any):
    """The mesh JAX keeps in context while tracing (what `sharding.shard_batch` reads)."""
    return contextlib.nullcontext() if mesh is None else jax.set_mesh(mesh)


@functools.lru_cache(maxsize=16)
def make_chunk_fn(step_fn: Callable, log_every: int, mesh: Any = None) -> Callable:
    """jit(chunk)(state, data, keys, start_step) -> (state, mean metrics per run).

    `start_step` is traced, so every chunk reuses one compilation. With a mesh, state and keys
    are split over 'seeds', data and metrics replicated; call the result inside
    `jax.set_mesh(mesh)` so that `shard_batch` in `step_fn` sees the mesh when it is traced.

    Memoised on (step_fn, log_every, mesh): a later `train` in this process with the same
    step_fn object (a resume, the same experiment called again) gets this jitted function back
    and with it the compiled program. A new jit of the same code would be lowered again, and a
    second lowering need not match the first byte for byte (JAX numbers and deduplicates its
    private helper functions differently), so the persistent compilation cache would miss."""

    def one_run_step(state, data, key, step):
        return step_fn(state, data, jax.random.fold_in(key, step))

    # spmd_axis_name: sharding constraints inside step_fn (shard_batch) get the run axis on 'seeds'
    spmd = sharding.SEEDS if mesh is not None and sharding.SEEDS in mesh.axis_names else None
    vstep = jax.vmap(one_run_step, in_axes=(0, None, 0, None), spmd_axis_name=spmd)

    def chunk(state, data, keys, start_step):
        def body(carry, i):
            new_state, metrics = vstep(carry, data, keys, start_step + i)
            return new_state, metrics

        state, metrics = jax.lax.scan(body, state, jnp.arange(log_every))
        return state, jax.tree.map(lambda m: jnp.mean(m, axis=0), metrics)

    if mesh is None:
        return jax.jit(chunk, donate_argnums=(0,))
    runs, rep = sharding.run_sharding(mesh), sharding.replicated(mesh)
    return jax.jit(chunk, donate_argnums=(0,), in_shardings=(runs, rep, runs, rep), out_shardings=(runs, rep))


def init_runs(init_fn: Callable, seeds: Sequence[int], hparams: Any = None, mesh: Any = None) -> Any:
    """Initial states for every run, stacked on axis 0 (one jit, vmapped); with a mesh, made
    directly split over its 'seeds' axis."""
    keys = jax.vmap(lambda k: jax.random.fold_in(k, 0))(run_keys(seeds))
    args = (keys,)
    if hparams is not None:
        n = jax.tree.leaves(hparams)[0].shape[0]
        if n != len(seeds):
            raise ConfigError(f"hparams has {n} rows but {len(seeds)} seeds were given: one seed per row")
        args = (keys, hparams)
    if mesh is None:
        return _jit_init(init_fn)(*args)
    sharding.check_runs(mesh, len(seeds))
    runs = sharding.run_sharding(mesh)
    with _in_mesh(mesh):
        return _jit_init(init_fn, runs)(*sharding.place(args, runs))


def settle(state: Any) -> Any:
    """The state with the jit signature a checkpoint restore gives it: strong dtypes (a restore
    drops weak types) and arrays committed to their device (a restore commits them). A fresh
    and a resumed state then hit the same compiled chunk and evaluator; otherwise a weak type
    retraces and an uncommitted array recompiles them."""
    def one(x):
        if not isinstance(x, jax.Array):
            return x
        if x.aval.weak_type:
            x = jnp.asarray(x, x.dtype)
        return x if x.committed else jax.device_put(x, next(iter(x.devices())))

    return jax.tree.map(one, state)


@functools.lru_cache(maxsize=16)
def _jit_init(init_fn: Callable, out_shardings: Any = None) -> Callable:
    """jit(vmap(init_fn)), memoised like `make_chunk_fn`."""
    if out_shardings is None:
        return jax.jit(jax.vmap(init_fn))
    return jax.jit(jax.vmap(init_fn), out_shardings=out_shardings)


class Checkpointer:
    """Orbax checkpoints of the whole stacked state under `run_dir/checkpoints/<step>`.

    Orbax writes each step to a temporary directory and renames it when complete, so a run
    killed mid-save (kill -9 included) still finds its previous checkpoint intact."""

    def __init__(self, directory: str, keep: int = 2):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        self.directory = os.path.abspath(directory)
        self.manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
        )

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    # Orbax refuses zero-size arrays (an MJX model without actuator state has `data.act` of
    # shape (n, 0)): they are saved as None and come back from the restore template.

    def save(self, step: int, state: Any) -> None:
        state = jax.tree.map(lambda x: None if np.size(x) == 0 else x, state)
        self.manager.save(step, args=self._ocp.args.StandardSave(state))
        self.manager.wait_until_finished()

    def restore(self, step: int, like: Any) -> Any:
        abstract = jax.tree.map(lambda x: None if np.size(x) == 0 else self._ocp.utils.to_shape_dtype_struct(x), like)
        try:
            restored = self.manager.restore(step, args=self._ocp.args.StandardRestore(abstract))
        except Exception as e:  # orbax raises several types for structure mismatches
            raise CheckpointError(
                f"checkpoint {self.directory}/{step} does not match this run's state "
                f"(different config, seeds or learner?): {e}"
            ) from e
        return jax.tree.map(lambda empty, x: empty if x is None else x, like, restored)

    def close(self) -> None:
        self.manager.close()


def saved_steps(run_dir: str) -> list[int]:
    """The steps of the complete checkpoints under `run_dir/checkpoints` (sorted; [] for none or
    no such dir), read from the directory names without starting Orbax: a save in progress or
    killed mid-way is a temporary directory and does not count."""
    try:
        names = os.listdir(os.path.join(run_dir, "checkpoints"))
    except OSError:
        return []
    return sorted(int(n) for n in names if n.isdigit())


def _run_meta_path(run_dir: str) -> str:
    return os.path.join(run_dir, "run.json")


def _check_run_meta(run_dir: str, meta: dict) -> None:
    """Refuse to resume a run directory that was made with other seeds or step counts."""
    path = _run_meta_path(run_dir)
    if os.path.exists(path):
        with open(path) as f:
            old = json.load(f)
        for k in ("seeds", "log_every"):
            if k in old and old[k] != meta[k]:
                raise CheckpointError(
                    f"{run_dir} was started with {k}={old[k]}, this run asks for {k}={meta[k]}; "
                    "use a new --run-dir or the original settings"
                )
    os.makedirs(run_dir, exist_ok=True)
    with open(path, "w") as f:
        json.dump(meta, f, indent=1)


def check_settings(run_dir: str, settings: dict, *, name: str = "settings.json", hint: str = "") -> None:
    """Record an experiment's training settings in `run_dir/<name>` on its first call; on later
    calls, raise ConfigError naming every setting that differs (a run dir resumes only the run it
    was started as). Values JSON cannot hold are compared as their str; `hint` ends the error message."""
    settings = json_ready(settings)  # tuples -> lists, as read back
    path = os.path.join(run_dir, name)
    if os.path.exists(path):
        with open(path) as f:
            old = json.load(f)
        diff = sorted(k for k in set(old) | set(settings) if old.get(k) != settings.get(k))
        if diff:
            shown = ", ".join(f"{k}: {old.get(k)!r} there, {settings.get(k)!r} now" for k in diff)
            raise ConfigError(f"{run_dir} was started with other settings ({shown}){'; ' + hint if hint else ''}")
        return
    os.makedirs(run_dir, exist_ok=True)
    with open(path, "w") as f:
        json.dump(settings, f, indent=1)


def train(
    init_fn: Callable,
    step_fn: Callable,
    data: Any,
    cfg: TrainConfig,
    seeds: Sequence[int] = (0,),
    *,
    hparams: Any = None,
    run_dir: str | None = None,
    eval_fn: Callable[[Any, int], dict] | None = None,
    state: Any = None,
    mesh: Any = None,
) -> TrainResult:
    """Train `len(seeds)` runs in one vmapped jit. See the module docstring.

    eval_fn(state, step) -> {name: array of shape (runs,)} is called from Python between
    chunks (it may jit and vmap internally, e.g. an MJX evaluation of every run's policy).
    `state` (stacked) replaces `init_fn` when given, e.g. to continue from a pretrained state.
    With `run_dir`, checkpoints and logs go there and the run resumes from its latest checkpoint.
    `mesh` (a `jax.sharding.Mesh` from `sharding.make_mesh`) spreads runs over its 'seeds' axis
    and `shard_batch`ed batches over its 'data' axis; the result's state stays sharded. A
    checkpoint restores onto whatever mesh (or none) the resuming call uses.
    """
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ConfigError("at least one seed is required")
    if len(set(seeds)) != len(seeds) and hparams is None:
        raise ConfigError(f"seeds repeat: {seeds}")
    n_runs = len(seeds)
    if mesh is not None:
        sharding.check_runs(mesh, n_runs)
    if state is None:
        state = init_runs(init_fn, seeds, hparams, mesh=mesh)
    keys = jax.vmap(lambda k: jax.random.fold_in(k, 1))(run_keys(seeds))
    if mesh is not None:
        state = sharding.place(state, sharding.run_sharding(mesh))
        keys = sharding.place(keys, sharding.run_sharding(mesh))
        data = sharding.place(data, sharding.replicated(mesh))

    ckpt = logger = None
    start = 0
    if run_dir is not None:
        _check_run_meta(run_dir, {"seeds": seeds, "log_every": cfg.log_every, "num_steps": cfg.num_steps})
        ckpt = Checkpointer(os.path.join(run_dir, "checkpoints"), keep=cfg.keep_checkpoints)
        latest = ckpt.latest_step()
        if latest is not None:
            state = ckpt.restore(latest, state)
            start = int(latest)
        logger = MetricsLogger(run_dir, cfg.desc, tensorboard=cfg.tensorboard, truncate_after=start)
    state = settle(state)

    chunk = make_chunk_fn(step_fn, cfg.log_every, mesh=mesh)
    if mesh is None:
        def step_array(i):
            return jnp.asarray(i, jnp.int32)
    else:  # a global (replicated) scalar, which multi-host jit needs
        def step_array(i):
            return sharding.place(np.asarray(i, np.int32), sharding.replicated(mesh))
    total = _ceil_to(cfg.num_steps, cfg.log_every)
    if total != cfg.num_steps:
        warnings.warn(f"{cfg.desc}: {cfg.num_steps} steps is not a multiple of log_every={cfg.log_every}; "
                      f"whole chunks run, {total} steps in all", stacklevel=2)
    ckpt_every = _ceil_to(cfg.checkpoint_every, cfg.log_every) if cfg.checkpoint_every else 0
    eval_every = _ceil_to(cfg.eval_every, cfg.log_every) if cfg.eval_every else 0

    bar = None
    if cfg.progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=total, initial=start, desc=cfg.desc, unit="upd", dynamic_ncols=True)

    history: list[dict] = []
    run_time, run_steps = 0.0, 0
    step = start
    t_begin = time.perf_counter()
    eval_times: list[float] = []
    last_eval_at = None  # step of the latest evaluation of this call
    chunk_times: list[float] = []

    def out_of_time() -> bool:
        if not cfg.time_limit_s:
            return False
        reserve = max(eval_times) if eval_times else (cfg.eval_reserve_s if eval_fn is not None else 0.0)
        next_chunk = max(chunk_times[-3:]) if chunk_times else 0.0
        return time.perf_counter() - t_begin + next_chunk + reserve > cfg.time_limit_s

    def record(rows: list[dict], log: bool = True) -> None:
        history.extend(rows)
        if logger is not None and log:
            logger.write(rows)

    def do_eval(at: int) -> None:
        nonlocal last_eval_at
        if eval_fn is None:
            return
        t_eval = time.perf_counter()
        out = {k: np.asarray(v) for k, v in eval_fn(state, at).items()}
        eval_times.append(time.perf_counter() - t_eval)
        last_eval_at = at
        # re-evaluating a step an earlier call already logged (a finished run called again) is
        # returned in `history` but not written to the CSV twice
        record([{"step": at, "run": r, **{f"eval/{k}": float(v[r]) for k, v in out.items()}}
                for r in range(n_runs)], log=at > start or start == 0)
        if bar is not None:
            bar.write(f"[{cfg.desc}] step {at}: " + ", ".join(f"{k}={v.mean():.3f}" for k, v in out.items()))

    try:
        while step < total:
            t0 = time.perf_counter()
            with _in_mesh(mesh):
                state, metrics = chunk(state, data, keys, step_array(step))
            metrics = jax.device_get(metrics)
            dt = time.perf_counter() - t0
            if step > start:  # the first chunk of a call includes compilation
                run_time, run_steps = run_time + dt, run_steps + cfg.log_every
                chunk_times.append(dt)
            step += cfg.log_every
            record([{"step": step, "run": r, **{k: float(np.asarray(v)[r]) for k, v in metrics.items()}}
                    for r in range(n_runs)])
            bad = {k: np.asarray(v) for k, v in metrics.items() if not np.all(np.isfinite(np.asarray(v)))}
            if bad:
                shown = "; ".join(f"'{k}': {v}" for k, v in bad.items())
                raise FloatingPointError(
                    f"[{cfg.desc}] metrics not finite at step {step} ({shown}); "
                    "lower the learning rate or check the data for outliers"
                )
            if bar is not None:
                bar.update(cfg.log_every)
                post = {k: f"{float(np.mean(v)):.4g}" for k, v in list(metrics.items())[:4]}
                if run_steps:
                    post["upd/s"] = f"{run_steps / run_time:.0f}"
                bar.set_postfix(post)
            if eval_every and step % eval_every == 0 and step < total:
                do_eval(step)
            if ckpt is not None and ckpt_every and step % ckpt_every == 0 and step < total:
                ckpt.save(step, state)
            if step < total and out_of_time():
                msg = (f"[{cfg.desc}] time limit {cfg.time_limit_s:.0f} s: stopping at step {step} of {total}"
                       + ("; the same call resumes from here" if ckpt is not None else ""))
                bar.write(msg) if bar is not None else print(msg, flush=True)
                break
        if (start < total or eval_fn is not None) and step != last_eval_at:
            do_eval(step)
        if ckpt is not None and (ckpt.latest_step() or 0) < step:
            ckpt.save(step, state)
    finally:
        if bar is not None:
            bar.close()
        if logger is not None:
            logger.close()
        if ckpt is not None:
            ckpt.close()

    return TrainResult(state=state, history=history,
                       steps_per_second=(run_steps / run_time) if run_time else float("nan"),
                       resumed_from=start, steps_done=step)


def unstack(state: Any, i: int) -> Any:
    """Run i's state out of a stacked state."""
    return jax.tree.map(lambda x: x[i], state)
