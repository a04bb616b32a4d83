"""Few-shot imitation with primitives (paper Sec. 5.2, appendix A.1): BC+OPAL against BC.

    python -m opal_jax imitation --env antmaze-medium-diverse --num-demos 10 --seeds 0,1,2,3

1. Expert demos: the planner + controller (the data-collection expert) drive from the
   evaluation start to the evaluation goal; only successful episodes are kept, cut at success.
2. BC+OPAL (`bc_opal`): every length-c window of every demo (offsets k = 0..T-c) is labelled
   with the encoder, z_k = q_phi(z | tau_k) (mean, or a sample with --label sample); the task
   policy pi_psi(z|s_k) is fit by Gaussian max-likelihood on (s_k, z_k), and the primitive
   policy is fine-tuned on the same windows with latent-conditioned BC, -sum_t log pi(a_t|s_t,z_k).
   Evaluation is hierarchical: z from pi_psi every c steps, actions from pi_theta in between.
3. Baselines: `bc_pretrained`, BC pre-trained on the whole undirected dataset and then on the
   demos (the paper's fair BC); `bc`, BC on the demos only.

Each method trains every seed in one vmapped jit (`train/loop.py`), evaluates 100 episodes per
seed, and writes `results/<env>/il_<method>.json` (see `write_results`).

The primitives come from `--primitives DIR` (a saved `Primitives`); when that directory does not
exist they are pre-trained here on `--dataset` and saved there (helpers shared with
`experiments/online.py`).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import re
import shlex
import shutil
import time
import zipfile
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from opal_jax.agents import bc
from opal_jax.envs.plots import plot_visitation
from opal_jax.envs.registry import default_dataset_path, integrator_label
from opal_jax.errors import ConfigError
from opal_jax.train.logging import json_ready, utc_now, write_json

# --------------------------------------------------------------------------- shared helpers


def parse_seeds(seeds: str) -> list[int]:
    try:
        out = [int(s) for s in str(seeds).split(",") if s.strip() != ""]
    except ValueError:
        raise ConfigError(f"--seeds must be comma-separated integers, got {seeds!r}") from None
    if not out:
        raise ConfigError("--seeds is empty")
    return out


def dataset_env_name(env: str) -> str:
    """'antmaze-medium' or 'antmaze-medium-diverse' -> 'antmaze-medium-diverse' (results dir)."""
    from opal_jax.envs.registry import parse_name

    return parse_name(env).dataset_name


@functools.lru_cache(maxsize=8)
def cached_env(name: str, **kwargs):
    """make_env(name), one object per name: compiled rollouts cached per env are reused."""
    from opal_jax.envs.registry import make_env

    return make_env(name, **kwargs)


def device_name() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')}"


def make_seed_evaluator(env, policy, seeds: list[int], num_episodes: int, *, horizon: int | None = None,
                        init_carry=None, key_offset: int = 1_000_003, details: bool = False,
                        trajectories: bool = True):
    """-> fn(stacked_params) -> success rate per seed: every seed's episodes in one vmapped jit
    (envs/eval.py's evaluator; seed s always sees the same episodes, key_offset + s).
    `details`: fn returns {'success': those rates, 'xy' (seeds, episodes, T+1, 2), 'steps'
    (seeds, episodes)} (the input of `envs.plots.plot_visitation`) and, for the ant, 'flipped':
    the fraction of each seed's episodes that ended with the ant on its back.
    `trajectories=False` keeps only the first episode's xy (for callers that read the rates and
    `flipped` alone: the paths of every episode are not copied to the host)."""
    vrun = _seed_runner(env, policy, num_episodes, horizon, None if init_carry is None else _Frozen(init_carry), details,
                        num_episodes if details and trajectories else 1)
    keys = jnp.stack([jax.random.PRNGKey(key_offset + s) for s in seeds])

    def evaluate(stacked_params):
        out = jax.device_get(vrun(stacked_params, keys))
        success = np.asarray(out["success"] if details else out) > 0
        rates = [float(x) for x in success.mean(axis=1)]
        if not details:
            return rates
        res = {"success": rates, "xy": np.asarray(out["xy"]), "steps": np.asarray(out["steps"])}
        if "flipped" in out:
            res["flipped"] = [float(x) for x in np.asarray(out["flipped"]).mean(axis=1)]
        return res

    return evaluate


class _Frozen:
    """An initial policy carry (a pytree of arrays, or a function of the env state) as a hashable
    key: equal when the structure is and every leaf is, arrays by shape, dtype and values,
    functions by identity."""

    def __init__(self, tree):
        self.tree = tree
        leaves, treedef = jax.tree.flatten(tree)
        self.key = (treedef, tuple(x if callable(x) else _array_key(np.asarray(x)) for x in leaves))

    def __eq__(self, other):
        return isinstance(other, _Frozen) and self.key == other.key

    def __hash__(self):
        return hash(self.key)


def _array_key(x: np.ndarray) -> tuple:
    return x.shape, str(x.dtype), x.tobytes()


@functools.lru_cache(maxsize=16)
def _seed_runner(env, policy, num_episodes, horizon, carry, details, num_trajectories):
    """jit(vmap over seeds) of one seed's evaluation, memoised: the same env and policy objects
    with the same settings get the same jitted function back within a process, so its
    compilation is reused (see train/loop.make_chunk_fn for why a new jit would compile again)."""
    from opal_jax.envs import eval as E

    run = E.make_evaluator(env, policy, num_episodes, horizon=horizon,
                           init_carry=None if carry is None else carry.tree,
                           num_trajectories=num_trajectories)

    def one(params, key):
        out = run(params, key)
        return out if details else out["success"]

    return jax.jit(jax.vmap(one))


def result_tag(method: str, suffix: str = "") -> str:
    """Results file name of an imitation method: 'il_' keeps them apart from offline RL's
    files in the same results/<env>/ folder (imitation's `bc` is not offline RL's `bc`);
    `suffix` (--tag-suffix) keeps runs of one method with other settings apart."""
    return f"il_{method}{suffix}"


def result_path(out_dir: str, env: str, tag: str) -> str:
    """<out_dir>/<env>/<tag>.json: where write_results puts a results file."""
    return os.path.join(out_dir, env, f"{tag}.json")


def write_results(out_dir: str, env: str, method: str, payload: dict, date: str | None = None) -> str:
    """results/<env>/<method>.json, the layout experiments/offline.py writes and
    experiments/table.py reads: env, tag (= the file name), method, seeds, `final_success` (one
    success rate per seed, in [0, 1]) with its mean/std, `curves` ({'step': x values,
    'success': per-seed lists}), eval_episodes, config, command, wall_clock_s and device; the
    rest is experiment-specific. `date` (default: now, UTC) is the file's `date` field."""
    path = result_path(out_dir, env, method)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    success = np.asarray(payload["final_success"], float)
    payload = {"env": env, "tag": method, **payload, "final_success_mean": float(success.mean()),
               "final_success_std": float(success.std()),
               "date": date or utc_now()}
    write_json(path, payload)
    return path


def load_dataset_for(env: str, path: str | None, num_transitions: int = 0, seed: int = 0,
                     progress: bool = True, integrator: str | None = None):
    """The undirected dataset: `path` (default `registry.default_dataset_path`: data/<env>-diverse.hdf5,
    or data/<env>-diverse-RK4.hdf5 under RK4) if it exists, else, with
    `num_transitions > 0`, collected here by `envs/datagen.py` with the ant's `integrator` (and
    written to `path` if given)."""
    from opal_jax.data import load_dataset

    default = default_dataset_path(env, integrator)
    if os.path.exists(path or default):
        return load_dataset(path or default)
    if num_transitions > 0:
        from opal_jax.envs.datagen import collect

        print(f"[data] collecting {num_transitions} transitions of {dataset_env_name(env)} (seed {seed})")
        ds, meta = collect(dataset_env_name(env), int(num_transitions), seed, progress=progress,
                           integrator=integrator)
        if path:
            from opal_jax.data import write_d4rl

            write_d4rl(ds, path, metadata=meta)
        return ds
    raise ConfigError(f"dataset {path or default} not found: pass --num-transitions N to collect it here, "
                      f"or generate it first (`python -m opal_jax data generate --env {dataset_env_name(env)}`)")


@dataclasses.dataclass(frozen=True)
class PrimitiveSettings:
    """How to get primitives: load `path`, or pre-train (and save there) when it is missing."""

    path: str
    c: int = 10
    latent_dim: int = 8
    hidden: int = 200
    gru_layers: int = 4
    steps: int = 20_000
    batch_size: int = 50
    seed: int = 0


def saved_primitives_at(path: str) -> bool:
    """Whether `path` holds a saved set of primitives (its config.json). False for a missing or
    empty directory: the caller pre-trains into it. Any other directory or file is refused: it
    is not a set, and pre-training would write one into it (typically `.../primitives`, the
    pretraining run's folder of per-seed sets, given for one set, `.../primitives/seed_0`)."""
    if os.path.exists(os.path.join(path, "config.json")):
        return True
    if not os.path.exists(path) or (os.path.isdir(path) and not os.listdir(path)):
        return False
    if not os.path.isdir(path):
        raise ConfigError(f"--primitives {path} is a file, not a saved set of primitives (a directory "
                          "with config.json and params.msgpack)")
    listed = lambda names: ", ".join(names[:4]) + (" ..." if len(names) > 4 else "")
    entries = sorted(os.listdir(path))
    sets = [e for e in entries if os.path.exists(os.path.join(path, e, "config.json"))]
    if sets:
        hint = f"; it holds the sets {listed(sets)}: give one of them, e.g. --primitives {os.path.join(path, sets[0])}"
    else:
        hint = f"; it holds {listed(entries)}"
    raise ConfigError(f"--primitives {path} has no saved primitives (no config.json){hint}. A missing or "
                      "empty directory is pre-trained into; this one is left alone")


def primitives_c(settings: PrimitiveSettings) -> int:
    """The c of the primitives `get_primitives(settings)` returns, without loading or training
    them: the saved set's, else the c pretraining would use."""
    from opal_jax.primitives import Primitives

    if saved_primitives_at(settings.path):
        return int(Primitives.load_config(settings.path).c)
    return int(settings.c)


def get_primitives(settings: PrimitiveSettings, dataset_fn, progress: bool = True):
    """Load `settings.path`, or pre-train OPAL on `dataset_fn()` (one seed) and save it there
    (when the path is missing or an empty directory; `saved_primitives_at` refuses any other)."""
    from opal_jax.primitives import Primitives

    if saved_primitives_at(settings.path):
        prim = Primitives.load(settings.path)
        print(f"[primitives] loaded {settings.path} (c={prim.c}, dim z={prim.latent_dim})")
        return prim
    from opal_jax.train.pretrain import PretrainConfig, pretrain

    ds = dataset_fn()
    print(f"[primitives] pre-training OPAL on {ds} for {settings.steps} updates")
    pc = PretrainConfig(num_updates=settings.steps, batch_size=settings.batch_size, hidden=settings.hidden,
                        gru_layers=settings.gru_layers, c=settings.c, latent_dim=settings.latent_dim,
                        log_every=max(1, min(500, settings.steps)), eval_every=0,
                        checkpoint_every=max(settings.steps, 1), plots=False, progress=progress)
    prim = pretrain(ds, pc, seeds=[settings.seed])
    prim = prim[0] if isinstance(prim, list) else prim
    prim.save(settings.path)
    print(f"[primitives] saved {settings.path}")
    return prim


# ------------------------------------------------------------------------ Gaussian BC


def gaussian_policy(out_dim: int, hidden: tuple[int, ...]):
    """pi(y | s): MLP with a diagonal Gaussian head (task policy over z, or a BC actor whose mode is
    clipped to the action box at evaluation)."""
    from opal_jax.nets.actors import GaussianActor

    return GaussianActor(out_dim, hidden=tuple(hidden), squash=False)


def _adam(lr):
    return optax.inject_hyperparams(optax.adam)(learning_rate=lr)


def make_bc(in_dim: int, out_dim: int, hidden: tuple[int, ...], lr: float, batch_size: int, x_noise=None):
    """Gaussian max-likelihood regression s -> y (`agents.bc.net_update`) on
    data = {'x': (N, in_dim), 'y': (N, out_dim)}, with Gaussian input noise of std `x_noise`
    (per input dim; None: none). -> (net, init_fn, step_fn)."""
    net = gaussian_policy(out_dim, hidden)
    return net, lambda key: bc.init_net(key, net, in_dim, lr), xy_step(bc.make_net_step_fn(net, batch_size, x_noise))


def xy_step(net_step):
    """A `bc.make_net_step_fn` step on data = {'x', 'y'} (train/loop.train's step_fn)."""
    return functools.partial(_xy_step, net_step)


def _xy_step(net_step, state, data, key):
    return net_step(state, (data["x"], data["y"]), key)


@struct.dataclass
class BCOpalState:
    task: bc.BCState
    decoder: Any
    decoder_opt: Any


def bc_opal_state(prim, task: bc.BCState, decoder_lr: float) -> BCOpalState:
    """BC+OPAL's state around a task-policy state: the pretrained decoder and a fresh Adam for it."""
    dec = prim.params["decoder"]
    return BCOpalState(task, dec, _adam(decoder_lr).init(dec))


TASK_INITS = ("random", "prior")  # --task-init: where BC+OPAL's task policy starts


def make_bc_opal(prim, hidden: tuple[int, ...], lr: float, decoder_lr: float, batch_size: int,
                 finetune_steps: int = 0, x_noise=None, from_prior: bool = False):
    """Task-policy BC on (s_k, z_k) every step and latent-conditioned BC of the decoder on the
    same windows during the first `finetune_steps` steps (0: never). A few hundred windows of
    10 demos are quickly over-fit by the decoder, hence the separate, short budget.
    `from_prior`: the task policy is the primitives' prior network, starting from its weights
    (`hidden` unused). data = {'x', 'y' (z labels), 'win_obs', 'win_act'}."""
    from opal_jax import primitives as P

    if from_prior:
        from opal_jax.agents.opal import prior_net

        net = prior_net(prim.config)
        task_step = xy_step(bc.make_net_step_fn(net, batch_size, x_noise))
        task_init = lambda key: bc.init_params({"params": prim.params["prior"]}, lr)  # noqa: E731
    else:
        net, task_init, task_step = make_bc(prim.config.obs_dim, prim.latent_dim, hidden, lr, batch_size, x_noise)

    def init_fn(key):
        return bc_opal_state(prim, task_init(key), decoder_lr)

    def step_fn(state, data, key):
        k_task, k_dec = jax.random.split(key)
        task, m = task_step(state.task, data, k_task)
        if finetune_steps <= 0:
            return state.replace(task=task), m
        idx = jax.random.randint(k_dec, (batch_size,), 0, data["win_obs"].shape[0])
        obs, act, z = data["win_obs"][idx], data["win_act"][idx], data["y"][idx]
        z_seq = jnp.broadcast_to(z[:, None, :], obs.shape[:2] + z.shape[-1:])

        def loss(dec):
            lp = P.action_log_prob(P.with_decoder_params(prim, dec), obs, z_seq, act)
            return -jnp.mean(jnp.sum(lp, axis=-1))

        nll, g = jax.value_and_grad(loss)(state.decoder)
        upd, opt = _adam(decoder_lr).update(g, state.decoder_opt, state.decoder)
        on = state.task.step < finetune_steps
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(on, a, b), new, old)
        return (BCOpalState(task, keep(optax.apply_updates(state.decoder, upd), state.decoder),
                            keep(opt, state.decoder_opt)), {**m, "decoder_nll": nll})

    return net, init_fn, step_fn


# ------------------------------------------------------------------------------- demos


@functools.lru_cache(maxsize=8)
def _demo_rollout(env, controller, planner, action_noise: float, horizon: int):
    """jit(vmap(episode))(controller_params, keys): cached so repeated collections reuse it."""
    from opal_jax.envs.controllers import planner_policy

    policy = planner_policy(planner, controller)

    def episode(controller_params, key):
        k_reset, k_run = jax.random.split(key)
        s0 = env.reset(k_reset)

        def step(s, k):
            # the raw env does not stop at `done` (done = success now): the episode runs on to the
            # horizon, so a demo may be kept for a few steps past its success (collect_demos' extend)
            k_pol, k_noise = jax.random.split(k)
            a, _ = policy(controller_params, s.obs, s.info["goal"], k_pol)
            a = jnp.clip(a + action_noise * jax.random.normal(k_noise, a.shape), -1.0, 1.0)
            nxt = env.step(s, a)
            return nxt, (s.obs, a, nxt.reward, nxt.done, nxt.metrics["success"])

        _, traj = jax.lax.scan(step, s0, jax.random.split(k_run, horizon))
        return traj

    return jax.jit(jax.vmap(episode, in_axes=(None, 0)))


def collect_demos(env, controller, controller_params, planner, num_demos: int, key: jax.Array, *,
                  action_noise: float = 0.0, batch: int | None = None, max_rounds: int = 20,
                  horizon: int | None = None, extend: int = 0) -> tuple[list[dict], float]:
    """`num_demos` successful episodes of planner + controller on `env` (its evaluation task:
    start at the reset cell, goal near the evaluation cell, done on success), each cut at its
    first success step, or with `extend` > 0 that many steps later (the expert keeps driving to
    the goal; never past the horizon). The last kept step is the episode's one terminal.
    Returns (episodes, success rate of all episodes tried)."""
    if extend < 0:
        raise ConfigError(f"extend must be >= 0, got {extend}")
    horizon = int(horizon or env.horizon)
    batch = int(batch or max(2 * num_demos, 4))
    run = _demo_rollout(env, controller, planner, float(action_noise), horizon)
    demos, tried, succeeded = [], 0, 0
    for r in range(max_rounds):
        obs, act, rew, done, success = jax.device_get(run(controller_params, jax.random.split(jax.random.fold_in(key, r), batch)))
        for i in range(batch):
            tried += 1
            ended = np.flatnonzero(np.asarray(done[i]) > 0)
            if ended.size == 0 or not success[i, ended[0]] > 0:
                continue
            succeeded += 1
            t = min(int(ended[0]) + 1 + extend, horizon)
            if len(demos) < num_demos:
                term = np.zeros(t, bool)
                term[-1] = True
                demos.append({"observations": obs[i, :t], "actions": act[i, :t], "rewards": rew[i, :t],
                              "terminals": term})
        if len(demos) >= num_demos:
            break
    if len(demos) < num_demos:
        raise ConfigError(f"the expert succeeded in only {succeeded} of {tried} episodes "
                          f"({len(demos)} < {num_demos} demos); lower --demo-noise or check the controller")
    return demos, succeeded / max(tried, 1)


def demo_windows(demos_ds, c: int):
    """Every window of every demo (offsets k = 0..T-c of each episode), as numpy arrays."""
    from opal_jax.data import all_windows

    return all_windows(demos_ds, c)


# -------------------------------------------------------------------------------- main


@dataclasses.dataclass(frozen=True)
class DataAndPrimitivesConfig:
    """The flags `imitation` and `online` share: where the undirected data and the primitives
    come from (loaded, or collected / pre-trained here when missing)."""

    dataset: str | None = None
    """Undirected dataset (default data/<env>-diverse.hdf5, -RK4.hdf5 with --integrator RK4): the
    primitives (if pre-trained here) and the dataset baselines (BC pre-training, SAC+BC)."""
    num_transitions: int = 0
    """If the dataset file is missing, collect this many transitions here (envs/datagen.py)."""
    data_seed: int = 0
    """Seed of that collection."""
    primitives: str | None = None
    """Saved Primitives directory (default runs/<env>-diverse/primitives); pre-trained there if missing
    or empty (any other directory without config.json is refused, e.g. a pretraining run's folder of
    per-seed sets)."""
    c: int = 10
    """Primitive length (pre-training only)."""
    latent_dim: int = 8
    """dim z (pre-training only)."""
    opal_hidden: int = 200
    """OPAL width H (pre-training only)."""
    gru_layers: int = 4
    """Encoder GRU layers (pre-training only)."""
    opal_steps: int = 20_000
    """OPAL updates when pre-training here."""
    integrator: str | None = None
    """The ant's MJX integrator, 'Euler' (ours) or 'RK4' (D4RL's), for every rollout here (demos,
    evaluation, online training) and for data collected here. Default: the one the dataset file
    records (`data generate --integrator`), else Euler; naming another is an error."""

    def physics(self, env: str) -> str | None:
        """The integrator this run uses (None = Euler): `registry.resolve_integrator` of --integrator
        and the dataset file (--dataset or its default), if there is one yet."""
        from opal_jax.envs.registry import resolve_integrator

        path = self.dataset or default_dataset_path(env, self.integrator)
        return resolve_integrator(env, self.integrator, path if os.path.exists(path) else None)

    def primitive_settings(self, env_id: str) -> PrimitiveSettings:
        """`--primitives` (default runs/<env_id>/primitives) and the pre-training sizes."""
        return PrimitiveSettings(path=self.primitives or os.path.join("runs", env_id, "primitives"), c=self.c,
                                 latent_dim=self.latent_dim, hidden=self.opal_hidden, gru_layers=self.gru_layers,
                                 steps=self.opal_steps)


@dataclasses.dataclass(frozen=True)
class ImitationConfig(DataAndPrimitivesConfig):
    """Few-shot imitation: BC+OPAL vs BC (paper Table 2)."""

    env: str = "antmaze-medium-diverse"
    """Env / dataset name."""
    num_demos: int = 10
    """Successful expert demonstrations (paper: 10)."""
    seeds: str = "0"
    """Comma-separated seeds, trained together in one vmapped jit."""
    methods: str = "bc_opal,bc_pretrained,bc"
    """Which of bc_opal, bc_pretrained, bc to run."""
    policy_hidden: tuple[int, ...] = (256, 256, 256)
    """Task policy and BC actor widths (paper: 3x256)."""
    bc_steps: int = 5_000
    """Updates on the demos (task-policy BC, decoder fine-tuning, BC baselines)."""
    pretrain_bc_steps: int = 20_000
    """BC updates on the whole dataset for bc_pretrained."""
    batch_size: int = 256
    """Batch for every BC update."""
    lr: float = 3e-4
    """Task policy / BC learning rate."""
    decoder_lr: float = 3e-4
    """Primitive fine-tuning learning rate (paper: 3e-4)."""
    finetune_steps: int = 0
    """Decoder fine-tuning updates on the demo windows (0 = frozen primitives). The paper
    fine-tunes (budget not given); on pointmaze umaze every budget tried (200, 500, 2000 at lr
    3e-4; 2000 at 1e-5) scored below frozen primitives (docs/notes/online.md), hence 0."""
    label: str = "mean"
    """Latent labels: 'mean' of q(z|tau) or a 'sample'."""
    obs_noise: float = 0.0
    """Input-noise augmentation of every BC fit on the demos (task policy, bc, bc_pretrained):
    Gaussian noise of this many per-dimension standard deviations of the demo states is added
    to each sampled state (0 = none)."""
    task_pretrain_steps: int = 0
    """BC+OPAL: BC updates of the task policy pi_psi(z|s) on encoder-labelled windows of the
    undirected dataset before the demos, the high-level counterpart of bc_pretrained (0 = none)."""
    task_pretrain_windows: int = 200_000
    """How many of the dataset's windows (a fixed random subset) are labelled for that (0 = all)."""
    task_init: str = "random"
    """BC+OPAL: where the task policy pi_psi(z|s) starts. 'random': a fresh --policy-hidden MLP
    (the paper). 'prior': the primitives' own prior rho(z|s) (its network and weights, trained on
    the whole undirected dataset), then fitted to the demos; on the ant it predicts the encoder's z
    on held-out demos better than a task policy fitted from scratch
    (experiments/cpu/task_fit.py, docs/notes/opal.md). Not with --task-pretrain-steps."""
    demo_noise: float = 0.1
    """Gaussian action noise of the expert (its demos are stochastic, as the paper's)."""
    demo_extend: int = 0
    """Keep each demo this many steps past its success (the expert goes on driving to the goal;
    0 = cut at success). With a cut at success no window of c steps starts in the last c - 1
    states before the goal, so pi_psi(z|s) never sees them; `--demo-extend c` covers them.
    The same demos go to every method."""
    demo_seed: int = 10_000
    """Seed of the demo collection (the same demos for every method and seed)."""
    eval_episodes: int = 100
    """Evaluation episodes per seed (D4RL: 100)."""
    eval_horizon: int | None = None
    """Evaluation episode length; None: the env's (700 umaze, 1000 medium/large)."""
    prior_radius: float = 0.0
    """BC+OPAL: every latent the task policy picks is pulled onto the prior's trust region
    |(z - mu_rho(s)) / sigma_rho(s)| <= radius (`primitives.project_to_prior`; 0 = off). For
    dim z = 8, 4 is the prior's own 95 % radius."""
    z_clip: float = 0.0
    """BC+OPAL: every latent the task policy picks is clipped to the box [-z_clip, z_clip] per
    dimension (after --prior-radius; 0 = off), as CQL+OPAL's task policy is bounded by --z-scale."""
    replan_every: int = 0
    """BC+OPAL: the task policy picks a new z every this many low-level steps (0: every c, the
    paper's). 1 re-picks it at every step, from the state the ant is in (the decoder
    pi(a|s,z) has no clock, so each step is a window's first). Not the paper's setting."""
    eval_sampled: bool = False
    """Also evaluate the stochastic policy (z, or for the BC baselines the action, sampled from
    the fitted Gaussian) on the same episodes: `final_success_sampled` next to `final_success`
    (the mode), and a `<tag>_sampled_heatmap.png`."""
    out: str = "results"
    """Results root: <out>/<env>/il_<method><tag_suffix>.json."""
    tag_suffix: str = ""
    """Appended to the results' tag and file name (e.g. '_cpu_prim': other primitives)."""
    progress: bool = True
    """Progress bars."""
    resume: bool = True
    """Skip a method whose results file is already there, written with these same settings (its
    `config`, `methods`, `progress`, `resume`, `run_dir` and `checkpoint_every` aside) by a run
    whose record is in `run_dir`: a run cut off after a method picks up at the next one, and one
    cut off inside a method at the method's last checkpoint. `--no-resume` runs every method
    again from scratch, on demos collected again."""
    run_dir: str = "runs/imitation"
    """Each finished method leaves a record here (<run_dir>/<env>/<results tag>.json: the results
    file and its date). A results file without one (a fresh clone's tracked files, runs/ deleted)
    is not a finished run: the method runs again. A method's training phases checkpoint under
    <run_dir>/<env>/<results tag>/ and the demos are kept in <run_dir>/<env>/demos/, so a run cut
    off inside a method resumes at its last checkpoint, on the same demos."""
    checkpoint_every: int = 1_000
    """Updates between checkpoints of each training phase (BC pre-training, task pre-training,
    BC on the demos; 0: at each phase's end only). The phases' chunks are at most this long."""

    def __post_init__(self):
        if not re.fullmatch(r"[A-Za-z0-9_.-]*", self.tag_suffix):
            raise ConfigError(f"--tag-suffix {self.tag_suffix!r}: use letters, digits, '_', '.', '-' only")
        bad = set(self.methods.split(",")) - {"bc_opal", "bc_pretrained", "bc"}
        if bad:
            raise ConfigError(f"unknown methods {sorted(bad)}; choose from bc_opal, bc_pretrained, bc")
        if self.label not in ("mean", "sample"):
            raise ConfigError(f"--label must be 'mean' or 'sample', got {self.label!r}")
        if self.task_init not in TASK_INITS:
            raise ConfigError(f"--task-init must be one of {', '.join(TASK_INITS)}, got {self.task_init!r}")
        if self.task_init == "prior" and self.task_pretrain_steps > 0:
            raise ConfigError("--task-init prior and --task-pretrain-steps both set the task policy's start: give one")
        if self.num_demos < 1:
            raise ConfigError(f"--num-demos must be >= 1, got {self.num_demos}")
        for name in ("obs_noise", "demo_extend", "task_pretrain_steps", "task_pretrain_windows", "prior_radius",
                     "z_clip", "replan_every", "checkpoint_every"):
            if getattr(self, name) < 0:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(self, name)}")


def constrain_z(prim, obs, z, prior_radius: float = 0.0, z_clip: float = 0.0):
    """BC+OPAL's latent after --prior-radius (onto the prior's trust region at obs) and then
    --z-clip (into [-z_clip, z_clip] per dimension); 0 turns either off."""
    from opal_jax import primitives as P

    z = P.project_to_prior(prim, obs, z, prior_radius) if prior_radius > 0 else z
    return jnp.clip(z, -z_clip, z_clip) if z_clip > 0 else z


@functools.lru_cache(maxsize=8)
def _bc_policy(net, sampled: bool = False):
    # cached per network, so every BC method's evaluation reuses one compiled rollout
    def policy(params, obs, key):
        dist = net.apply(params, obs)
        return jnp.clip(dist.sample(key) if sampled else dist.mode(), -1.0, 1.0)

    return policy


def _sampled_note(evals: dict) -> str:
    return f", sampled {evals['final_success_sampled']}" if "final_success_sampled" in evals else ""


_RESUME_IGNORES = ("methods", "progress", "resume", "run_dir", "checkpoint_every")
# what the demos depend on: a stored collection with these settings is the run's demos
# (and the integrator the run resolved, which demos_path adds)
_DEMO_SETTINGS = ("env", "num_demos", "demo_noise", "demo_extend", "demo_seed")


def _record_path(cfg: ImitationConfig, tag: str) -> str:
    return os.path.join(cfg.run_dir, dataset_env_name(cfg.env), f"{tag}.json")


def finished_result(cfg: ImitationConfig, method: str) -> str | None:
    """The results file of `method` if it exists, was written with `cfg`'s settings (those in
    `_RESUME_IGNORES` aside) and `cfg.run_dir` records that very file (its path and date), else
    None. The record is what tells a finished run from a results file that came some other way
    (a fresh clone's tracked files)."""
    from experiments.offline import stored_result

    tag = result_tag(method, cfg.tag_suffix)
    path = result_path(cfg.out, dataset_env_name(cfg.env), tag)
    payload = stored_result(path, dataclasses.asdict(cfg), _RESUME_IGNORES)
    if payload is None:
        return None
    try:
        with open(_record_path(cfg, tag)) as f:
            record = json.load(f)
    except (OSError, ValueError):
        return None
    same = record.get("results") == os.path.abspath(path) and record.get("date") == payload.get("date")
    return path if same else None


def _write_finished(cfg: ImitationConfig, env_id: str, tag: str, payload: dict) -> str:
    """write_results, then the run dir's record of that file (what finished_result asks for)."""
    date = utc_now()
    path = write_results(cfg.out, env_id, tag, payload, date)
    record = _record_path(cfg, tag)
    os.makedirs(os.path.dirname(record), exist_ok=True)
    with open(record, "w") as f:
        json.dump({"results": os.path.abspath(path), "date": date}, f, indent=1)
    return path


def _settings(cfg: ImitationConfig) -> dict:
    return {k: v for k, v in json_ready(dataclasses.asdict(cfg)).items() if k not in _RESUME_IGNORES}


def method_dir(cfg: ImitationConfig, tag: str, demo_lengths: list[int], prim=None) -> str:
    """<run_dir>/<env>/<tag>/: one sub-directory of checkpoints and logs per training phase, and
    settings.json (the settings, --checkpoint-every, the demos' lengths and, with `prim`, its
    fingerprint: the --primitives path may hold other weights by now). Emptied first unless it
    holds a run of those same settings, demos and primitives, and cfg.resume."""
    path = os.path.join(cfg.run_dir, dataset_env_name(cfg.env), tag)
    meta = os.path.join(path, "settings.json")
    want = {**_settings(cfg), "checkpoint_every": cfg.checkpoint_every, "demo_lengths": list(demo_lengths)}
    if prim is not None:
        want["primitives_fingerprint"] = prim.fingerprint()
    try:
        with open(meta) as f:
            keep = cfg.resume and json.load(f) == want
    except (OSError, ValueError):
        keep = False
    if not keep:  # another run's (or --no-resume): start the method afresh, and record this one
        shutil.rmtree(path, ignore_errors=True)
        os.makedirs(path)
        write_json(meta, want)
    return path


def demos_path(cfg: ImitationConfig, integrator: str | None) -> str:
    """<run_dir>/<env>/demos/<digest of the demo settings>.npz."""
    settings = {k: getattr(cfg, k) for k in _DEMO_SETTINGS} | {"integrator": integrator}
    digest = hashlib.sha1(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:12]
    return os.path.join(cfg.run_dir, dataset_env_name(cfg.env), "demos", f"{digest}.npz")


def save_demos(path: str, demos: list[dict], expert_rate: float) -> None:
    """The episodes (each's arrays as ep<i>/<key>) and the expert's success rate, written to a
    temporary file and renamed, so a cut-off write leaves no torn file."""
    arrays = {f"ep{i}/{k}": v for i, d in enumerate(demos) for k, v in d.items()}
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp.npz"
    try:
        np.savez(tmp, expert_rate=np.float64(expert_rate), num=np.int64(len(demos)), **arrays)
        os.replace(tmp, path)
    except BaseException:  # as data.writers.write_d4rl: no temporary file left behind
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def load_demos(path: str) -> tuple[list[dict], float] | None:
    """save_demos' (episodes, expert success rate), or None if the file is missing or unreadable."""
    try:
        with np.load(path) as f:
            eps = [{} for _ in range(int(f["num"]))]
            for name in f.files:
                if name.startswith("ep"):
                    i, k = name[2:].split("/", 1)
                    eps[int(i)][k] = f[name]
            return eps, float(f["expert_rate"])
    except (OSError, ValueError, KeyError, IndexError, EOFError, zipfile.BadZipFile):
        return None


def run(cfg: ImitationConfig, argv: list[str] | None = None) -> dict[str, str]:
    from opal_jax import primitives as P
    from opal_jax.data import Dataset
    from opal_jax.envs.hierarchical import HierarchicalParams, hierarchical_policy
    from opal_jax.envs.planner import get_planner
    from opal_jax.envs.registry import make_controller, parse_name
    from opal_jax.train.loop import TrainConfig, train

    seeds = parse_seeds(cfg.seeds)
    spec = parse_name(cfg.env)
    env_id = spec.dataset_name
    methods, written = cfg.methods.split(","), {}
    if cfg.resume:
        for m in list(methods):
            path = finished_result(cfg, m)
            if path:
                print(f"[imitation] {m}: {path} was written with these settings; skipped (--no-resume reruns it)")
                methods.remove(m)
                written[m] = path
        if not methods:
            return written
    if "bc_opal" in methods and cfg.replan_every:  # before the demos are collected (minutes for the ant)
        c = primitives_c(cfg.primitive_settings(env_id))
        if cfg.replan_every > c:
            raise ConfigError(f"--replan-every {cfg.replan_every}: at most c = {c}, the primitives' window")
    integrator = cfg.physics(cfg.env)
    env = cached_env(spec.env_name, integrator=integrator)
    t_start = time.time()

    # the demos of an earlier call with these demo settings, so a resumed phase goes on with the
    # demos it started on (MJX on a GPU is not bit-reproducible: a new collection would differ)
    dpath = demos_path(cfg, integrator)
    stored = load_demos(dpath) if cfg.resume else None
    if stored is None:
        controller, cparams = make_controller(spec.env_name)
        demos, expert_rate = collect_demos(env, controller, cparams, get_planner(spec.maze), cfg.num_demos,
                                           jax.random.PRNGKey(cfg.demo_seed), action_noise=cfg.demo_noise,
                                           extend=cfg.demo_extend)
        save_demos(dpath, demos, expert_rate)
    else:
        demos, expert_rate = stored
        print(f"[imitation] demos read from {dpath} (collected by an earlier call with these demo settings)")
    demo_ds = Dataset.from_episodes(demos, source=f"<{cfg.num_demos} expert demos>")
    lengths = [len(d["observations"]) for d in demos]
    print(f"[imitation] {len(demos)} demos, lengths {lengths}, expert success {expert_rate:.2f}")

    dataset_cache = {}

    def dataset():
        if "ds" not in dataset_cache:
            dataset_cache["ds"] = load_dataset_for(cfg.env, cfg.dataset, cfg.num_transitions, cfg.data_seed,
                                                   cfg.progress, integrator)
        return dataset_cache["ds"]

    def evaluate_all(tag, policy_of, stacked_params, init_carry=None):
        """{'final_success': rate per seed of policy_of(False) (the mode)[, 'final_success_sampled':
        of policy_of(True), with --eval-sampled]} (and, for the ant, 'final_flipped[_sampled]');
        each evaluation's visitation heatmap goes to <out>/<env>/<tag>[_sampled]_heatmap.png."""
        out = {}
        for sampled in (False, True) if cfg.eval_sampled else (False,):
            suffix = "_sampled" if sampled else ""
            name = tag + suffix
            ev = make_seed_evaluator(env, policy_of(sampled), seeds, cfg.eval_episodes, horizon=cfg.eval_horizon,
                                     init_carry=init_carry, details=True)(stacked_params)
            rates, xy, steps = ev["success"], ev["xy"], ev["steps"]
            title = f"{env_id} {name}: {100 * np.mean(rates):.1f} +- {100 * np.std(rates):.1f}%"
            plot_visitation(os.path.join(cfg.out, env_id, f"{name}_heatmap.png"), spec.maze, xy, steps, title)
            out["final_success" + suffix] = rates
            if sampled:
                out["final_success_sampled_mean"] = float(np.mean(rates))
            if "flipped" in ev:  # the ant: the fraction of episodes that ended on its back
                out["final_flipped" + suffix] = ev["flipped"]
        return out

    def log_every(n):
        return max(1, min(500, n, cfg.checkpoint_every or n))

    def phase(n, desc, method_path, name):
        """TrainConfig and run dir of one training phase: it checkpoints every
        cfg.checkpoint_every updates under method_path/name and resumes from there."""
        return (TrainConfig(n, log_every(n), checkpoint_every=cfg.checkpoint_every, progress=cfg.progress,
                            desc=desc), os.path.join(method_path, name))

    common = {"env": env_id, "seeds": seeds, "eval_episodes": cfg.eval_episodes,
              "command": "python -m opal_jax imitation " + " ".join(shlex.quote(a) for a in (argv or [])), "num_demos": cfg.num_demos, "demo_lengths": lengths,
              "expert_success": expert_rate, "config": dataclasses.asdict(cfg), "device": device_name(),
              "integrator": integrator_label(cfg.env, integrator), "demos_file": os.path.abspath(dpath),
              "demos_reused": stored is not None}
    demo_data = {"x": jnp.asarray(demo_ds.observations), "y": jnp.asarray(demo_ds.actions)}
    x_noise = (jnp.asarray(cfg.obs_noise * demo_ds.observations.std(axis=0), jnp.float32)
               if cfg.obs_noise > 0 else None)

    if "bc_opal" in methods:
        t0 = time.time()
        prim = get_primitives(cfg.primitive_settings(env_id), dataset, cfg.progress)
        c = prim.c
        win = demo_windows(demo_ds, c)
        key = None if cfg.label == "mean" else jax.random.PRNGKey(cfg.demo_seed + 1)
        # prim is an argument, not a closed-over constant: XLA would constant-fold the encoder's
        # weights over the demo windows at compile time (slow; it warns)
        z = jax.jit(lambda p, o, a: P.encode(p, o, a, key=key))(prim, jnp.asarray(win.observations),
                                                                 jnp.asarray(win.actions))
        data = {"x": jnp.asarray(win.observations[:, 0]), "y": z, "win_obs": jnp.asarray(win.observations),
                "win_act": jnp.asarray(win.actions)}
        net, init_fn, step_fn = make_bc_opal(prim, cfg.policy_hidden, cfg.lr, cfg.decoder_lr, cfg.batch_size,
                                             cfg.finetune_steps, x_noise, from_prior=cfg.task_init == "prior")
        state, pretrained_on = None, 0
        tag = result_tag("bc_opal", cfg.tag_suffix)
        mdir = method_dir(cfg, tag, lengths, prim)
        if cfg.task_pretrain_steps > 0:
            from opal_jax.data.relabel import label_windows

            s0, z_ds = label_windows(prim, dataset(), c, cfg.task_pretrain_windows, seed=cfg.data_seed)
            pretrained_on = len(s0)
            print(f"[imitation] task-policy pretraining on {pretrained_on} encoder-labelled dataset windows")
            _, pre_init, pre_step = make_bc(prim.config.obs_dim, prim.latent_dim, cfg.policy_hidden, cfg.lr,
                                            cfg.batch_size)
            tcfg, tdir = phase(cfg.task_pretrain_steps, "task pretrain", mdir, "task_pretrain")
            pre = train(pre_init, pre_step, {"x": jnp.asarray(s0), "y": jnp.asarray(z_ds)}, tcfg, seeds,
                        run_dir=tdir).state
            # then the demos with a fresh optimiser, as bc_pretrained does
            state = jax.vmap(lambda t: bc_opal_state(prim, bc.init_params(t.params, cfg.lr), cfg.decoder_lr))(pre)
        tcfg, tdir = phase(cfg.bc_steps, "bc_opal", mdir, "bc")
        res = train(init_fn, step_fn, data, tcfg, seeds, state=state, run_dir=tdir)
        # the policy's primitive params are the (per-seed) fine-tuned decoder; the rest of prim is shared
        decode_fn = lambda dec, obs, zz, k: P.decode(P.with_decoder_params(prim, dec), obs, zz)

        def policy_of(sampled):
            def task_fn(p, obs, k):
                dist = net.apply(p, obs)
                zz = dist.sample(k) if sampled else dist.mode()
                return constrain_z(prim, obs, zz, cfg.prior_radius, cfg.z_clip)

            return hierarchical_policy(task_fn, decode_fn, cfg.replan_every or c)

        evals = evaluate_all(tag, policy_of, HierarchicalParams(res.state.task.params, res.state.decoder),
                             init_carry=policy_of(False).init(prim.latent_dim))
        rates = evals["final_success"]
        written["bc_opal"] = _write_finished(cfg, env_id, tag, {
            **common, "method": "bc_opal", **evals, "num_windows": int(z.shape[0]),
            "task_pretrain_windows": pretrained_on,
            "c": c, "curves": {"step": [cfg.bc_steps], "success": [[r] for r in rates]},
            "wall_clock_s": time.time() - t0})
        print(f"[imitation] bc_opal success per seed {rates}" + _sampled_note(evals))

    for method in ("bc_pretrained", "bc"):
        if method not in methods:
            continue
        t0 = time.time()
        tag = result_tag(method, cfg.tag_suffix)
        mdir = method_dir(cfg, tag, lengths)
        net, init_fn, step_fn = make_bc(demo_ds.obs_dim, demo_ds.action_dim, cfg.policy_hidden, cfg.lr,
                                        cfg.batch_size, x_noise)
        state = None
        if method == "bc_pretrained":
            ds = dataset()
            full = {"x": jnp.asarray(ds.observations), "y": jnp.asarray(ds.actions)}
            _, _, pre_step = make_bc(demo_ds.obs_dim, demo_ds.action_dim, cfg.policy_hidden, cfg.lr, cfg.batch_size)
            tcfg, tdir = phase(cfg.pretrain_bc_steps, "bc pretrain", mdir, "pretrain")
            state = train(init_fn, pre_step, full, tcfg, seeds, run_dir=tdir).state
            # a fresh optimiser for the demo phase, as a separate fine-tuning run would have
            state = jax.vmap(lambda s: bc.init_params(s.params, cfg.lr))(state)
        tcfg, tdir = phase(cfg.bc_steps, method, mdir, "bc")
        res = train(init_fn, step_fn, demo_data, tcfg, seeds, state=state, run_dir=tdir)
        evals = evaluate_all(tag, functools.partial(_bc_policy, net), res.state.params)
        rates = evals["final_success"]
        written[method] = _write_finished(cfg, env_id, tag, {
            **common, "method": method, **evals,
            "curves": {"step": [cfg.bc_steps], "success": [[r] for r in rates]}, "wall_clock_s": time.time() - t0})
        print(f"[imitation] {method} success per seed {rates}" + _sampled_note(evals))
    print(f"[imitation] done in {time.time() - t_start:.0f}s: {written}")
    return written


def main(argv: list[str]) -> int:
    import tyro

    cfg = tyro.cli(ImitationConfig, args=argv)
    run(cfg, argv)
    return 0
