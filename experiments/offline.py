"""Offline RL with primitives (paper Sec. 3.2 / 5.1, Table 1): CQL+OPAL against BC, CQL and IQL.

    python -m opal_jax offline --env antmaze-medium-diverse --method cql_opal --seeds 0,1,2,3

Pipeline of one call (every phase trains all seeds in one vmapped jit through train/loop.py,
checkpointed under --run-dir and resumed from there when the call is repeated; the run dir's
offline_settings.json makes a call with other training settings under the same --tag fail
instead of resuming; a larger --num-updates continues the run; a finished run called again with
the same settings is skipped, its results file read back):

1. data: `--dataset PATH`, else generated in-process by the D4RL "diverse" recipe
   (`envs/datagen.py`, deterministic given --data-seed), optionally saved with --save-dataset.
2. (cql_opal*) primitives: `--primitives DIR` (a saved `Primitives`, or a pretraining run dir
   with primitives/seed_<i>), else OPAL is pretrained here, one set of primitives per seed.
3. (cql_opal*) relabel with each seed's encoder: D_hi = (s_0, z, sum gamma^t r_t, s_c, done),
   D_lo = (tau, z); fine-tune each seed's primitive policy on its D_lo with latent BC.
4. offline RL: CQL over z with discount gamma^c (cql_opal), or CQL / IQL / BC on raw actions.
5. evaluation: `--eval-episodes` (100) episodes per seed under the D4RL protocol every
   --eval-every updates and at the end, all seeds' episodes in one jit; hierarchical for
   cql_opal (z every c steps from the task policy, the primitive policy in between).
6. outputs: results/<env>/<tag>.json (per-seed curves and final success, config, command,
   wall-clock, device), <tag>_curve.png (mean and spread over seeds) and <tag>_heatmap.png
   (state visitation of the final policies, paper Fig. 3).

Method names: cql_opal, cql_opal_c1 (the c = 1 ablation), cql, iql, bc. dim z is --latent-dim;
the results file is tagged accordingly (e.g. cql_opal_z4). `--sweep NAME=V1,V2,...` trains every
value of one learner hyperparameter with every seed in the same jit, one results file per value
(<tag>_<NAME><value>.json) and <tag>_sweep.png with all their curves.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import shlex
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from experiments.configs.offline import METHODS, preset
from opal_jax.cli import add_dataclass_flags
from opal_jax.envs.plots import plot_visitation
from opal_jax.envs.registry import integrator_label, resolve_integrator
from opal_jax.errors import ConfigError
from opal_jax.train.logging import json_ready, utc_now, write_json
from opal_jax.train.sharding import shard_batch


@dataclasses.dataclass(frozen=True)
class OfflineConfig:
    """Flags of `python -m opal_jax offline`. Fields left at None take the per-env/method preset
    (experiments/configs/offline.py)."""

    env: str = "pointmaze-umaze-diverse"
    """dataset / env name, e.g. antmaze-medium-diverse."""
    method: str = "cql_opal"
    """cql_opal | cql_opal_c1 | cql | iql | bc, or several comma-separated (one dataset for all)."""
    seeds: tuple[int, ...] = (0,)
    """seeds, trained together in one vmapped jit."""
    dataset: str | None = None
    """dataset file; default: generate it in-process."""
    num_transitions: int | None = None
    """transitions to generate when no --dataset is given."""
    data_seed: int = 0
    """seed of the generated dataset (the same data for every method)."""
    save_dataset: str | None = None
    """write the generated dataset here (D4RL HDF5)."""
    integrator: str | None = None
    """the ant's MJX integrator for generated data and for evaluation: 'Euler' (ours) or 'RK4'
    (D4RL's). Default: the one the --dataset file records (`data generate --integrator`), else
    Euler; naming another than the file records is an error (a file that records none, e.g.
    D4RL's own, takes the flag)."""
    primitives: str | None = None
    """saved Primitives dir, or a pretraining run dir with primitives/seed_<i>; default: pretrain."""
    c: int | None = None
    """primitive length (cql_opal_c1 forces 1)."""
    latent_dim: int | None = None
    """dim z."""
    pretrain_updates: int | None = None
    """OPAL pretraining updates per seed (only without --primitives)."""
    pretrain_batch: int | None = None
    """windows per pretraining update."""
    pretrain_hidden: int | None = None
    """width H of OPAL's MLPs and GRU (paper: 200)."""
    pretrain_gru_layers: int | None = None
    """bi-GRU layers of the encoder (paper: 4)."""
    finetune_updates: int | None = None
    """latent-BC updates of the primitive policy on D_lo (0: no fine-tuning)."""
    finetune_batch: int | None = None
    """windows per fine-tuning update."""
    primitive_lr: float | None = None
    """learning rate of OPAL pretraining and of the fine-tuning."""
    z_mode: str | None = None
    """'mean' or 'sample' latents for relabelling."""
    z_bound: str | None = None
    """'tanh': task policy tanh-bounded to [-z_scale, z_scale]; 'none': unbounded Gaussian."""
    z_scale: float | None = None
    """bound of z for every seed; default: per set of primitives, the 99.9% quantile of |z| over
    its D_hi, rounded up to 0.5 (one bound per seed with per-seed primitives)."""
    num_updates: int | None = None
    """offline-RL updates per seed."""
    batch_size: int | None = None
    """transitions per offline-RL update (high-level ones for cql_opal)."""
    actor_hidden: tuple[int, ...] | None = None
    """policy MLP widths, comma-separated."""
    critic_hidden: tuple[int, ...] | None = None
    """Q / V MLP widths, comma-separated."""
    actor_lr: float | None = None
    """policy learning rate."""
    critic_lr: float | None = None
    """Q / V learning rate."""
    discount: float | None = None
    """per env step; CQL+OPAL uses discount ** c per high-level step."""
    reward_scale: float | None = None
    """per-step reward shaping r' = scale * r + shift."""
    reward_shift: float | None = None
    """per-step reward shaping r' = scale * r + shift."""
    flip_terminal: float | None = None
    """AntMaze: end every episode of the offline-RL data at the step into the ant's first
    upside-down state (it cannot get up), a terminal whose shaped reward is this value (after
    --reward-scale/--reward-shift: e.g. -200 under r - 1, where never reaching the goal is worth
    -100), so the critic sees a flip as worse than a time-out; unset: the data as recorded. Not
    the paper's (D4RL's antmaze never ends on a flip); OPAL pretraining keeps the whole episodes
    and the evaluation is unchanged."""
    cql_weight: float | None = None
    """CQL(H) weight on the gap logsumexp Q - Q(data) (the fixed alpha without --lagrange)."""
    target_gap: float | None = None
    """Lagrange target tau of that gap (with --lagrange true)."""
    lagrange: bool | None = None
    """true: learn alpha' so the CQL gap stays at --target-gap; false: fixed --cql-weight."""
    max_target_backup: bool | None = None
    """back up the max over sampled next actions instead of one sample."""
    bc_steps: int | None = None
    """CQL policy warm-up updates by behaviour cloning."""
    actor_bc_weight: float | None = None
    """CQL: weight of a BC term in the actor's loss throughout training, ||mode pi(s) - a_data||^2
    scaled by the batch's mean |Q| (TD3+BC's normalisation; 0.4 is its alpha = 2.5); 0 = plain CQL.
    For CQL+OPAL it keeps the task policy's z near the encoder's latents of the data."""
    expectile: float | None = None
    """IQL expectile tau of the value loss."""
    beta: float | None = None
    """IQL inverse temperature of advantage-weighted regression."""
    sweep: str | None = None
    """NAME=V1,V2,...: train each value of one learner hyperparameter (a field of the method's
    CQLHparams, IQLHparams or BCHparams, e.g. cql_weight=1,2,5) with every seed, all values x seeds
    runs in one vmapped jit. Run (value, seed) shares the seed's key, batches and primitives with
    the other values' runs, so the values differ in that number only. One results file per value,
    <tag>_<NAME><value>.json; the value replaces the flag of the same name."""
    eval_every: int | None = None
    """evaluate every this many updates (and at the end)."""
    eval_episodes: int | None = None
    """evaluation episodes per seed (D4RL protocol: 100)."""
    eval_seed: int = 12345
    """key of the evaluation episodes (the same goals for every method and seed)."""
    eval_policy: str = "mode"
    """how the evaluated policy acts: 'mode' (the default; CQL+OPAL's task policy picks the mode of
    z every c steps) or 'sample' (it draws z ~ pi_psi(z|s), as the paper's "Act" step reads; flat
    policies sample their actions). Logged as eval/success_sampled, so a run's two curves stay apart.
    'prior_q' (CQL+OPAL only; not the paper's): every c steps --eval-candidates latents drawn from
    the prior rho(z|s), clipped to the task policy's box, and the one the critic rates highest (min
    of the twin Qs), an EMaQ-style choice that keeps z where the data's latents are; eval/success_prior_q."""
    eval_candidates: int = 16
    """latents drawn from the prior per choice under --eval-policy prior_q."""
    eval_replan: int = 0
    """CQL+OPAL: in evaluation the task policy picks a new z every this many low-level steps (0:
    every c, the paper's). 1 re-picks it at every step from the state the agent is in (the
    primitive policy pi(a|s,z) has no clock, so each step is a window's first); not the paper's
    setting. Logged as eval/success_replan<K>, so a run's curves stay apart."""
    log_every: int | None = None
    """updates per jitted chunk (training metrics averaged over it)."""
    run_dir: str | None = None
    """root of checkpoints and logs; each method uses <run_dir>/<tag> (default: runs/offline/<env>)."""
    results_dir: str = "results"
    """where <env>/<tag>.json and its plots are written."""
    tag: str | None = None
    """results file name; default: the method (+ _z<dim> when dim z != 8)."""
    time_limit: float = 0.0
    """wall-clock budget of each method's run in seconds (0 = none): offline RL stops early
    (checkpointed and evaluated; `updates_done` in the results) so the run ends within it;
    the same command again resumes to --num-updates."""
    eval_reserve: float = 45.0
    """with --time-limit: seconds kept for the final evaluation until one has been timed in this
    call (the first one compiles the MJX rollout: ~35 s on an H100 for antmaze)."""
    devices: str = "1"
    """accelerators to spread the runs over: N or 'all' (seeds first, then each batch; 1 = no mesh)."""
    progress: bool = True
    """progress bars."""


# settings that do not enter the trained state: a run dir resumes under any of them (a larger
# --num-updates continues the run)
_NOT_TRAINING = ("num_updates", "eval_every", "eval_episodes", "eval_seed", "eval_policy", "eval_candidates", "eval_replan",
                 "save_dataset", "run_dir",
                 "results_dir", "tag", "time_limit", "eval_reserve", "devices", "progress")
# settings that change neither the trained state nor its evaluation: a finished run called again
# under any of them is skipped (`finished_run`)
_NOT_RESULTS = ("time_limit", "eval_reserve", "devices", "progress")


def parse_args(argv: list[str]) -> OfflineConfig:
    p = argparse.ArgumentParser(prog="python -m opal_jax offline", description=__doc__.split("\n\n")[0])
    add_dataclass_flags(p, OfflineConfig, switches=("progress",))
    return OfflineConfig(**vars(p.parse_args(argv)))


def resolve(cfg: OfflineConfig) -> OfflineConfig:
    """Fill every None field from the preset; validate."""
    if cfg.method not in METHODS:
        raise ConfigError(f"--method {cfg.method!r}: choose one of {METHODS}")
    pre = preset(cfg.env, cfg.method)
    filled = {k: (pre[k] if v is None and k in pre else v) for k, v in dataclasses.asdict(cfg).items()}
    if cfg.method == "cql_opal_c1":
        filled["c"] = 1
    filled["z_mode"] = filled["z_mode"] or "mean"
    filled["z_bound"] = filled["z_bound"] or "tanh"
    for k in ("lagrange", "max_target_backup"):
        filled[k] = bool(filled[k]) if filled[k] is not None else False
    filled = {k: (tuple(v) if isinstance(v, list) else v) for k, v in filled.items()}
    out = OfflineConfig(**filled)
    if not out.seeds:
        raise ConfigError("--seeds is empty")
    if len(set(out.seeds)) != len(out.seeds):
        raise ConfigError(f"--seeds repeat: {out.seeds}")
    if out.z_mode not in ("mean", "sample"):
        raise ConfigError(f"--z-mode must be 'mean' or 'sample', got {out.z_mode!r}")
    if out.eval_policy not in EVAL_POLICIES:
        raise ConfigError(f"--eval-policy must be one of {EVAL_POLICIES}, got {out.eval_policy!r}")
    if out.eval_policy == "prior_q" and out.method not in ("cql_opal", "cql_opal_c1"):
        raise ConfigError(f"--eval-policy prior_q needs primitives and a critic (cql_opal, cql_opal_c1), "
                          f"not --method {out.method}")
    if isinstance(out.eval_candidates, bool) or not isinstance(out.eval_candidates, int) or out.eval_candidates < 1:
        raise ConfigError(f"--eval-candidates must be an int >= 1, got {out.eval_candidates!r}")
    if isinstance(out.eval_replan, bool) or not isinstance(out.eval_replan, int) or not 0 <= out.eval_replan <= out.c:
        raise ConfigError(f"--eval-replan must be an int in [0, c = {out.c}] (0: every c steps), got {out.eval_replan!r}")
    if out.eval_replan and not is_hierarchical(out.method):
        raise ConfigError(f"--eval-replan picks latents: --method {out.method} has none")
    if out.z_bound not in ("tanh", "none"):
        raise ConfigError(f"--z-bound must be 'tanh' or 'none', got {out.z_bound!r}")
    # the ant integrator for generated data and evaluation (None = Euler): the flag or the dataset's
    out = dataclasses.replace(out, integrator=resolve_integrator(out.env, out.integrator, out.dataset))
    for k in ("time_limit", "eval_reserve"):
        if getattr(out, k) < 0:
            raise ConfigError(f"--{k.replace('_', '-')} must be >= 0 seconds, got {getattr(out, k)}")
    sweep = parse_sweep(out)  # a bad --sweep fails here, before any work
    # the same bounds for a flag's value and for every value a sweep gives it
    for name, v in ((n, getattr(out, n, None)) for n in _BOUNDED):
        if v is not None:
            _check_bound(name, v, f"--{name.replace('_', '-')}")
    for v in sweep[1] if sweep and sweep[0] in _BOUNDED else ():
        _check_bound(sweep[0], v, f"--sweep {out.sweep!r}")
    if out.flip_terminal is not None:
        if not math.isfinite(out.flip_terminal):
            raise ConfigError(f"--flip-terminal must be finite, got {out.flip_terminal}")
        if out.method == "bc" or not out.reward_scale:
            raise ConfigError(f"--flip-terminal shapes the reward of a critic: --method {out.method} with "
                              f"--reward-scale {out.reward_scale} has none to shape")
    if out.discount is None or not 0.0 < out.discount < 1.0:  # 1 has no bounded return (critic check, tail)
        raise ConfigError(f"--discount must be in (0, 1), got {out.discount}")
    never = min(out.reward_shift or 0.0, 0.0) / (1.0 - out.discount)  # the return of never reaching the goal
    if out.flip_terminal is not None and out.flip_terminal > never:
        warnings.warn(f"--flip-terminal {out.flip_terminal:g} is above the return of never reaching the goal "
                      f"({never:g} under r' = {out.reward_scale:g} r + {out.reward_shift:g}, discount {out.discount:g}): "
                      f"an early flip is worth more to the critic than an upright failure", stacklevel=2)
    for k in ("num_updates", "eval_episodes", "batch_size", "c", "latent_dim"):
        if getattr(out, k) is None or getattr(out, k) < 1:
            raise ConfigError(f"--{k.replace('_', '-')} must be >= 1, got {getattr(out, k)}")
    return out


# flags and swept names with a bound: name -> (low, low included, high, high included); the
# rest (target_gap, the reward's scale and shift, flip_terminal) take any finite value
_POS, _NONNEG, _UNIT = (0.0, False, math.inf, False), (0.0, True, math.inf, False), (0.0, False, 1.0, False)
_BOUNDED = {
    **dict.fromkeys(("actor_lr", "critic_lr", "primitive_lr", "temperature_lr", "alpha_prime_lr", "value_lr", "lr"),
                    _POS),
    "polyak": (0.0, False, 1.0, True),  # 1 copies the critic into its target every update
    "cql_weight": _NONNEG, "alpha_floor": _NONNEG, "actor_bc_weight": _NONNEG, "beta": _NONNEG,
    # log-parametrised or divided by: strictly positive
    "alpha_prime_max": _POS, "init_alpha_prime": _POS, "init_temperature": _POS, "cql_temperature": _POS,
    "max_weight": _POS, "z_scale": _POS,
    "expectile": _UNIT,
}


def _check_bound(name: str, value: float, where: str) -> None:
    lo, lo_in, hi, hi_in = _BOUNDED[name]
    ok = (value >= lo if lo_in else value > lo) and (value <= hi if hi_in else value < hi)  # NaN fails
    if not ok:
        span = f"{'[' if lo_in else '('}{lo:g}, {hi:g}{']' if hi_in else ')'}"
        raise ConfigError(f"{where}: {name} must be in {span}, got {value}")


def is_hierarchical(method: str) -> bool:
    return method.startswith("cql_opal")


def _base_tag(cfg: OfflineConfig) -> str:
    if cfg.tag:
        return cfg.tag
    tag = cfg.method
    if is_hierarchical(cfg.method) and cfg.latent_dim != 8:
        tag += f"_z{cfg.latent_dim}"
    return tag


def result_tag(cfg: OfflineConfig) -> str:
    """The run's name: its run dir <run_dir>/<tag>, and its results file unless it sweeps
    (`result_tags`). --tag, else the method (+ _z<dim> when dim z != 8; + _sweep_<NAME> with
    --sweep and no --tag, so a sweep never resumes the plain run's dir)."""
    sweep = parse_sweep(cfg)
    return _base_tag(cfg) + (f"_sweep_{sweep[0]}" if sweep and not cfg.tag else "")


def result_tags(cfg: OfflineConfig) -> list[str]:
    """The results files' names: [result_tag], or with --sweep one per value, <tag>_<NAME><value>."""
    sweep = parse_sweep(cfg)
    if sweep is None:
        return [result_tag(cfg)]
    name, values = sweep
    return [f"{_base_tag(cfg)}_{name}{v:g}" for v in values]


# CQLHparams / IQLHparams fields that --sweep leaves alone: the critic check, the return bounds,
# the bound of z and the results' reward line read them from the flags
_UNSWEPT = ("discount", "reward_scale", "reward_shift", "action_scale")


def sweepable(method: str) -> tuple[str, ...]:
    """The learner hyperparameters of `method` that --sweep may vary (its Hparams' fields but
    `_UNSWEPT`): each is a pytree leaf of the learner state, so the runs of one vmapped jit can
    hold different values. CQL+OPAL also sweeps `z_scale`, the task policy's bound of z (the leaf
    `action_scale`; the value replaces every seed's bound)."""
    from opal_jax.agents import bc, cql, iql

    cls = {"iql": iql.IQLHparams, "bc": bc.BCHparams}.get(method, cql.CQLHparams)
    names = tuple(f.name for f in dataclasses.fields(cls) if f.name not in _UNSWEPT)
    return names + ("z_scale",) if is_hierarchical(method) else names


def _swept_leaf(name: str) -> str:
    """The learner-state leaf a swept name sets: z_scale is the latent policy's action_scale."""
    return "action_scale" if name == "z_scale" else name


def parse_sweep(cfg: OfflineConfig) -> tuple[str, tuple[float, ...]] | None:
    """--sweep NAME=V1,V2,... -> (NAME, values), or None without --sweep; ConfigError on a name
    the method has no such hyperparameter for, fewer than two values, a repeat or a non-number."""
    if not cfg.sweep:
        return None
    name, sep, vals = cfg.sweep.partition("=")
    name = name.strip().replace("-", "_")
    names = sweepable(cfg.method)
    if not sep or name not in names:
        raise ConfigError(f"--sweep {cfg.sweep!r}: give NAME=V1,V2,... with NAME one of {cfg.method}'s "
                          f"hyperparameters {', '.join(names)}")
    try:
        values = tuple(float(v) for v in vals.split(",") if v.strip())
    except ValueError:
        raise ConfigError(f"--sweep {cfg.sweep!r}: the values must be numbers, comma-separated") from None
    if len(values) < 2 or len(set(values)) != len(values) or not all(math.isfinite(v) for v in values):
        raise ConfigError(f"--sweep {cfg.sweep!r}: give at least two distinct finite values (one value: "
                          f"its own flag)")
    return name, values


EVAL_POLICIES = ("mode", "sample", "prior_q")


def eval_metric_suffix(eval_policy: str, replan: int = 0) -> str:
    """'' for the mode (eval/success), '_sampled' for --eval-policy sample (eval/success_sampled),
    '_prior_q' for prior_q, then '_replan<K>' for --eval-replan K: a run evaluated several ways
    keeps its curves apart in its eval CSV."""
    return {"mode": "", "sample": "_sampled"}.get(eval_policy, f"_{eval_policy}") + (f"_replan{replan}" if replan else "")


@functools.lru_cache(maxsize=16)
def prior_q_act(lcfg, prim_config, candidates: int):
    """act(p, obs, key) of --eval-policy prior_q, p = (critic params, the task policy's bound of z,
    prior params): `candidates` latents z ~ rho(z | obs), clipped to [-bound, bound], and the one
    with the highest min-over-twins Q(obs, z). Memoised, so its evaluator compiles once."""
    from opal_jax.agents import cql, opal

    _, critic = cql.networks(lcfg)

    def act(p, obs, key):
        critic_params, bound, prior_params = p
        mu, log_std = opal.prior({"prior": prior_params}, prim_config, obs)
        z = mu + jnp.exp(log_std) * jax.random.normal(key, (candidates,) + mu.shape, mu.dtype)
        z = jnp.clip(z, -bound, bound)
        q = cql._q_min(critic, critic_params, jnp.broadcast_to(obs, (candidates,) + obs.shape), z)
        return z[jnp.argmax(q)]

    return act


RL_STAGE_DIR = "offline"
"""The subdir of a method's run dir that the RL stage's `train` checkpoints into (beside
'pretrain' and 'finetune')."""


def _run_dir(cfg: OfflineConfig) -> str:
    """<--run-dir>/<tag>, the root default runs/offline/<env> (cfg resolved)."""
    from opal_jax.envs.registry import parse_name

    return os.path.join(cfg.run_dir or os.path.join("runs", "offline", parse_name(cfg.env).dataset_name),
                        result_tag(cfg))


def device_name() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')}"


# --------------------------------------------------------------------------- data and primitives

def load_or_generate(cfg: OfflineConfig):
    """-> (Dataset, metadata). Generated data are deterministic given --data-seed."""
    if cfg.dataset:
        from opal_jax.data.loaders import load_dataset

        return load_dataset(cfg.dataset), {"dataset": cfg.dataset}
    from opal_jax.envs.datagen import collect

    t0 = time.time()
    ds, meta = collect(cfg.env, int(cfg.num_transitions), cfg.data_seed, progress=cfg.progress,
                       integrator=cfg.integrator)
    meta["generate_s"] = time.time() - t0
    if cfg.save_dataset:
        from opal_jax.data.writers import write_d4rl

        write_d4rl(ds, cfg.save_dataset, metadata=meta)
    meta = {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in meta.items()}
    return ds, meta


def shared_primitives(cfg: OfflineConfig) -> bool:
    """--primitives names one saved set, shared by every seed (else: one set per seed)."""
    return bool(cfg.primitives) and os.path.exists(os.path.join(cfg.primitives, "config.json"))


def primitive_paths(cfg: OfflineConfig) -> list[str]:
    """The saved primitives --primitives names: one shared set, or one per seed of a pretraining run dir."""
    if shared_primitives(cfg):
        return [cfg.primitives]
    paths = [os.path.join(cfg.primitives, "primitives", f"seed_{s}") for s in cfg.seeds]
    for s, path in zip(cfg.seeds, paths, strict=True):
        if not os.path.exists(path):
            raise ConfigError(f"--primitives {cfg.primitives}: no saved primitives for seed {s} ({path})")
    return paths


def check_primitives(run_dir: str, fingerprints: list[str]) -> None:
    """Record the primitives' fingerprints in run_dir/primitives.json, or refuse a run dir started
    on other primitives (the same --primitives path can hold other weights by now)."""
    from opal_jax.train.loop import check_settings

    check_settings(run_dir, {"primitives": list(fingerprints)}, name="primitives.json",
                   hint=f"use another --tag or --run-dir, or delete {run_dir} to start it again")


def get_primitives(cfg: OfflineConfig, ds, run_dir: str) -> list:
    """One Primitives per seed (or a single shared one when --primitives names one)."""
    from opal_jax.primitives import Primitives

    if cfg.primitives:
        prims = [Primitives.load(path) for path in primitive_paths(cfg)]
        for p in prims:
            if p.config.c != cfg.c or p.config.latent_dim != cfg.latent_dim:
                raise ConfigError(f"--primitives {cfg.primitives} have c={p.config.c}, dim z={p.config.latent_dim}; "
                                  f"this run asks for c={cfg.c}, dim z={cfg.latent_dim}")
        return prims
    from opal_jax.train.pretrain import PretrainConfig, pretrain

    pc = PretrainConfig(num_updates=int(cfg.pretrain_updates), batch_size=int(cfg.pretrain_batch),
                        hidden=int(cfg.pretrain_hidden), gru_layers=int(cfg.pretrain_gru_layers),
                        c=int(cfg.c), latent_dim=int(cfg.latent_dim), log_every=min(cfg.log_every, cfg.pretrain_updates),
                        eval_every=0, checkpoint_every=max(cfg.pretrain_updates // 2, 1), plots=False,
                        progress=cfg.progress, devices=str(cfg.devices))
    out = pretrain(ds, pc, seeds=list(cfg.seeds), run_dir=os.path.join(run_dir, "pretrain"))
    prims = out if isinstance(out, list) else [out]
    check_primitives(run_dir, [p.fingerprint() for p in prims])
    return prims


@struct.dataclass
class StackedHighLevel:
    """D_hi of several seeds' encoders: everything but z is shared (same windows)."""

    observations: jax.Array  # (M, ds)
    z: jax.Array  # (S, M, dz)
    rewards: jax.Array  # (M,)
    next_observations: jax.Array  # (M, ds)
    dones: jax.Array  # (M,)
    discount_sum: jax.Array  # (M,)


@struct.dataclass
class StackedLowLevel:
    observations: jax.Array  # (N, ds)
    actions: jax.Array  # (N, da)
    index: jax.Array  # (M, c)
    mask: jax.Array  # (M, c)
    z: jax.Array  # (S, M, dz)


@struct.dataclass
class RunState:
    """A learner plus which row of stacked per-seed data it trains on."""

    data_index: jax.Array
    learner: Any


def relabel_all(prims: list, ds, cfg: OfflineConfig, key) -> tuple[StackedHighLevel, StackedLowLevel, list[float]]:
    """D_hi / D_lo under every set of primitives, and each set's bound of z (`--z-scale`, or the
    99.9 % quantile of its own |z| rounded up to 0.5). With one set per seed nothing of seed s's
    depends on which seeds run beside it: its sampled z (`z_mode="sample"`) come from
    `fold_in(key, s)` and its bound from its own latents. One shared set (`shared_primitives`)
    uses `fold_in(key, 0)`, however many seeds share it."""
    from opal_jax.data.relabel import relabel

    his, los = [], []
    keys = [0] if shared_primitives(cfg) else list(cfg.seeds)
    for p, k in zip(prims, keys, strict=True):
        d_hi, d_lo = relabel(p, ds, cfg.c, cfg.discount, cfg.z_mode, jax.random.fold_in(key, int(k)))
        his.append(d_hi)
        los.append(d_lo)
    z = np.stack([h.actions for h in his])
    if cfg.z_scale is not None:
        z_scales = [float(cfg.z_scale)] * len(his)
    else:
        z_scales = [max(0.5, math.ceil(2 * float(np.quantile(np.abs(zi), 0.999))) / 2) for zi in z]
    h = his[0]
    hi = StackedHighLevel(jnp.asarray(h.observations), jnp.asarray(z), jnp.asarray(h.rewards),
                          jnp.asarray(h.next_observations), jnp.asarray(h.dones), jnp.asarray(h.discount_sum))
    lo0 = los[0]
    lo = StackedLowLevel(jnp.asarray(lo0.observations), jnp.asarray(lo0.actions), jnp.asarray(lo0.index),
                         jnp.asarray(lo0.mask), jnp.asarray(z))
    return hi, lo, z_scales


def data_rows(n: int, S: int) -> jnp.ndarray:
    """(n,) int32: the stacked-data row (set of primitives / relabelled D_hi) run i reads.
    S == n: one set per seed; S == 1: every seed shares row 0."""
    return jnp.arange(n, dtype=jnp.int32) % S


def _stack(trees):
    return jax.tree.map(lambda *x: jnp.stack(x), *trees)


def _per_seed(trees: list, n: int):
    """One set's (or each of n sets') parameter trees stacked to n copies, one per seed: a shared
    set of primitives is repeated, per-seed sets are stacked as they are."""
    stacked = _stack(trees)
    return stacked if len(trees) == n else jax.tree.map(lambda x: jnp.repeat(x, n, 0), stacked)


def _per_value(tree, values: int):
    """Per-seed stacked trees tiled over a --sweep's values (value-major runs)."""
    return jax.tree.map(lambda x: jnp.tile(x, (values,) + (1,) * (x.ndim - 1)), tree)


@functools.lru_cache(maxsize=8)
def _finetune_step(pcfg, batch_size: int):
    """The fine-tuning step (latent BC of the decoder on D_lo), memoised on (primitive config,
    batch) so a repeated call in one process reuses its compilation."""
    from opal_jax.agents import bc, opal

    log_prob = lambda dec, o, z, a: opal.action_log_prob({"decoder": dec}, pcfg, o, z, a)

    def step_fn(state: RunState, data: StackedLowLevel, key):
        pick = jax.random.randint(key, (batch_size,), 0, data.index.shape[0])
        idx = data.index[pick]
        batch = shard_batch((data.observations[idx], data.actions[idx], data.mask[pick],
                             data.z[state.data_index, pick]))
        learner, metrics = bc.latent_update(state.learner, batch, log_prob)
        return state.replace(learner=learner), metrics

    return step_fn


def finetune_decoders(prims: list, lo: StackedLowLevel, cfg: OfflineConfig, run_dir: str, seeds):
    """Latent BC of every seed's primitive policy on its D_lo, all seeds in one vmapped jit."""
    from opal_jax.agents import bc
    from opal_jax.train.loop import TrainConfig, train

    pcfg = prims[0].config
    n, S = len(seeds), len(prims)
    # one shared set of primitives: every seed starts from (and may tune) a copy
    decoders = _per_seed([p.params["decoder"] for p in prims], n)
    if not cfg.finetune_updates:
        return decoders
    step_fn = _finetune_step(pcfg, int(cfg.finetune_batch))
    learners = jax.vmap(lambda d: bc.init_latent(d, cfg.primitive_lr))(decoders)
    state = RunState(data_index=data_rows(n, S), learner=learners)
    tc = TrainConfig(num_steps=int(cfg.finetune_updates), log_every=min(cfg.log_every, cfg.finetune_updates),
                     checkpoint_every=0, progress=cfg.progress, desc="finetune primitives")
    res = train(None, step_fn, lo, tc, seeds, state=state, run_dir=os.path.join(run_dir, "finetune"),
                mesh=_mesh(cfg, n))
    return res.state.learner.params


# --------------------------------------------------------------------------- learners

def build_learner(cfg: OfflineConfig, obs_dim: int, action_dim: int, *, latent: bool,
                  z_scales: Sequence[float] = (1.0,)):
    """-> (init_fn(key, data_index), update_fn(state, batch, key), policy_params(state),
    act(policy_params, obs)), and the learner's static config and hyperparameters, for the chosen
    method. CQL+OPAL's task policy is bounded by `z_scales[data_index]`: each set of primitives
    has its own latent box. The same setting gets the same function objects back (`_learner_fns`)."""
    from opal_jax.agents import bc, cql, iql

    if cfg.method in ("cql", "cql_opal", "cql_opal_c1"):
        squash = (not latent) or cfg.z_bound == "tanh"
        lcfg = cql.CQLConfig(obs_dim=obs_dim, action_dim=action_dim, actor_hidden=tuple(cfg.actor_hidden),
                             critic_hidden=tuple(cfg.critic_hidden), squash=squash, batch_size=int(cfg.batch_size),
                             lagrange=bool(cfg.lagrange), max_target_backup=bool(cfg.max_target_backup),
                             bc_steps=int(cfg.bc_steps or 0))
        hp = cql.CQLHparams(actor_lr=cfg.actor_lr, critic_lr=cfg.critic_lr,
                            discount=cfg.discount ** (cfg.c if latent else 1), cql_weight=cfg.cql_weight,
                            target_gap=cfg.target_gap, reward_scale=cfg.reward_scale, reward_shift=cfg.reward_shift,
                            actor_bc_weight=cfg.actor_bc_weight)
        kind = "cql"
    elif cfg.method == "iql":
        lcfg = iql.IQLConfig(obs_dim=obs_dim, action_dim=action_dim, actor_hidden=tuple(cfg.actor_hidden),
                             critic_hidden=tuple(cfg.critic_hidden), batch_size=int(cfg.batch_size),
                             actor_decay_steps=int(cfg.num_updates))
        hp = iql.IQLHparams(actor_lr=cfg.actor_lr, critic_lr=cfg.critic_lr, value_lr=cfg.critic_lr,
                            discount=cfg.discount, expectile=cfg.expectile, beta=cfg.beta,
                            reward_scale=cfg.reward_scale, reward_shift=cfg.reward_shift)
        kind = "iql"
    elif cfg.method == "bc":
        lcfg = bc.BCConfig(obs_dim=obs_dim, action_dim=action_dim, hidden=tuple(cfg.actor_hidden),
                           batch_size=int(cfg.batch_size))
        hp = bc.BCHparams(lr=cfg.actor_lr)
        kind = "bc"
    else:
        raise ConfigError(f"unknown method {cfg.method!r}")
    scales = tuple(float(x) for x in z_scales) if latent else (1.0,)
    return (*_learner_fns(kind, lcfg, hp, scales), lcfg, hp)


@functools.lru_cache(maxsize=16)
def _learner_fns(kind: str, lcfg, hp, z_scales: tuple[float, ...]):
    """The four learner functions of `build_learner` (`act(params, obs, key=None)` acts with the
    policy's mode, or samples under a key), memoised on the setting: a resume or a
    repeated `run` in one process gets the same objects back, so train/loop's memoised jits
    (keyed on the step and init functions built from these) reuse their compilations."""
    from opal_jax.agents import bc, cql, iql

    # init(key, i, swept=None): data row i (CQL+OPAL's bound of z), `swept` = {name: value} of --sweep
    # (a swept z_scale, as action_scale, replaces the data row's bound)
    if kind == "cql":
        actor, _ = cql.networks(lcfg)
        scales = jnp.asarray(z_scales, jnp.float32)
        return (lambda key, i, swept=None: cql.init(key, lcfg, hp.replace(**{"action_scale": scales[i], **(swept or {})})),
                lambda s, b, k: cql.update(s, b, k, lcfg),
                lambda s: (s.actor_params, s.hparams.action_scale),
                lambda p, o, k=None: _mode_or_sample(cql.policy(actor, p[0], o, p[1]), k))
    if kind == "iql":
        actor, _, _ = iql.networks(lcfg)
        return (lambda key, i, swept=None: iql.init(key, lcfg, hp.replace(**(swept or {}))),
                lambda s, b, k: iql.update(s, b, lcfg),
                lambda s: s.actor_params, lambda p, o, k=None: jnp.clip(_mode_or_sample(actor.apply(p, o), k), -1.0, 1.0))
    net = bc.policy_net(lcfg)
    return (lambda key, i, swept=None: bc.init(key, lcfg, hp.replace(**(swept or {}))),
            lambda s, b, k: bc.update(s, b, lcfg),
            lambda s: s.params, lambda p, o, k=None: _mode_or_sample(net.apply(p, o), k))


def _mode_or_sample(dist, key):
    """The policy's action: its mode when `key` is None (how every policy is evaluated by default),
    else a draw from it (--eval-policy sample)."""
    return dist.mode() if key is None else dist.sample(key)


@functools.lru_cache(maxsize=16)
def run_state_init(init_one):
    """init_fn(key, (data_index, swept)) -> RunState around a learner initialiser (memoised like
    it); `swept` is the run's {name: value} of --sweep ({} without one)."""
    return lambda key, row: RunState(data_index=row[0], learner=init_one(key, row[0], row[1]))


def _mesh(cfg: OfflineConfig, runs: int):
    """The device mesh for --devices (None: one device, the default path)."""
    from opal_jax.train.sharding import mesh_from_flags, parse_devices

    return mesh_from_flags(parse_devices(cfg.devices), runs=runs)


@functools.lru_cache(maxsize=16)
def stacked_step_fn(update_fn, batch_size: int):
    """step_fn over per-seed stacked D_hi: sample rows, take this run's z, update."""
    from opal_jax.data.relabel import Transitions

    def step_fn(state: RunState, data: StackedHighLevel, key):
        k_batch, k_update = jax.random.split(key)
        idx = jax.random.randint(k_batch, (batch_size,), 0, data.observations.shape[0])
        batch = Transitions(observations=data.observations[idx], actions=data.z[state.data_index, idx],
                            rewards=data.rewards[idx], next_observations=data.next_observations[idx],
                            dones=data.dones[idx], discount_sum=data.discount_sum[idx])
        learner, metrics = update_fn(state.learner, shard_batch(batch), k_update)
        return state.replace(learner=learner), metrics

    return step_fn


@functools.lru_cache(maxsize=16)
def flat_step_fn(update_fn, batch_size: int):
    from opal_jax.data.relabel import sample_transitions

    def step_fn(state: RunState, data, key):
        k_batch, k_update = jax.random.split(key)
        learner, metrics = update_fn(state.learner, shard_batch(sample_transitions(data, k_batch, batch_size)),
                                     k_update)
        return state.replace(learner=learner), metrics

    return step_fn


# --------------------------------------------------------------------------- evaluation

def make_evaluator(cfg: OfflineConfig, act, *, prim_config=None):
    """-> evaluate(params_stacked, key) -> dict of (S, ...) arrays; one jit over all seeds.
    params_stacked = actor params (flat) or HierarchicalParams(task, primitive) (cql_opal)."""
    from opal_jax.envs.registry import parse_name

    return _evaluator(parse_name(cfg.env).env_name, int(cfg.eval_episodes), act, prim_config, cfg.integrator,
                      cfg.eval_policy != "mode", int(cfg.eval_replan))


@functools.lru_cache(maxsize=16)
def _evaluator(env_name: str, episodes: int, act, prim_config, integrator: str | None = None, keyed: bool = False,
               replan: int = 0):
    """`make_evaluator`, memoised on (env, episodes, act, primitive config): `act` comes from
    `_learner_fns` (or `prior_q_act`), so the same setting gets the same jitted evaluator back.
    `keyed`: `act` gets a key (it samples), else None (the mode). `replan`: z every this many
    steps (0: every c)."""
    from opal_jax.envs import eval as ev
    from opal_jax.envs.registry import make_env

    env = make_env(env_name, integrator=integrator)
    E = episodes
    if prim_config is not None:
        from opal_jax.agents import opal
        from opal_jax.envs.hierarchical import hierarchical_policy

        # the primitive policy acts with its mode: the stochasticity of the task policy is in z
        decode = lambda p, o, z, k: opal.primitive_action({"decoder": p}, prim_config, o, z, None)
        policy = hierarchical_policy(lambda p, o, k: act(p, o, k if keyed else None), decode, replan or prim_config.c)
        run = ev.make_evaluator(env, policy, E, init_carry=policy.init(prim_config.latent_dim), num_trajectories=E)
    else:
        run = ev.make_evaluator(env, lambda p, o, k: act(p, o, k if keyed else None), E, num_trajectories=E)
    return jax.jit(jax.vmap(run, in_axes=(0, None))), env


# --------------------------------------------------------------------------- plots

def success_curves(eval_csv: str, eval_log: dict, n: int, key: str = "eval/success") -> dict:
    """{step: [...], success: [[run 0 over steps], ...]} from every evaluation of the run: the
    trainer's eval CSV (all calls, also those a time limit cut short; its column `key`, which
    `eval_metric_suffix` tells apart by --eval-policy) and this call's `eval_log` ({step:
    evaluator output}), which wins where both have a step."""
    from opal_jax.train.logging import read_csv

    by_step: dict[int, list[float]] = {}
    if os.path.exists(eval_csv):
        for r in read_csv(eval_csv):
            if key in r and 0 <= int(r["run"]) < n:  # read_csv drops blank cells: the other policy's rows
                by_step.setdefault(int(r["step"]), [float("nan")] * n)[int(r["run"])] = float(r[key])
    for step, out in eval_log.items():
        by_step[int(step)] = [float(np.mean(out["success"][i])) for i in range(n)]
    steps = sorted(by_step)
    return {"step": steps, "success": [[by_step[s][i] for s in steps] for i in range(n)]}


def return_bounds(reward_scale: float, reward_shift: float, discount: float,
                  terminal: float | None = None) -> tuple[float, float]:
    """The discounted returns a sparse 0/1 reward shaped to `scale * r + shift` allows, per env step
    `discount`: [min(0, r'_min), max(0, r'_max)] / (1 - discount). A latent window's reward
    (`scale * sum gamma^t r_t + shift * sum gamma^t`) with gamma^c per high-level step spans the
    same range; the 0 covers episodes that end early. `terminal`: the shaped reward of a last step
    that ends an episode (--flip-terminal); a return that ends with it is a weighted mean of
    r'/(1 - discount) and it, so the bounds widen to take it in."""
    lo, hi = sorted((reward_shift, reward_scale + reward_shift))
    lo, hi = min(0.0, lo) / (1.0 - discount), max(0.0, hi) / (1.0 - discount)
    if terminal is not None:
        lo, hi = min(lo, terminal), max(hi, terminal)
    return lo, hi


def reward_shaping(cfg: OfflineConfig) -> str | None:
    """The results file's line on the critic's reward (None for BC, which has no critic)."""
    if cfg.method == "bc":
        return None
    line = f"r' = {cfg.reward_scale} * r + {cfg.reward_shift}"
    if cfg.flip_terminal is not None:
        line += f"; the step into a flip ends the episode with r' = {cfg.flip_terminal:g}"
    return line


def end_at_flips(cfg: OfflineConfig, ds):
    """The offline-RL data under --flip-terminal: each episode ends at the step into its first
    upside-down ant state, a terminal whose reward shapes to the flag's value; else `ds`."""
    if cfg.flip_terminal is None:
        return ds
    from opal_jax.envs.antmaze import cut_flips

    raw = (cfg.flip_terminal - cfg.reward_shift) / cfg.reward_scale  # shaped: scale * raw + shift
    return cut_flips(ds, 0, terminal_reward=raw)


def critic_check(history: list[dict], n: int, bounds: tuple[float, float], tolerance: float = 0.5,
                 behaviour_return: float | None = None) -> dict | None:
    """Each run's last logged Q on the data's actions (`q_data`, or IQL's `q`) against the returns
    the shaped reward allows (`return_bounds`). A value outside them by more than `tolerance` times
    their width marks a critic that diverged or whose conservatism swamps the reward, so that its
    success rate does not measure the method. `behaviour_return` (the mean of `behaviour_returns`
    over the rows the critic trains on) is recorded beside the Q values: a Q well above it claims
    the learned policy beats the data's own continuation by that much. None when the learner logs
    no Q (BC) or no update ran in this call."""
    key = next((k for k in ("q_data", "q") if any(k in r for r in history)), None)
    if key is None:
        return None
    # `train` appends its rows in step order: a run's later row replaces its earlier ones
    last = {int(r["run"]): (int(r["step"]), float(r[key])) for r in history if key in r and 0 <= int(r["run"]) < n}
    if len(last) < n:
        return None
    lo, hi = bounds
    slack = tolerance * (hi - lo)
    q = [last[i][1] for i in range(n)]
    out = {"metric": key, "step": max(s for s, _ in last.values()), "q": q, "return_bounds": [lo, hi],
           "tolerance": tolerance, "outside": [not lo - slack <= v <= hi + slack for v in q]}  # NaN: outside
    if behaviour_return is not None:
        out["behaviour_return"] = float(behaviour_return)
    return out


def plot_curves(path: str, steps, success, title: str, series: dict[str, Any] | None = None) -> str:
    """Success against updates: each seed thin, the mean thick with +- std shaded. `series`
    ({label: success rows}) draws one such group per label instead (a --sweep's values)."""
    from opal_jax.viz.curves import draw_seeds, save, success_axes

    fig, ax = success_axes("updates", title, size=(5, 3.5))
    for g, (label, rows) in enumerate((series if series is not None else {None: success}).items()):
        draw_seeds(ax, steps, rows, color=f"C{g % 10}", label=label or f"mean of {np.shape(rows)[0]} seeds",
                   band_label=None if label else "+- std")
    return save(fig, ax, path)


# --------------------------------------------------------------------------- main

def run(cfg: OfflineConfig, argv: list[str] | None = None, data: tuple | None = None) -> dict:
    """The whole pipeline for one (env, method); returns the results payload (also written), or
    with --sweep {"sweep": NAME, "values": [...], "results": [one payload per value]}.
    `data` = (Dataset, metadata) reuses an already loaded/generated dataset."""
    from opal_jax.data.relabel import flat_transitions, to_device
    from opal_jax.envs.registry import parse_name
    from opal_jax.train.loop import TrainConfig, check_settings, train

    cfg = resolve(cfg)
    spec = parse_name(cfg.env)
    sweep = parse_sweep(cfg)
    run_dir = _run_dir(cfg)
    check_settings(run_dir, {k: v for k, v in dataclasses.asdict(cfg).items() if k not in _NOT_TRAINING},
                   name="offline_settings.json", hint=f"use another --tag or --run-dir, or delete {run_dir} "
                   "to start it again")
    if is_hierarchical(cfg.method) and cfg.primitives:  # before finished_run: other weights are another run
        from opal_jax.primitives import Primitives

        check_primitives(run_dir, [Primitives.file_fingerprint(path) for path in primitive_paths(cfg)])
    finished = finished_run(cfg)
    if finished:
        for path, payload in finished:
            print(f"[offline] {spec.dataset_name} {payload['tag']}: {path} holds this run, finished at "
                  f"{payload['updates_done']} updates; nothing to do (a larger --num-updates trains on, another "
                  f"--eval-episodes or --eval-seed evaluates again)")
        return _returned(sweep, [p for _, p in finished])
    seeds = list(cfg.seeds)
    # --sweep: runs = values x seeds, value-major (run g * len(seeds) + j is value g with seed j)
    V = len(sweep[1]) if sweep else 1
    n = V * len(seeds)
    swept_rows = {_swept_leaf(sweep[0]): jnp.repeat(jnp.asarray(sweep[1], jnp.float32), len(seeds))} if sweep else {}
    t_start = time.time()
    timings = {}

    t0 = time.time()
    ds, data_meta = data if data is not None else load_or_generate(cfg)
    timings["data_s"] = time.time() - t0
    print(f"[offline] data: {len(ds)} transitions, {ds.num_episodes} episodes, "
          f"{int(ds.rewards.sum())} reward steps ({timings['data_s']:.0f} s)")

    latent = is_hierarchical(cfg.method)
    extra: dict[str, Any] = {}
    if latent:
        t0 = time.time()
        prims = get_primitives(cfg, ds, run_dir)  # pretraining sees the episodes whole
        timings["pretrain_s"] = time.time() - t0
        ds = end_at_flips(cfg, ds)
        t0 = time.time()
        hi, lo, z_scales = relabel_all(prims, ds, cfg, jax.random.PRNGKey(cfg.data_seed + 7))
        timings["relabel_s"] = time.time() - t0
        print(f"[offline] D_hi: {hi.observations.shape[0]} windows of c={cfg.c}, z_scale={z_scales}, "
              f"{int(np.sum(np.asarray(hi.dones)))} end at a terminal ({timings['relabel_s']:.0f} s)")
        t0 = time.time()
        # one fine-tuned primitive policy per seed; a sweep's values share their seed's
        decoders = _per_value(finetune_decoders(prims, lo, cfg, run_dir, seeds), V)
        timings["finetune_s"] = time.time() - t0
        del lo
        init_one, update_fn, actor_of, act, lcfg, hp = build_learner(
            cfg, ds.obs_dim, cfg.latent_dim, latent=True, z_scales=z_scales)
        data = hi
        step_fn = stacked_step_fn(update_fn, int(cfg.batch_size))
        S = hi.z.shape[0]
        from opal_jax.envs.hierarchical import HierarchicalParams

        if cfg.eval_policy == "prior_q":  # the critic picks among prior samples; the actor is not used
            priors = _per_value(_per_seed([p.params["prior"] for p in prims], len(seeds)), V)
            act = prior_q_act(lcfg, prims[0].config, int(cfg.eval_candidates))
            eval_params = lambda state: HierarchicalParams(
                task=(state.learner.critic_params, state.learner.hparams.action_scale, priors), primitive=decoders)
        else:
            eval_params = lambda state: HierarchicalParams(task=actor_of(state.learner), primitive=decoders)
        evaluate, env = make_evaluator(cfg, act, prim_config=prims[0].config)
        extra.update(z_scale=[z_scales[int(r)] for r in data_rows(n, len(z_scales))],
                     num_windows=int(hi.observations.shape[0]),
                     high_level_discount=float(cfg.discount ** cfg.c),
                     primitives=cfg.primitives or os.path.join(run_dir, "pretrain"),
                     primitive_config=dataclasses.asdict(prims[0].config))
    else:
        ds = end_at_flips(cfg, ds)
        data = to_device(flat_transitions(ds))
        init_one, update_fn, actor_of, act, lcfg, hp = build_learner(cfg, ds.obs_dim, ds.action_dim, latent=False)
        step_fn = flat_step_fn(update_fn, int(cfg.batch_size))
        S = 1
        evaluate, env = make_evaluator(cfg, act)
        eval_params = lambda state: actor_of(state.learner)
        extra.update(num_transitions_used=int(data.observations.shape[0]))

    init_fn = run_state_init(init_one)
    eval_log: dict[int, dict] = {}
    eval_seconds: list[float] = []
    eval_key = jax.random.PRNGKey(cfg.eval_seed)
    sfx = eval_metric_suffix(cfg.eval_policy, cfg.eval_replan)

    def eval_fn(state, step):
        t = time.time()
        out = jax.device_get(evaluate(eval_params(state), jax.random.fold_in(eval_key, 0)))
        eval_log[int(step)] = out
        eval_seconds.append(time.time() - t)
        return {f"success{sfx}": np.asarray(out["success"], float).mean(-1),
                f"final_distance{sfx}": np.asarray(out["final_distance"]).mean(-1)}

    tc = TrainConfig(num_steps=int(cfg.num_updates), log_every=min(int(cfg.log_every), int(cfg.num_updates)),
                     checkpoint_every=int(cfg.eval_every), eval_every=int(cfg.eval_every),
                     progress=cfg.progress, desc=f"{cfg.method}",
                     time_limit_s=max(cfg.time_limit - (time.time() - t_start), 1.0) if cfg.time_limit else 0.0,
                     eval_reserve_s=float(cfg.eval_reserve))
    t0 = time.time()
    res = train(init_fn, step_fn, data, tc, seeds * V, hparams=(data_rows(n, S), swept_rows),
                run_dir=os.path.join(run_dir, RL_STAGE_DIR), eval_fn=eval_fn, mesh=_mesh(cfg, n))
    timings["offline_rl_s"] = time.time() - t0
    timings["eval_s_each"] = eval_seconds
    timings["updates_per_s_per_seed"] = res.steps_per_second
    if sweep:
        timings["runs_in_one_jit"] = n

    curves = success_curves(os.path.join(run_dir, "offline", f"{cfg.method}_eval.csv"), eval_log, n,
                            key=f"eval/success{sfx}")
    final = eval_log[max(eval_log)]
    wall = time.time() - t_start
    critic = None
    # BC has no critic; a soft backup adds entropy to Q, which the reward does not bound
    if cfg.reward_scale is not None and cfg.reward_shift is not None and not getattr(lcfg, "backup_entropy", False):
        from opal_jax.data.relabel import behaviour_returns, high_level_starts

        mc = behaviour_returns(ds, cfg.discount, cfg.reward_scale, cfg.reward_shift,
                               rows=high_level_starts(ds, cfg.c if latent else 1))
        critic = critic_check(res.history, n, return_bounds(cfg.reward_scale, cfg.reward_shift, cfg.discount,
                                                            cfg.flip_terminal),
                              behaviour_return=float(np.mean(mc)))
        if critic is not None:
            print(f"[offline] Q on the data's actions per {'run' if sweep else 'seed'}: "
                  f"{', '.join(f'{v:.4g}' for v in critic['q'])}; the data's own discounted return under this "
                  f"reward: {critic['behaviour_return']:.4g} ('critic_check' in the results file)", flush=True)

    common = {"res": res, "curves": curves, "final": final, "critic": critic, "wall": wall, "timings": timings,
              "lcfg": lcfg, "hp": hp, "extra": extra, "data_meta": data_meta, "spec": spec, "run_dir": run_dir,
              "argv": argv}
    tags = result_tags(cfg)
    if sweep is None:
        return _write_results(cfg, tags[0], list(range(n)), None, common)
    name, values = sweep
    runs = [list(range(g * len(seeds), (g + 1) * len(seeds))) for g in range(V)]
    payloads = [_write_results(cfg, t, runs[g], (name, values[g], tags), common) for g, t in enumerate(tags)]
    # every value's curve in one picture: <run tag>_sweep.png beside the files
    rows = {f"{name} = {v:g}: {100 * p['final_success_mean']:.1f}%": [curves["success"][i] for i in r]
            for v, r, p in zip(values, runs, payloads, strict=True)}
    png = plot_curves(os.path.join(cfg.results_dir, spec.dataset_name, f"{result_tag(cfg)}_sweep.png"), curves["step"],
                      None, f"{spec.dataset_name} {result_tag(cfg)} ({len(seeds)} seeds a value)", series=rows)
    print(f"[offline] the sweep's curves: {png}")
    return _returned(sweep, payloads)


def _returned(sweep, payloads: list[dict]) -> dict:
    """`run`'s return: the one payload, or a sweep's {"sweep", "values", "results"}."""
    if sweep is None:
        return payloads[0]
    return {"sweep": sweep[0], "values": list(sweep[1]), "results": payloads}


def _write_results(cfg: OfflineConfig, tag: str, runs: list[int], swept: tuple | None, c: dict) -> dict:
    """Write results/<env>/<tag>.json and its two plots for the runs `runs` of the jit (all of
    them, or one --sweep value's seeds: `swept` = (name, value, every value's tag)); -> payload."""
    seeds, final, spec = list(cfg.seeds), c["final"], c["spec"]
    final_success = [float(np.mean(final["success"][i])) for i in runs]
    # the ant: the fraction of each seed's final episodes that ended with the ant on its back
    flipped = {"final_flipped": [float(np.mean(final["flipped"][i])) for i in runs]} if "flipped" in final else {}
    critic = c["critic"]
    if critic is not None:
        critic = {**critic, "q": [critic["q"][i] for i in runs], "outside": [critic["outside"][i] for i in runs]}
    if critic is not None and any(critic["outside"]):
        bad = ", ".join(f"seed {seeds[i]}: {v:.4g}" for i, v in enumerate(critic["q"]) if critic["outside"][i])
        lo, hi = critic["return_bounds"]
        print(f"[offline] warning: {tag}'s Q on the data's actions ({bad}, step {critic['step']}) is far outside the "
              f"returns its reward allows, [{lo:.4g}, {hi:.4g}]: the critic diverged or its conservatism swamps "
              f"the reward, so these seeds' success rates do not measure the method ('critic_check' in the "
              f"results file)", flush=True)

    results_dir = os.path.join(cfg.results_dir, spec.dataset_name)
    os.makedirs(results_dir, exist_ok=True)
    steps_eval = c["curves"]["step"]
    success = [c["curves"]["success"][i] for i in runs]
    title = f"{spec.dataset_name} {tag}: {100 * np.mean(final_success):.1f} +- {100 * np.std(final_success):.1f}%"
    curve_png = plot_curves(os.path.join(results_dir, f"{tag}_curve.png"), steps_eval, success, title)
    heat_png = plot_visitation(os.path.join(results_dir, f"{tag}_heatmap.png"), spec.maze,
                               np.asarray(final["xy"])[runs], np.asarray(final["steps"])[runs], title)
    steps_to_success = [float(np.mean(final["steps"][i][final["success"][i] > 0])) if np.any(final["success"][i] > 0)
                        else None for i in runs]
    extra = dict(c["extra"])
    hparams = {k: float(v) for k, v in dataclasses.asdict(c["hp"]).items()}
    if "z_scale" in extra:
        extra["z_scale"] = [extra["z_scale"][i] for i in runs]
        hparams["action_scale"] = extra["z_scale"]  # per seed
    if swept is not None:
        name, value, tags = swept
        hparams[_swept_leaf(name)] = float(value)  # the flag of that name does not apply
        if name == "z_scale":
            extra["z_scale"] = [float(value)] * len(runs)
        extra["sweep"] = {"name": name, "value": float(value), "files": tags, "run_dir_tag": result_tag(cfg)}
    res = c["res"]
    payload = {
        "env": spec.dataset_name, "method": cfg.method, "tag": tag, "seeds": seeds,
        "final_success": final_success, **flipped,
        "updates_done": int(res.steps_done), "stopped_by_time_limit": bool(res.steps_done < int(cfg.num_updates)),
        "final_success_mean": float(np.mean(final_success)), "final_success_std": float(np.std(final_success)),
        "mean_steps_to_success": steps_to_success,
        "critic_check": critic,
        "curves": {"step": steps_eval, "success": success},
        "config": dataclasses.asdict(cfg),
        "learner_config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(c["lcfg"]).items()},
        "learner_hparams": hparams,
        "reward_shaping": reward_shaping(cfg),
        "command": "python -m opal_jax offline " + " ".join(shlex.quote(a) for a in (c["argv"] or [])),
        "wall_clock_s": c["wall"], "timings": c["timings"], "device": device_name(),
        "data": c["data_meta"], "integrator": integrator_label(cfg.env, cfg.integrator),
        "eval_episodes": int(cfg.eval_episodes), "eval_policy": cfg.eval_policy, "eval_replan": int(cfg.eval_replan),
        "plots": [curve_png, heat_png],
        "run_dir": c["run_dir"], "date": utc_now(),
        **extra,
    }
    path = os.path.join(results_dir, f"{tag}.json")
    # a resumed run keeps the record of the calls before it (same run dir): total wall-clock
    prev_calls = previous_calls(path, c["run_dir"], res.resumed_from)
    payload["calls"] = prev_calls + [{"call": len(prev_calls) + 1, "resumed_from": int(res.resumed_from),
                                      "updates_reached": int(res.steps_done), "wall_clock_s": c["wall"],
                                      "time_limit_s": float(cfg.time_limit), "device": device_name(),
                                      "date": payload["date"]}]
    payload["wall_clock_s_total"] = float(sum(call["wall_clock_s"] for call in payload["calls"]))
    write_json(path, payload)
    print(f"[offline] {spec.dataset_name} {tag}: success {100 * np.mean(final_success):.1f} +- "
          f"{100 * np.std(final_success):.1f}% over seeds {seeds} ({c['wall']:.0f} s on {device_name()}) -> {path}")
    return payload


def stored_result(path: str, config: dict, ignore: Sequence[str] = (), done: Callable[[dict], bool] | None = None
                  ) -> dict | None:
    """The results payload at `path` if its `config` equals `config` (the keys in `ignore` aside,
    compared as JSON holds them) and `done(payload)` holds, else None (no file, a damaged one,
    other settings, or a run that has not finished)."""
    try:
        with open(path) as f:
            payload = json.load(f)
    except (OSError, ValueError):
        return None
    stored = payload.get("config", {})
    want = json_ready(config)
    if not all(stored.get(k) == v for k, v in want.items() if k not in ignore):
        return None
    return payload if done is None or done(payload) else None


def finished_run(cfg: OfflineConfig) -> list[tuple[str, dict]] | None:
    """[(path, payload)] of `cfg`'s results file (one per value with --sweep) if each records this
    very run (same run dir, every setting but those in `_NOT_RESULTS`) trained to --num-updates,
    and the run dir still holds its checkpoint; else None. Such a call has nothing to train or
    evaluate: `run` returns the stored payload. A larger --num-updates trains on; another --eval-episodes or --eval-seed
    evaluates the final policy again. A results file with no run behind it (a fresh clone's
    tracked results, a deleted run dir) is not a finished run: the call trains from scratch."""
    from opal_jax.envs.registry import parse_name
    from opal_jax.train.loop import saved_steps

    cfg = resolve(cfg)
    spec = parse_name(cfg.env)
    run_dir = _run_dir(cfg)
    if not saved_steps(os.path.join(run_dir, RL_STAGE_DIR)):
        return None
    out = []
    for tag in result_tags(cfg):
        path = os.path.join(cfg.results_dir, spec.dataset_name, f"{tag}.json")
        payload = stored_result(path, dataclasses.asdict(cfg), _NOT_RESULTS,
                                done=lambda r: r.get("run_dir") == run_dir and int(r.get("updates_done", -1)) >= cfg.num_updates)
        if payload is None:
            return None
        out.append((path, payload))
    return out


def previous_calls(path: str, run_dir: str, resumed_from: int) -> list[dict]:
    """The `calls` record of the results file at `path` if this call resumed (`resumed_from` > 0)
    the run dir that wrote it, else [] (a fresh run starts the record again)."""
    if resumed_from == 0 or not os.path.exists(path):
        return []
    with open(path) as f:
        old = json.load(f)
    return list(old.get("calls", [])) if old.get("run_dir") == run_dir else []


def main(argv: list[str] | None = None) -> int:
    """`python -m opal_jax offline`; bad input raises an OpalError, which `opal_jax.cli.main`
    turns into one line on stderr and exit code 2."""
    argv = list(sys.argv[1:] if argv is None else argv)
    cfg = parse_args(argv)
    methods = [m for m in cfg.method.split(",") if m]
    if len(methods) > 1:  # one dataset (generated once) for several methods, one after another
        if cfg.tag:
            raise ConfigError("--tag names one results file; drop it when --method lists several")
        for m in methods:
            resolve(dataclasses.replace(cfg, method=m))  # fail on a bad name before any work
        first = resolve(dataclasses.replace(cfg, method=methods[0]))
        data = None  # not loaded when every method has finished (each run says so)
        if not all(finished_run(dataclasses.replace(cfg, method=m)) for m in methods):
            t0 = time.time()
            data = load_or_generate(first)
            print(f"[offline] data ready in {time.time() - t0:.0f} s; methods: {', '.join(methods)}")
        for m in methods:
            run(dataclasses.replace(cfg, method=m), argv, data=data)
    else:
        run(cfg, argv)
    return 0


if __name__ == "__main__":  # the same error handling as `python -m opal_jax offline`
    from opal_jax.cli import main as cli

    sys.exit(cli(["offline", *sys.argv[1:]]))
