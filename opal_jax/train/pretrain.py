"""OPAL pretraining: dataset -> `Primitives`, through the generic trainer (`train/loop.py`).

Python:  `pretrain(dataset, PretrainConfig(...), seeds=(0, 1)) -> Primitives | list[Primitives]`
CLI:     `python -m opal_jax pretrain --dataset PATH --seeds 0,1 [--num-updates N --hidden H ...]`

All seeds train in one vmapped jit. Episodes are split once (by `split_seed`) into train and
held-out validation; the validation NLL/KL of every run is logged every `eval_every` updates
(`<run_dir>/pretrain_eval.csv`). With `run_dir`, orbax checkpoints go to
`<run_dir>/checkpoints` and a rerun with the same arguments resumes from the latest one; the
primitives of run i are saved to `<run_dir>/primitives/seed_<s>` and the plots next to them.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import sys
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from opal_jax.agents import opal
from opal_jax.errors import ConfigError, DatasetError
from opal_jax.primitives import Primitives
from opal_jax.train.logging import write_json


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    """Settings of an OPAL pretraining run. Defaults are CPU-sized (H=64, one GRU layer);
    `--paper` selects the paper's networks (H=200, 4 GRU layers)."""

    dataset: str = ""
    """Dataset path (D4RL HDF5, Minari directory, OGBench / plain .npz). CLI only."""
    seeds: tuple[int, ...] = (0,)
    """Seeds, trained together in one vmapped jit."""
    run_dir: str | None = None
    """Checkpoints, logs, saved primitives and plots; reruns resume from here."""
    num_updates: int = 2000
    """Updates per seed (paper: 100 epochs of ~1e6 windows at batch 50 = 2e6)."""
    log_every: int = 100
    """Updates per jitted chunk (metrics averaged over it)."""
    eval_every: int = 500
    """Held-out NLL/KL every this many updates (0: only at the end)."""
    checkpoint_every: int = 1000
    """Checkpoint every this many updates (0: only at the end); needs run_dir."""
    time_limit: float = 0.0
    """Wall-clock budget of this call in seconds (0: none): stop at a chunk boundary in time,
    checkpoint, save the primitives reached so far; the same command resumes."""
    val_fraction: float = 0.1
    """Fraction of episodes held out for validation (0: none)."""
    val_windows: int = 4096
    """At most this many held-out windows (evenly spaced) per evaluation."""
    split_seed: int = 0
    """Seed of the train/validation episode split (the same for every training seed)."""
    c: int = 10
    """Window length."""
    latent_dim: int = 8
    """dim z."""
    hidden: int = 64
    """Width H of the MLPs and the GRU (paper: 200)."""
    gru_layers: int = 1
    """Bi-GRU layers (paper: 4)."""
    batch_size: int = 50
    """Windows per update."""
    autoregressive: bool = False
    """Autoregressive primitive policy (kitchen)."""
    action_dist: str = "clipped"
    """'clipped' or 'tanh' Gaussian primitive policy."""
    grad_clip: float | None = None
    """Global-norm gradient clipping (None: off)."""
    decoder_obs_from: int = 0
    """The primitive policy sees obs[decoder_obs_from:] only (2: AntMaze without xy; 0: the whole
    state, the paper's). `OPALConfig.decoder_obs_from`."""
    decoder_hidden: int | None = None
    """Width of the primitive policy's layers (None: H, the paper's). `OPALConfig.decoder_hidden`."""
    decoder_layers: int = 2
    """Hidden layers of the primitive policy (paper: 2). `OPALConfig.decoder_layers`."""
    lr: float = 1e-3
    """Adam learning rate."""
    beta: float = 0.1
    """KL weight."""
    cut_flips: int = -1
    """Ant datasets: train on each episode only up to its first upside-down state
    (`envs.antmaze.upside_down`) less this many steps before it (the lead-in to the flip), to
    learn primitives without the flips; -1: off. The held-out episodes stay whole, so the
    validation NLL stays comparable with uncut runs."""
    init_from: str | None = None
    """Saved Primitives directory (`primitives/seed_<s>` of an earlier run) that every seed starts
    from instead of random weights, with a fresh Adam state: continues a pretraining whose
    checkpoints are gone (another machine) from its ~11 MB of weights. Networks must match."""
    paper: bool = False
    """Paper-size networks: hidden=200, gru_layers=4 (overrides those two fields)."""
    plots: bool = True
    """Write the latent and decoded-rollout plots into run_dir."""
    xy_dims: tuple[int, int] = (0, 1)
    """Observation indices of the agent's xy (for colouring latents by displacement)."""
    tensorboard: bool = False
    """Also write TensorBoard logs."""
    progress: bool = True
    """Progress bar."""
    devices: str = "1"
    """Devices to spread runs (then each batch) over: a number or 'all' (train/sharding.py)."""

    def model_config(self, obs_dim: int, act_dim: int, action_low=-1.0, action_high=1.0) -> opal.OPALConfig:
        hidden, layers = (200, 4) if self.paper else (self.hidden, self.gru_layers)
        return opal.OPALConfig(
            obs_dim=obs_dim, act_dim=act_dim, c=self.c, latent_dim=self.latent_dim, hidden=hidden,
            gru_layers=layers, batch_size=self.batch_size, autoregressive=self.autoregressive,
            action_dist=self.action_dist, action_low=action_low, action_high=action_high,
            grad_clip=self.grad_clip, decoder_obs_from=self.decoder_obs_from,
            decoder_hidden=self.decoder_hidden, decoder_layers=self.decoder_layers)


def action_bounds(dataset) -> tuple[Any, Any]:
    """Bounds of the primitive policy: the dataset's declared bounds; else [-1, 1] when every
    action lies inside it (the D4RL convention); else the data's per-dimension range."""
    if dataset.action_low is not None and dataset.action_high is not None:
        lo, hi = np.broadcast_to(dataset.action_low, (dataset.action_dim,)), np.broadcast_to(
            dataset.action_high, (dataset.action_dim,))
    elif np.all(np.abs(dataset.actions) <= 1.0):
        return -1.0, 1.0
    else:
        lo, hi = dataset.actions.min(0), dataset.actions.max(0)
        hi = np.where(hi > lo, hi, lo + 1.0)
    if np.all(lo == lo[0]) and np.all(hi == hi[0]):
        return float(lo[0]), float(hi[0])
    return tuple(float(v) for v in lo), tuple(float(v) for v in hi)


def _val_batch(val_ds, c: int, max_windows: int):
    from opal_jax.data.windows import all_windows, window_starts

    try:
        starts = window_starts(val_ds, c)
    except DatasetError as e:
        raise DatasetError(f"the held-out episodes have no window of length c={c} ({e}); raise "
                           "--val-fraction, change --split-seed or pass --val-fraction 0",
                           source=val_ds.source, field="episodes") from e
    if starts.size > max_windows:
        starts = starts[np.linspace(0, starts.size - 1, max_windows).round().astype(np.int64)]
    return jax.tree.map(jnp.asarray, all_windows(val_ds, c, starts=starts))


@functools.lru_cache(maxsize=16)
def _val_runner(cfg: opal.OPALConfig):
    """jit(params_stacked, batch) -> validation metrics per run, memoised on the config."""
    return jax.jit(lambda params, batch: jax.vmap(lambda p: opal.evaluate(p, cfg, batch))(params))


def make_eval_fn(cfg: opal.OPALConfig, val_batch):
    """eval_fn(stacked_state, step) -> {'val_nll', 'val_kl', 'val_nll_per_step'}, each (runs,)."""
    run = _val_runner(cfg)

    def eval_fn(state, step):
        m = run(state.params, val_batch)
        return {"val_nll": m["nll"], "val_kl": m["kl"], "val_nll_per_step": m["nll_per_step"]}

    return eval_fn


def _start_params(init_from: str | None, cfg: opal.OPALConfig):
    """Weights of the saved primitives at `init_from` (None: random init), checked against `cfg`."""
    if not init_from:
        return None
    prim = Primitives.load(init_from)
    mine, theirs = dataclasses.asdict(cfg), dataclasses.asdict(prim.config)
    diff = {k: (theirs[k], mine[k]) for k in mine if k != "batch_size" and theirs.get(k) != mine[k]}
    if diff:
        raise ConfigError(f"--init-from {init_from}: its networks differ from this run's "
                          f"(field: saved vs here) {diff}")
    return prim.params


def _load(dataset):
    if isinstance(dataset, (str, os.PathLike)):
        from opal_jax.data.loaders import load_dataset

        return load_dataset(dataset)
    return dataset


def pretrain(dataset, config: PretrainConfig | None = None, *, seeds: Sequence[int] | None = None,
             run_dir: str | None = None, hparams: opal.OPALHParams | None = None,
             return_result: bool = False, **overrides):
    """Learn OPAL primitives on `dataset` (a Dataset or a path).

    `config` fields may be overridden by keyword (`num_updates=..., hidden=...`); `seeds` and
    `run_dir` likewise. `hparams`: an `OPALHParams` whose leaves have one row per seed (a sweep
    over lr / beta); default: every seed uses `config.lr`, `config.beta`.
    Returns `Primitives` for one seed, a list of them for several (and with `return_result`,
    also the trainer's `TrainResult`).
    """
    from opal_jax.train.loop import TrainConfig, init_runs, train, unstack

    config = config or PretrainConfig()
    if seeds is not None:
        overrides["seeds"] = tuple(int(s) for s in seeds)
    if run_dir is not None:
        overrides["run_dir"] = run_dir
    try:
        config = dataclasses.replace(config, **overrides)
    except TypeError as e:
        raise ConfigError(f"pretrain: {e}") from e
    if config.cut_flips < -1:  # before the dataset is read
        raise ConfigError(f"cut_flips={config.cut_flips}: -1 (off) or the steps cut before each flip (>= 0)")
    ds = _load(dataset)
    seeds = list(config.seeds)
    low, high = action_bounds(ds)
    cfg = config.model_config(ds.obs_dim, ds.action_dim, low, high)

    val_batch = None
    if config.val_fraction > 0:
        if ds.num_episodes < 2:
            raise DatasetError(f"val_fraction={config.val_fraction} needs at least 2 episodes, the dataset has "
                               f"{ds.num_episodes}; pass val_fraction=0", source=ds.source, field="episodes")
        train_ds, val_ds = ds.split_episodes(config.val_fraction, seed=config.split_seed)
        val_batch = _val_batch(val_ds, cfg.c, config.val_windows)
    else:
        train_ds = ds
    if config.cut_flips >= 0:
        from opal_jax.envs.antmaze import cut_flips  # mujoco is imported only for ant data

        train_ds = cut_flips(train_ds, config.cut_flips)
    data = train_ds.to_device(cfg.c)

    if hparams is None:
        n = len(seeds)
        hparams = opal.OPALHParams(lr=jnp.full((n,), config.lr, jnp.float32),
                                   beta=jnp.full((n,), config.beta, jnp.float32))

    init_fn = opal.make_init_fn(cfg)
    state = None
    start_params = _start_params(config.init_from, cfg)
    if start_params is not None:
        # Adam's moments start at zero whatever the weights, so only the weights are replaced;
        # outside the init jit, where they would be compiled in as ~11 MB of constants
        state = init_runs(init_fn, seeds, hparams)
        state = state.replace(params=jax.tree.map(lambda x: jnp.broadcast_to(x, (len(seeds),) + x.shape),
                                                  start_params))

    tcfg = TrainConfig(num_steps=config.num_updates, log_every=config.log_every,
                       checkpoint_every=config.checkpoint_every if config.run_dir else 0,
                       eval_every=config.eval_every, progress=config.progress,
                       tensorboard=config.tensorboard, desc="pretrain",
                       time_limit_s=float(config.time_limit), eval_reserve_s=10.0)
    if config.run_dir:
        os.makedirs(config.run_dir, exist_ok=True)
        write_json(os.path.join(config.run_dir, "opal_config.json"),
                   {"pretrain": dataclasses.asdict(config), "model": dataclasses.asdict(cfg),
                    "dataset": ds.source, "train_windows": data.num_windows})
    from opal_jax.train.sharding import make_mesh, parse_devices

    n_dev = parse_devices(config.devices)
    mesh = None if n_dev == 1 else make_mesh(n_dev, runs=len(seeds))
    result = train(init_fn, opal.make_step_fn(cfg), data, tcfg, seeds, hparams=hparams,
                   run_dir=config.run_dir, mesh=mesh, state=state,
                   eval_fn=make_eval_fn(cfg, val_batch) if val_batch is not None else None)

    prims = [Primitives(params=unstack(result.state, i).params, config=cfg) for i in range(len(seeds))]
    if config.run_dir:
        _write_outputs(config, prims, seeds, result, val_batch)
    out = prims[0] if len(prims) == 1 else prims
    return (out, result) if return_result else out


def _write_outputs(config: PretrainConfig, prims, seeds, result, val_batch) -> None:
    summary = {"steps_per_second": result.steps_per_second, "steps_done": int(result.steps_done),
               "num_updates": int(config.num_updates), "runs": []}
    last_eval = {}
    for row in result.history:
        if any(k.startswith("eval/") for k in row):
            last_eval[row["run"]] = {k[5:]: v for k, v in row.items() if k.startswith("eval/")}
    for i, (prim, seed) in enumerate(zip(prims, seeds, strict=True)):
        path = prim.save(os.path.join(config.run_dir, "primitives", f"seed_{seed}"))
        summary["runs"].append({"seed": seed, "path": path, **last_eval.get(i, {})})
    write_json(os.path.join(config.run_dir, "summary.json"), summary)
    if config.plots and val_batch is not None:
        from opal_jax.viz import plot_decoded_rollouts, plot_latents

        for prim, seed in zip(prims, seeds, strict=True):
            plot_latents(prim, val_batch, os.path.join(config.run_dir, f"latents_seed_{seed}.png"),
                         xy_dims=config.xy_dims)
            plot_decoded_rollouts(prim, val_batch,
                                  os.path.join(config.run_dir, f"decoded_seed_{seed}.png"),
                                  key=jax.random.key(seed), xy_dims=config.xy_dims)


# ---------------------------------------------------------------------------- CLI

def main(argv: list[str] | None = None) -> int:
    import tyro

    argv = list(sys.argv[1:] if argv is None else argv)
    # `--seeds 0,1,2` (the spelling) as well as tyro's `--seeds 0 1 2`
    argv = [tok for a in argv for tok in (a.split(",") if "," in a and not a.startswith("-") else [a])]
    config = tyro.cli(PretrainConfig, args=argv, prog="python -m opal_jax pretrain",
                      description=__doc__.split("\n\n")[0])
    if not config.dataset:
        print("pretrain: --dataset PATH is required", file=sys.stderr)
        return 2
    run_dir = config.run_dir or os.path.join("runs", "pretrain",
                                             os.path.splitext(os.path.basename(config.dataset.rstrip("/")))[0])
    prims = pretrain(config.dataset, config, run_dir=run_dir)
    prims = prims if isinstance(prims, list) else [prims]
    with open(os.path.join(run_dir, "summary.json")) as f:
        summary = json.load(f)
    for r in summary["runs"]:
        extra = ", ".join(f"{k}={v:.4g}" for k, v in r.items() if k.startswith("val_"))
        print(f"seed {r['seed']}: primitives saved to {r['path']}" + (f" ({extra})" if extra else ""))
    return 0
