"""Online RL on primitives (paper Sec. 5.3, appendix A.2): SAC+OPAL against flat SAC and SAC+BC.

    python -m opal_jax online --env antmaze-medium --reward sparse --seeds 0,1,2,3

* `sac_opal`: the primitives are frozen; SAC learns the task policy pi_psi(z|s) on
  `LatentActionWrapper(EpisodeWrapper(env))`, where one action z runs the primitive policy for
  c steps (summed discounted reward, discount gamma^k, masked after done), with the reward
  penalised by `kl_weight * KL(pi_psi(.|s) || rho(.|s))`. Exploration before learning starts
  samples z from the prior.
* `sac`: SAC on raw actions from scratch. `sac_bc`: the same, its actor first fit by BC on the
  undirected dataset (the paper's SAC+BC).

All seeds of a method train in one vmapped jit (`train/loop.py`); every env step is taken in
`num_envs` MJX envs at once. Learning curves are against *low-level* env steps (a latent
transition counts its k <= c steps), so methods compare at equal interaction. Evaluation: the
D4RL protocol (`envs/eval.py`, 100 episodes, deterministic policies; the hierarchical policy
picks z every c steps). Writes `results/<env>-diverse/<method>_<reward>.json` and a plot
`results/<env>-diverse/online_<reward>.png` (mean and min/max over seeds). Each method trains
in `runs/online/<env>-diverse/<method>_<reward>` (`--run-dir`): checkpoints (the replay buffer
included) and CSV logs; the same command again resumes there, so a run cut by `--time-limit`
goes on to `--env-steps` over several calls, its curves and `calls` record joined.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import shlex
import shutil
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from experiments.imitation import (
    DataAndPrimitivesConfig,
    cached_env,
    device_name,
    get_primitives,
    load_dataset_for,
    make_seed_evaluator,
    parse_seeds,
    primitives_c,
    result_path,
    write_results,
)
from opal_jax.envs.registry import integrator_label
from opal_jax.errors import ConfigError
from opal_jax.train.logging import utc_now

METHODS = ("sac_opal", "sac", "sac_bc")


@dataclasses.dataclass(frozen=True)
class OnlineExpConfig(DataAndPrimitivesConfig):
    """Online RL: SAC+OPAL vs SAC and SAC+BC (paper Table 3)."""

    env: str = "antmaze-medium"
    """Env name (a dataset name like antmaze-medium-diverse also works)."""
    reward: str = "sparse"
    """'sparse' 1[||g - xy|| <= 0.5] or 'dense' -||g - xy||."""
    seeds: str = "0"
    """Comma-separated seeds, trained together in one vmapped jit."""
    methods: str = "sac_opal,sac,sac_bc"
    """Which of sac_opal, sac, sac_bc to run."""
    env_steps: int = 2_500_000
    """Low-level env steps per seed (paper: 2.5e6 medium, 17.5e6 large)."""
    num_envs: int = 1024
    """Parallel envs per seed."""
    updates_per_env_step: float = 0.2
    """SAC updates per low-level env step, the same for every method of the call: a method makes
    round(this x num_envs x its env steps per transition) updates per loop step, c per latent
    transition for sac_opal. 0.2 is what SAC+OPAL's 83-86.5 % dense on antmaze-medium used
    (2 048 per loop step at 1 024 envs and c = 10; the flat methods then make 205)."""
    updates_per_step: int | None = None
    """SAC updates per loop step (one action in each of num_envs envs), for every method alike;
    given, it replaces --updates-per-env-step."""
    batch_size: int = 256
    """SAC batch."""
    buffer_size: int = 1_000_000
    """Replay capacity (transitions of the env SAC acts in)."""
    learning_starts: int = 10_000
    """Exploration transitions before learning."""
    actor_hidden: tuple[int, ...] = (256, 256, 256)
    """Task policy / actor widths (paper: 3x256)."""
    critic_hidden: tuple[int, ...] = (256, 256)
    """Q widths (rlkit)."""
    lr: float = 3e-4
    """Actor, critic and temperature learning rate (paper: 3e-4)."""
    gamma: float = 0.99
    """Per low-level step discount (a latent transition of k steps discounts by gamma^k)."""
    kl_weight: float = 0.1
    """Weight of KL(pi_psi(.|s) || rho(.|s)) in the latent reward."""
    init_alpha: float = 0.1
    """Initial SAC temperature."""
    reward_scale: float = 1.0
    """Factor on the env reward before the KL penalty (the sparse reward's values are small
    next to `kl_weight * KL`)."""
    bc_steps: int = 20_000
    """BC updates on the dataset for sac_bc's actor."""
    flip_terminal: float | None = None
    """AntMaze: end a training episode at the step into a flip (the ant on its back), a terminal
    with this reward (env units, before --reward-scale) in place of that step's. Evaluation keeps
    D4RL's protocol. Not the paper's setting; None: off. Keep it below the return of never
    reaching the goal (0 sparse, about -(maze diagonal) / (1 - gamma) dense), or a flip is the
    critic's better failure (a warning says so)."""
    evals: int = 10
    """Evaluation points along training (plus the end)."""
    eval_episodes: int = 100
    """Episodes per evaluation and seed (D4RL: 100)."""
    eval_horizon: int | None = None
    """Evaluation episode length; None: the env's."""
    eval_sampled: bool = False
    """Also evaluate the stochastic policy (actions / latents sampled from the actor), on the
    same episodes, reported as `success_sampled` next to the deterministic `success`."""
    log_every: int = 10
    """Loop steps per jitted chunk."""
    time_limit: float = 0.0
    """Wall-clock seconds for each method's training loop (0: none). It stops at a chunk
    boundary in time, evaluates and writes the results with the env steps reached."""
    out: str = "results"
    """Results root."""
    tag: str = ""
    """Suffix of the results name (`<method>_<reward>_<tag>.json`), for runs with other settings."""
    run_dir: str | None = None
    """Root of checkpoints and logs: each method trains in <run_dir>/<method>_<reward>[_<tag>]
    (default runs/online/<env>). The same command again resumes there from the last checkpoint
    (a call stopped by --time-limit saves one); a finished run called again with the same
    settings is skipped, its results file read back."""
    checkpoint_every: int = 0
    """Also checkpoint every this many loop steps (0: only when a call ends). A checkpoint holds
    the replay buffer: 4 seeds of the default 1e6 transitions are ~1 GB on antmaze."""
    resume: bool = True
    """`--no-resume` deletes a method's run dir and trains it from scratch."""
    progress: bool = True
    """Progress bars."""

    def __post_init__(self):
        bad = set(self.methods.split(",")) - set(METHODS)
        if bad:
            raise ConfigError(f"unknown methods {sorted(bad)}; choose from {', '.join(METHODS)}")
        if self.reward not in ("sparse", "dense"):
            raise ConfigError(f"--reward must be 'sparse' or 'dense', got {self.reward!r}")
        if self.checkpoint_every < 0:
            raise ConfigError(f"--checkpoint-every must be >= 0, got {self.checkpoint_every}")
        if not (math.isfinite(self.updates_per_env_step) and self.updates_per_env_step > 0):
            raise ConfigError(f"--updates-per-env-step must be > 0, got {self.updates_per_env_step}")
        for name in ("env_steps", "num_envs", "updates_per_step", "evals", "log_every"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.time_limit < 0:
            raise ConfigError(f"--time-limit must be >= 0 seconds, got {self.time_limit}")
        if not self.reward_scale > 0:
            raise ConfigError(f"--reward-scale must be > 0, got {self.reward_scale}")
        if not (0.0 < self.gamma <= 1.0):
            raise ConfigError(f"--gamma must be in (0, 1], got {self.gamma}")
        if self.tag and not all(ch.isalnum() or ch in "-_." for ch in self.tag):
            raise ConfigError(f"--tag may hold only letters, digits, '-', '_' and '.', got {self.tag!r}")
        if self.flip_terminal is not None:
            self._check_flip_terminal()

    def _check_flip_terminal(self):
        from opal_jax.envs.maps import get_maze
        from opal_jax.envs.registry import parse_name

        spec = parse_name(self.env)
        if spec.robot != "antmaze":
            raise ConfigError(f"--flip-terminal needs an ant that can flip, not {self.env}")
        if not math.isfinite(self.flip_terminal):
            raise ConfigError(f"--flip-terminal must be finite, got {self.flip_terminal}")
        never = never_reached_return(self.reward, get_maze(spec.maze), self.gamma)
        if self.flip_terminal > never:
            warnings.warn(f"--flip-terminal {self.flip_terminal:g} is above the return of never reaching the goal "
                          f"(~{never:g} with the {self.reward} reward, gamma {self.gamma:g}): an early flip is worth "
                          f"more to the critic than an upright failure", stacklevel=3)

    def loop_updates(self, steps_per_transition: int) -> int:
        """SAC updates per loop step of a method whose transitions take `steps_per_transition`
        env steps (c for sac_opal, 1 flat): --updates-per-step if given, else from
        --updates-per-env-step (at least 1)."""
        if self.updates_per_step is not None:
            return int(self.updates_per_step)
        return max(1, round(self.updates_per_env_step * self.num_envs * steps_per_transition))

    def result_name(self, method: str) -> str:
        return f"{method}_{self.reward}" + (f"_{self.tag}" if self.tag else "")


def never_reached_return(reward: str, maze, gamma: float) -> float:
    """The discounted return of an episode that never reaches the goal: 0 under the sparse
    reward; under the dense one (-||g - xy|| per step) at most the maze's diagonal per step, so
    -diagonal / (1 - gamma) bounds it from below (-diagonal * 1000 steps at gamma 1)."""
    if reward == "sparse":
        return 0.0
    diagonal = maze.scaling * math.hypot(*maze.shape)
    return -diagonal / (1.0 - gamma) if gamma < 1.0 else -diagonal * maze.horizon


def build(cfg: OnlineExpConfig, method: str, prim=None):
    """(init_fn, step_fn, data, sac_cfg, iterations) for one method; `iterations` counts loop steps."""
    from opal_jax.agents import sac
    from opal_jax.envs.registry import parse_name

    env_name = parse_name(cfg.env).env_name
    integrator = cfg.physics(cfg.env)
    base = cached_env(env_name, reward_type=cfg.reward, integrator=integrator)
    hp = sac.SACHParams(actor_lr=cfg.lr, critic_lr=cfg.lr, alpha_lr=cfg.lr, init_alpha=cfg.init_alpha,
                        kl_weight=cfg.kl_weight if method == "sac_opal" else 0.0, reward_scale=cfg.reward_scale)
    latent = method == "sac_opal"
    sac_cfg = sac.SACConfig(obs_dim=base.observation_size, action_dim=prim.latent_dim if latent else base.action_size,
                            squash=not latent, actor_hidden=tuple(cfg.actor_hidden),
                            critic_hidden=tuple(cfg.critic_hidden), batch_size=cfg.batch_size)
    steps_per_transition = prim.c if latent else 1
    fns = _online_fns(env_name, cfg.reward, method, sac_cfg, _online_cfg(cfg, steps_per_transition), hp,
                      (prim.c, prim.latent_dim) if latent else None, integrator, cfg.flip_terminal)
    iterations = math.ceil(cfg.env_steps / (cfg.num_envs * steps_per_transition))
    return (*fns, prim if latent else None, sac_cfg, iterations)


def training_env(env_name: str, reward: str, integrator: str | None = None, flip_terminal: float | None = None):
    """The unbatched env SAC trains in: the task's env with its time limit (EpisodeWrapper),
    and with `flip_terminal` a flip ending the episode inside that limit (FlipTerminalWrapper).
    Evaluation uses the bare env (D4RL's protocol)."""
    from opal_jax.envs.core import EpisodeWrapper, FlipTerminalWrapper

    base = cached_env(env_name, reward_type=reward, integrator=integrator)
    inner = base if flip_terminal is None else FlipTerminalWrapper(base, flip_terminal)
    return EpisodeWrapper(inner, base.horizon)


@functools.lru_cache(maxsize=8)
def _online_fns(env_name: str, reward: str, method: str, sac_cfg, online_cfg, hp, latent: tuple[int, int] | None,
                integrator: str | None = None, flip_terminal: float | None = None):
    """sac.make_online_fns for one setting, memoised: the same setting gets the same function
    objects back within a process, so train/loop's memoised jit reuses their compilation (a
    resume, the same experiment called again). `latent` = (c, dim z) for SAC+OPAL; the frozen
    primitives themselves reach the step as train's `data`, not through these closures.
    `flip_terminal`: training episodes end at a flip with that reward (FlipTerminalWrapper)."""
    from opal_jax import primitives as P
    from opal_jax.agents import sac
    from opal_jax.envs.hierarchical import LatentActionWrapper

    episodic = training_env(env_name, reward, integrator, flip_terminal)
    if latent is None:
        return sac.make_online_fns(episodic, sac_cfg, online_cfg, hparams=hp, warmup_with_actor=(method == "sac_bc"))
    c, latent_dim = latent
    env = LatentActionWrapper(episodic, P.decode_mode, c, online_cfg.gamma, latent_size=latent_dim)
    return sac.make_online_fns(
        env, sac_cfg, online_cfg, hparams=hp,
        explore_fn=lambda data, obs, key: P.sample_prior(data, obs, key),
        env_step_fn=lambda data, s, z: env.step(s, z, params=data),
        prior_fn_of=lambda data: (lambda obs: P.prior(data, obs)))


def _online_cfg(cfg: OnlineExpConfig, steps_per_transition: int):
    from opal_jax.agents import sac

    return sac.OnlineConfig(num_envs=cfg.num_envs, buffer_size=cfg.buffer_size, learning_starts=cfg.learning_starts,
                            updates_per_step=cfg.loop_updates(steps_per_transition), gamma=cfg.gamma)


@functools.lru_cache(maxsize=8)
def _bc_warmup_fns(sac_cfg, lr: float, batch_size: int):
    """(init_fn, step_fn) of SAC+BC's BC warm-up, memoised like `_online_fns`: a second call with
    the same setting in one process reuses their compilation."""
    from opal_jax.agents import bc

    actor = sac_cfg.actor()
    return (lambda key: bc.init_net(key, actor, sac_cfg.obs_dim, lr)), bc.make_net_step_fn(actor, batch_size)


def bc_actor_params(cfg: OnlineExpConfig, sac_cfg, seeds, dataset):
    """Per-seed (stacked) actor parameters fit by max-likelihood BC on the dataset's actions."""
    from opal_jax.train.loop import TrainConfig, train

    x, y = jnp.asarray(dataset.observations), jnp.asarray(np.clip(dataset.actions, -0.999, 0.999))
    res = train(*_bc_warmup_fns(sac_cfg, cfg.lr, cfg.batch_size),
                (x, y), TrainConfig(cfg.bc_steps, max(1, min(500, cfg.bc_steps)), progress=cfg.progress,
                                    desc="sac_bc: BC"), seeds)
    return res.state.params


@functools.lru_cache(maxsize=8)
def _flat_policy(sac_cfg, deterministic=True):
    from opal_jax.agents import sac

    return lambda params, obs, key: sac.act(sac_cfg, params, obs, key, deterministic=deterministic)


@functools.lru_cache(maxsize=8)
def _latent_policy(sac_cfg, c, deterministic=True):
    """The hierarchical policy: pi_psi picks z (its mean, or a sample) every c steps, the
    primitive policy's mode acts."""
    from opal_jax import primitives as P
    from opal_jax.agents import sac
    from opal_jax.envs.hierarchical import hierarchical_policy

    task = lambda params, obs, key: sac.act(sac_cfg, params, obs, key, deterministic=deterministic)
    return hierarchical_policy(task, P.decode_mode, c)  # the mode: exploration comes from pi_psi


# settings that do not enter the training state: a run dir resumes under any of them
# (--updates-per-env-step enters through the method's resolved updates_per_step, `method_config`)
_NOT_TRAINING = ("methods", "evals", "eval_episodes", "eval_horizon", "eval_sampled", "time_limit", "out",
                 "run_dir", "checkpoint_every", "resume", "progress", "updates_per_env_step")
# settings that change neither the trained state nor its evaluation: a finished run called again
# under any of them is skipped (`finished_run`)
_NOT_RESULTS = ("methods", "time_limit", "checkpoint_every", "resume", "progress", "updates_per_env_step")


def method_config(cfg: OnlineExpConfig, method: str, c: int | None = None) -> dict:
    """`cfg` as a dict with `updates_per_step` resolved for `method` (sac_opal: primitives of
    length `c`): what its run dir and results file record, so a run is the same run whether its
    updates came from --updates-per-step or --updates-per-env-step."""
    if method == "sac_opal" and c is None:
        raise ConfigError("method_config: sac_opal's updates per loop step depend on the primitives' c")
    return {**dataclasses.asdict(cfg), "updates_per_step": cfg.loop_updates(c if method == "sac_opal" else 1)}


def method_run_dir(cfg: OnlineExpConfig, method: str) -> str:
    from opal_jax.envs.registry import parse_name

    root = cfg.run_dir or os.path.join("runs", "online", parse_name(cfg.env).dataset_name)
    return os.path.join(root, cfg.result_name(method))


def prepare_run_dir(cfg: OnlineExpConfig, method: str, seeds: list[int], prim=None) -> tuple[str, bool]:
    """(the method's run dir, whether it holds a checkpoint to resume from). The dir records the
    training settings it was started with (`online_settings.json`) and, for sac_opal, the
    fingerprint of its primitives (`primitives.json`: the --primitives path can hold other
    weights by now); another command under the same name is refused rather than resumed
    (`--no-resume` deletes the dir first)."""
    from opal_jax.train.loop import check_settings, saved_steps

    run_dir = method_run_dir(cfg, method)
    if not cfg.resume and os.path.isdir(run_dir):
        shutil.rmtree(run_dir)
    settings = {k: v for k, v in method_config(cfg, method, prim.c if prim is not None else None).items()
                if k not in _NOT_TRAINING}
    settings.update(method=method, seeds=list(seeds))
    hint = "use another --tag or --run-dir, or --no-resume to start it again"
    check_settings(run_dir, settings, name="online_settings.json", hint=hint)
    if prim is not None:
        check_settings(run_dir, {"primitives": prim.fingerprint()}, name="primitives.json", hint=hint)
    return run_dir, bool(saved_steps(run_dir))  # run_dir/checkpoints: what train() resumes from


def same_primitives(cfg: OnlineExpConfig, method: str, run_dir: str) -> bool:
    """Whether sac_opal's run dir was trained on the primitives now saved at --primitives (its
    `primitives.json` against their files); True for the flat methods. A run dir without the
    record (an older version's) is not taken as finished: it resumes from its checkpoint,
    records the primitives and evaluates again."""
    from opal_jax.envs.registry import parse_name
    from opal_jax.primitives import Primitives

    if method != "sac_opal":
        return True
    path, record = cfg.primitive_settings(parse_name(cfg.env).dataset_name).path, os.path.join(run_dir, "primitives.json")
    if not (os.path.exists(os.path.join(path, "config.json")) and os.path.exists(record)):
        return False
    with open(record) as f:
        return json.load(f).get("primitives") == Primitives.file_fingerprint(path)


def finished_run(cfg: OnlineExpConfig, method: str) -> dict | None:
    """The stored results of `method` if they record this very run (same run dir, every setting
    but those in `_NOT_RESULTS`) trained for all its iterations, and the run dir still holds its
    checkpoint; else None, and always None with `--no-resume`. Such a method has nothing to train
    or evaluate: `run` reads it back. Results with no run behind them train from scratch."""
    from experiments.offline import stored_result
    from opal_jax.envs.registry import parse_name
    from opal_jax.train.loop import saved_steps

    if not cfg.resume:
        return None
    run_dir = method_run_dir(cfg, method)
    if not saved_steps(run_dir) or not same_primitives(cfg, method, run_dir):
        return None
    env_id = parse_name(cfg.env).dataset_name
    c = primitives_c(cfg.primitive_settings(env_id)) if method == "sac_opal" else None
    return stored_result(result_path(cfg.out, env_id, cfg.result_name(method)), method_config(cfg, method, c), _NOT_RESULTS,
                         done=lambda r: r.get("run_dir") == run_dir and r.get("method") == method
                         and int(r.get("iterations_done", -1)) >= int(r.get("iterations", 0)) > 0)


def logged_rows(run_dir: str, desc: str, history: list[dict]) -> list[dict]:
    """Every training and evaluation row of the run: the trainer's CSVs (all calls, also those a
    time limit or a kill cut short) and this call's `history`, which wins where both have a row."""
    from opal_jax.train.logging import read_csv

    logged = []
    for name in (desc, f"{desc}_eval"):  # MetricsLogger's training and evaluation files
        path = os.path.join(run_dir, f"{name}.csv")
        if os.path.exists(path):
            logged += read_csv(path)
    rows = {}
    for r in logged + list(history):  # later rows replace earlier ones with the same key
        r = {**r, "step": int(r["step"]), "run": int(r["run"])}
        rows[(r["step"], r["run"], "eval/success" in r)] = r
    return sorted(rows.values(), key=lambda r: (r["step"], r["run"]))


def run_method(cfg: OnlineExpConfig, method: str, seeds: list[int], prim=None, dataset_fn=None) -> dict:
    from opal_jax.envs.hierarchical import HierarchicalParams
    from opal_jax.envs.registry import parse_name
    from opal_jax.train.loop import TrainConfig, init_runs, train

    t0 = time.time()
    init_fn, step_fn, data, sac_cfg, iterations = build(cfg, method, prim)
    eval_env = cached_env(parse_name(cfg.env).env_name, reward_type=cfg.reward, integrator=cfg.physics(cfg.env))
    run_dir, resuming = prepare_run_dir(cfg, method, seeds, prim if method == "sac_opal" else None)
    state = None
    if method == "sac_bc" and not resuming:  # a resumed run restores its actor from the checkpoint
        actor = bc_actor_params(cfg, sac_cfg, seeds, dataset_fn())
        state = init_runs(init_fn, seeds)
        from opal_jax.agents.sac import _adam

        state = state.replace(sac=jax.vmap(lambda s, p: s.replace(actor_params=p, actor_opt=_adam(s.hparams.actor_lr).init(p)))(
            state.sac, actor))
        # eager construction can share one buffer between leaves (e.g. the learning rate in
        # hparams and in the optimiser state); the trainer donates the state, so copy each leaf
        state = jax.tree.map(lambda x: jnp.array(x, copy=True), state)

    def evaluator(deterministic):
        # the same episodes (key_offset) for both evaluations: they differ only in the policy
        if method == "sac_opal":
            pol = _latent_policy(sac_cfg, prim.c, deterministic)
            return make_seed_evaluator(eval_env, pol, seeds, cfg.eval_episodes, horizon=cfg.eval_horizon,
                                       init_carry=pol.init(prim.latent_dim), key_offset=2_000_003, details=True,
                                       trajectories=False)
        return make_seed_evaluator(eval_env, _flat_policy(sac_cfg, deterministic), seeds, cfg.eval_episodes,
                                   horizon=cfg.eval_horizon, key_offset=2_000_003, details=True, trajectories=False)

    if method == "sac_opal":
        params_of = lambda actor: HierarchicalParams(actor, jax.tree.map(
            lambda x: jnp.broadcast_to(x, (len(seeds),) + x.shape), prim))
    else:
        params_of = lambda actor: actor
    evaluate = evaluator(True)
    evaluate_sampled = evaluator(False) if cfg.eval_sampled else None

    def eval_fn(st, step):
        params = params_of(st.sac.actor_params)
        out = {"env_steps": np.asarray(jax.device_get(st.env_steps))}
        for suffix, fn in (("", evaluate), ("_sampled", evaluate_sampled)):
            if fn is not None:
                ev = fn(params)
                out["success" + suffix] = np.asarray(ev["success"])
                if "flipped" in ev:  # the ant: the fraction of episodes that ended on its back
                    out["flipped" + suffix] = np.asarray(ev["flipped"])
        return out

    log_every = min(cfg.log_every, iterations)
    eval_every = max(1, iterations // cfg.evals)
    res = train(init_fn, step_fn, data, TrainConfig(num_steps=iterations, log_every=log_every, eval_every=eval_every,
                                                    checkpoint_every=cfg.checkpoint_every,
                                                    progress=cfg.progress, desc=method,
                                                    time_limit_s=float(cfg.time_limit), eval_reserve_s=30.0),
                seeds, eval_fn=eval_fn, state=state, run_dir=run_dir)
    logged = logged_rows(run_dir, method, res.history)
    rows = [r for r in logged if "eval/success" in r]
    steps = sorted({r["step"] for r in rows})

    def per_seed(key):
        return [[next(r[key] for r in rows if r["step"] == s and r["run"] == i) for s in steps]
                for i in range(len(seeds))]

    curve_steps = per_seed("eval/env_steps")
    curve_success = per_seed("eval/success")
    sampled = {}
    if cfg.eval_sampled:
        curve_sampled = per_seed("eval/success_sampled")
        sampled = {"final_success_sampled": [c[-1] for c in curve_sampled],
                   "final_success_sampled_mean": float(np.mean([c[-1] for c in curve_sampled]))}
    flipped = {f"final_flipped{s}": [c[-1] for c in per_seed(f"eval/flipped{s}")]
               for s in ("", "_sampled") if rows and f"eval/flipped{s}" in rows[0]}
    train_rows = [r for r in logged if "critic_loss" in r]
    return {
        "method": method, "reward": cfg.reward, "seeds": seeds,
        "final_success": [c[-1] for c in curve_success],
        # 'step' (the x axis table/plots read) is low-level env steps, mean over seeds; the
        # per-seed counts differ slightly when episodes end inside a latent action
        "curves": {"step": np.mean(np.asarray(curve_steps, float), axis=0).tolist(), "x": "env_steps",
                   "env_steps": curve_steps, "success": curve_success, "loop_step": steps,
                   **({"success_sampled": curve_sampled} if cfg.eval_sampled else {})},
        **sampled, **flipped,
        "eval_episodes": cfg.eval_episodes,
        "train_curves": {k: [[r[k] for r in train_rows if r["run"] == i] for i in range(len(seeds))]
                         for k in ("env_steps", "return", "success", "critic_loss", "alpha", "kl_prior",
                                   "finished", "successes", "success_steps")
                         if train_rows and all(k in r for r in train_rows)},
        "iterations": iterations, "iterations_done": int(res.steps_done), "resumed_from": int(res.resumed_from),
        "run_dir": run_dir,
        "stopped_by_time_limit": bool(res.steps_done < iterations), "updates_per_second": res.steps_per_second,
        "wall_clock_s": time.time() - t0,
    }


def plot_curves(results: dict[str, dict], path: str, title: str) -> None:
    """Success against low-level env steps, one line per method: its mean over seeds with the
    seeds' min-max shaded, and the sampled-z evaluation dashed where it ran."""
    from opal_jax.viz.curves import draw_seeds, save, success_axes

    fig, ax = success_axes("low-level env steps", title, title_size=None)
    for i, (method, r) in enumerate(results.items()):
        color, x = f"C{i % 10}", np.mean(np.asarray(r["curves"]["env_steps"], float), axis=0)
        draw_seeds(ax, x, r["curves"]["success"], color=color, label=method, band="minmax", seeds=False)
        if "success_sampled" in r["curves"]:
            draw_seeds(ax, x, r["curves"]["success_sampled"], color=color, label=f"{method} (sampled)",
                       band="none", seeds=False, ls="--")
    save(fig, ax, path, legend_size=None)


def run(cfg: OnlineExpConfig, argv: list[str] | None = None) -> dict[str, str]:
    from experiments.offline import previous_calls
    from opal_jax.envs.registry import parse_name

    seeds = parse_seeds(cfg.seeds)
    env_id = parse_name(cfg.env).dataset_name
    methods = cfg.methods.split(",")
    cache = {}

    def dataset():
        if "ds" not in cache:
            cache["ds"] = load_dataset_for(cfg.env, cfg.dataset, cfg.num_transitions, cfg.data_seed, cfg.progress,
                                           cfg.physics(cfg.env))
        return cache["ds"]

    written, results = {}, {}
    for method in list(methods):
        r = finished_run(cfg, method)
        if r is not None:
            name = cfg.result_name(method)
            print(f"[online] {name}: {result_path(cfg.out, env_id, name)} holds this run, finished at "
                  f"{r['iterations_done']} iterations; nothing to do (--no-resume trains it again)")
            written[name], results[method] = result_path(cfg.out, env_id, name), r
            methods.remove(method)
    prim = None
    if "sac_opal" in methods:
        prim = get_primitives(cfg.primitive_settings(env_id), dataset, cfg.progress)
    for method in methods:
        r = run_method(cfg, method, seeds, prim, dataset)
        r.update(env=env_id, config=method_config(cfg, method, prim.c if method == "sac_opal" else None),
                 device=device_name(),
                 integrator=integrator_label(cfg.env, cfg.physics(cfg.env)),
                 command="python -m opal_jax online " + " ".join(shlex.quote(a) for a in (argv or [])))
        results[method] = r
        name = cfg.result_name(method)
        r["calls"] = previous_calls(result_path(cfg.out, env_id, name), r["run_dir"], r["resumed_from"]) + [{
            "resumed_from": r["resumed_from"], "iterations_reached": r["iterations_done"],
            "wall_clock_s": r["wall_clock_s"], "time_limit_s": float(cfg.time_limit), "device": r["device"],
            "date": utc_now()}]
        r["wall_clock_s_total"] = float(sum(c["wall_clock_s"] for c in r["calls"]))
        written[name] = write_results(cfg.out, env_id, name, r)
        sampled = f" (sampled policy: {r['final_success_sampled']})" if cfg.eval_sampled else ""
        print(f"[online] {name}: final success per seed {r['final_success']}{sampled} "
              f"after {np.mean([c[-1] for c in r['curves']['env_steps']]):.3g} env steps, {r['wall_clock_s']:.0f}s")
    # the picture compares every method that has a results file for this reward and tag,
    # including those of earlier calls (methods are often run one call each)
    for method in METHODS:
        path = result_path(cfg.out, env_id, cfg.result_name(method))
        if method not in results and os.path.exists(path):
            with open(path) as f:
                results[method] = json.load(f)
    results = {m: results[m] for m in METHODS if m in results}
    plot = os.path.join(cfg.out, env_id, f"{cfg.result_name('online')}.png")  # online_<reward>[_<tag>]
    plot_curves(results, plot, f"{env_id} ({cfg.reward} reward), {len(seeds)} seeds")
    print(f"[online] wrote {sorted(written.values())} and {plot}")
    return written


def main(argv: list[str]) -> int:
    import tyro

    cfg = tyro.cli(OnlineExpConfig, args=argv)
    run(cfg, argv)
    return 0
