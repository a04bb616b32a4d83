"""Closed-loop fidelity of primitives: do they reproduce held-out behaviour in the environment?

The pretraining loss (action NLL + beta KL) is open-loop: the primitive policy is scored on the
recorded states. What the downstream task and imitation policies rely on is closed-loop: from a
state, a latent z played for c steps should take the robot where the recorded window went. For
each held-out window (s_0 .. s_{c-1}, a_0 .. a_{c-1}, s_c) of a dataset that recorded the physics
state (`infos/qpos`, `infos/qvel`, as D4RL's and ours do), the environment is restored to s_0's
physics state and the primitive policy acts for c steps (its mode), with

* `posterior`: z = the encoder's posterior mean of the window (what relabelling gives D_hi),
* `prior`: z = the prior mean rho(z | s_0) (what the latent adds over the start state).

Per window it reports the xy endpoint error ||xy_c - recorded xy_c|| of each, the same for the
recorded actions replayed open-loop (`replay`: the noise floor, ~0 when the simulation reproduces
the recording), and the recorded displacement ||recorded xy_c - xy_0|| (the error of a primitive
that stays put). Also the open-loop action error of the posterior latent along the recorded
states (RMSE per action dimension).

With `--prior-episodes N` it also plays N whole evaluation episodes with no task policy: z from
the prior rho(z | s) every c steps (its mean, and a sample), the primitive policy's mode in
between (`prior_episodes`). It reports their success rates and, for the ant, the fraction that
end with the ant on its back. The data's episodes rarely flip, so a high rate means primitives
that are unstable over whole episodes, whatever picks z.

With `--replay-episodes N` it re-plays the first `--replay-steps` T steps of N held-out
episodes from their recorded start states (`replay_episodes`), closed-loop, three ways: z = the
encoder's posterior mean of each recorded c-step window in turn (`posterior`: the latents that
relabelling gives D_hi, so a task policy that picked them would get this), z = the prior mean at
the current state every c steps (`prior`), and the recorded actions open-loop (`replay`). For
each it reports the fraction of episodes that end with the ant on its back, next to the
recording's own (`recorded`), and the median xy distance from the recorded state after T steps.
This separates two causes of flipping: if the posterior latents keep the ant upright, the
primitive policy is stable and the choice of z is what flips it; if they flip it too, the
primitive policy is unstable whatever picks z.

With `--oracle-episodes N` it plays N whole evaluation episodes with z chosen by an oracle
(`oracle_episodes`): every c steps the data's own planner + controller is run c steps ahead
from the current state (in a copy of the simulation, its mean action), the encoder's posterior
mean of that planned window is the z, and the primitive policy's mode acts for the c steps. The
controller itself plays the same episodes (same resets, goals and waypoint noise) for reference.
This is the ceiling of what a task policy can get from the primitives when it picks a z that
fits the state: if the oracle succeeds and stays upright where the task policy does not, the
choice of z, not the primitive policy, is what fails.

`python -m opal_jax primitives check --primitives DIR --dataset FILE --env NAME` prints the
summary (medians and means) and writes it as JSON with `--out`. With `--num-windows 0` only the
whole-episode checks run (prior, oracle), and they need no `--dataset`.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from opal_jax import primitives as P
from opal_jax.data.windows import all_windows, successor_observations, window_starts
from opal_jax.errors import ConfigError, DatasetError
from opal_jax.train.logging import report_json
from opal_jax.train.pretrain import PretrainConfig


def closed_loop_xy(prim: P.Primitives, env, qpos0, qvel0, z, steps: int | None = None) -> jax.Array:
    """(N, steps + 1, 2) xy paths: env restored to each (qpos0[i], qvel0[i]), the primitive policy's
    mode with latent z[i] held for `steps` (default c) env steps. `env` is a `core.MazeEnv`."""
    steps = prim.c if steps is None else int(steps)
    z = jnp.asarray(z)
    zs = jnp.broadcast_to(z[:, None], (z.shape[0], steps, z.shape[-1]))
    return _rollout(prim, jnp.asarray(qpos0), jnp.asarray(qvel0), zs, env=env, latent=True)[0]


def replay_xy(qpos0, qvel0, actions, *, env) -> jax.Array:
    """(N, T + 1, 2) xy paths of the recorded actions (N, T, da) replayed open-loop from the
    restored states: the noise floor of the comparison (0 when the simulation is deterministic and
    the same as the recording's)."""
    return _rollout(None, jnp.asarray(qpos0), jnp.asarray(qvel0), jnp.asarray(actions), env=env, latent=False)[0]


@functools.partial(jax.jit, static_argnames=("env", "latent"))
def _rollout(prim, qpos0, qvel0, xs, *, env, latent: bool):
    """(xy paths (N, T + 1, 2), last observations (N, ds)) from restored states, step t driven by
    xs[:, t]: a latent decoded by `prim`'s primitive policy (`latent`) or an action."""
    def one(qp, qv, x_seq):
        s0 = env.restore(qp, qv, jnp.zeros(2, jnp.float32))

        def body(s, x):
            s = env.step(s, P.decode(prim, s.obs, x) if latent else x)
            return s, env.get_xy(s.data)

        s, xy = jax.lax.scan(body, s0, x_seq)
        return jnp.concatenate([env.get_xy(s0.data)[None], xy], 0), s.obs

    return jax.vmap(one)(qpos0, qvel0, xs)


def window_fidelity(prim: P.Primitives, env, windows, qpos0, qvel0, xy_dims=(0, 1)) -> dict[str, np.ndarray]:
    """Per-window figures (see the module docstring) for a numpy `WindowBatch` of full windows
    (no padding) and the physics state at each window's first row."""
    obs, act = jnp.asarray(windows.observations), jnp.asarray(windows.actions)
    if obs.shape[1] != prim.c:
        raise ConfigError(f"windows have length {obs.shape[1]}, the primitives c={prim.c}")
    z_post = jax.jit(P.encode)(prim, obs, act)
    z_prior = jax.jit(lambda p, s: P.prior(p, s)[0])(prim, obs[:, 0])
    target = np.asarray(windows.next_observation)[:, list(xy_dims)]
    start = np.asarray(windows.observations)[:, 0][:, list(xy_dims)]
    xy_post = np.asarray(closed_loop_xy(prim, env, qpos0, qvel0, z_post))  # one compile serves both
    xy_prior = np.asarray(closed_loop_xy(prim, env, qpos0, qvel0, z_prior))
    xy_replay = np.asarray(replay_xy(qpos0, qvel0, act, env=env))
    a_hat = jax.jit(lambda p, o, zs: jax.vmap(lambda ow, zk: jax.vmap(lambda oo: P.decode(p, oo, zk))(ow))(o, zs))(
        prim, obs, z_post)
    a_rec = jnp.clip(act, env.action_low, env.action_high)
    return {
        "posterior_error": np.linalg.norm(xy_post[:, -1] - target, axis=-1),
        "prior_error": np.linalg.norm(xy_prior[:, -1] - target, axis=-1),
        "replay_error": np.linalg.norm(xy_replay[:, -1] - target, axis=-1),
        "displacement": np.linalg.norm(target - start, axis=-1),
        "restore_error": np.linalg.norm(xy_post[:, 0] - start, axis=-1),
        "action_rmse": np.sqrt(np.mean(np.square(np.asarray(a_hat - a_rec)), axis=(1, 2))),
    }


def _held_out(dataset, val_fraction: float, split_seed: int, what: str):
    """The episodes pretraining held out (its split; all of them with val_fraction 0), after
    checking that the dataset recorded the physics state, which `what` needs."""
    for key in ("qpos", "qvel"):
        if key not in dataset.infos:
            raise DatasetError(f"{what} needs the physics state (infos/{key}); the dataset has "
                               f"infos {sorted(dataset.infos)}", source=dataset.source, field=f"infos/{key}")
    return dataset.split_episodes(val_fraction, seed=split_seed)[1] if val_fraction > 0 else dataset


def held_out_windows(dataset, c: int, num_windows: int, val_fraction: float = PretrainConfig.val_fraction,
                     split_seed: int = PretrainConfig.split_seed):
    """(WindowBatch, qpos0, qvel0) of up to `num_windows` evenly spaced full windows of the
    episodes pretraining held out (the same split: `val_fraction`, `split_seed`)."""
    dataset = _held_out(dataset, val_fraction, split_seed, "closed-loop fidelity")
    starts = window_starts(dataset, c)
    if starts.size == 0:
        raise DatasetError(f"no full window of length {c} in the held-out episodes", source=dataset.source)
    if num_windows < starts.size:
        starts = starts[np.linspace(0, starts.size - 1, num_windows).round().astype(np.int64)]
    return (all_windows(dataset, c, starts=starts), dataset.infos["qpos"][starts], dataset.infos["qvel"][starts])


def summarize(per_window: dict[str, np.ndarray]) -> dict[str, float]:
    out: dict[str, float] = {"num_windows": int(per_window["displacement"].size)}
    for k, v in per_window.items():
        out[f"{k}_median"] = float(np.median(v))
        out[f"{k}_mean"] = float(np.mean(v))
    d = per_window["displacement"]
    out["posterior_beats_prior"] = float(np.mean(per_window["posterior_error"] < per_window["prior_error"]))
    out["posterior_beats_standing_still"] = float(np.mean(per_window["posterior_error"] < d))
    return out


def prior_episodes(prim: P.Primitives, env, num_episodes: int, seed: int = 0,
                   horizon: int | None = None) -> dict[str, float]:
    """Whole episodes of `env` (its reset, goal and horizon) driven by the prior alone: every c
    steps z = rho's mean ('mean') or a sample ('sample'). -> {'prior_<mode>_success'} and, for
    envs with `upside_down` (the ant), {'prior_<mode>_flipped'}: fractions of the episodes."""
    from opal_jax.envs import eval as E
    from opal_jax.envs.hierarchical import HierarchicalParams, hierarchical_policy

    if num_episodes < 1:
        raise ConfigError(f"prior episodes: num_episodes={num_episodes} must be >= 1")
    tasks = {"mean": lambda p, o, k: P.prior(p, o)[0], "sample": lambda p, o, k: P.sample_prior(p, o, k)}
    out: dict[str, float] = {"prior_episodes": int(num_episodes)}
    for mode, task in tasks.items():
        policy = hierarchical_policy(task, P.decode_mode, prim.c)
        run = jax.jit(E.make_evaluator(env, policy, num_episodes, horizon=horizon,
                                       init_carry=policy.init(prim.latent_dim), num_trajectories=1))
        # prim is an argument (not a constant folded into the program)
        res = jax.device_get(run(HierarchicalParams(prim, prim), jax.random.PRNGKey(seed)))
        out[f"prior_{mode}_success"] = float(np.mean(np.asarray(res["success"]) > 0))
        if "flipped" in res:
            out[f"prior_{mode}_flipped"] = float(np.mean(res["flipped"]))
    return out


def oracle_episodes(prim: P.Primitives, env, controller, controller_params, num_episodes: int, seed: int = 0,
                    horizon: int | None = None, *, z_noise: float = 0.0, planner=None, encode_fn=None,
                    decode_fn=None, with_controller: bool = True) -> dict[str, float]:
    """Whole episodes of `env` (its reset, goal, horizon) with z from the oracle of the module
    docstring, and the same episodes driven by `controller` alone. -> {'oracle_episodes',
    'oracle_success', 'controller_success'} and, for envs with `upside_down` (the ant),
    {'oracle_flipped', 'controller_flipped'}: fractions of the episodes (flipped: ended on the
    back). `planner`: the env maze's (default). `encode_fn(prim, obs_seq, act_seq) -> z` and
    `decode_fn(prim, obs, z) -> action` default to the encoder's posterior mean and the primitive
    policy's mode (tests swap in ones with known answers). `z_noise` > 0 adds Gaussian noise of
    that standard deviation to every oracle z (each dimension, fresh each window): how precisely a
    task policy must pick z ('oracle_z_noise' in the result). `with_controller=False` skips the
    controller's episodes (and their keys): they do not depend on z, so a sweep over `z_noise`
    needs them once."""
    from opal_jax.envs.planner import Planner

    if num_episodes < 1:
        raise ConfigError(f"oracle episodes: num_episodes={num_episodes} must be >= 1")
    if not z_noise >= 0.0:
        raise ConfigError(f"oracle episodes: z_noise={z_noise} must be >= 0")
    horizon = int(horizon or getattr(env, "horizon", 0))
    if horizon < 1:
        raise ConfigError("oracle episodes: horizon unknown (the env has no .horizon)")
    if planner is None and getattr(env, "maze", None) is None:
        raise ConfigError("oracle episodes need a maze to plan in (the env has no .maze): pass planner=")
    planner = planner or Planner.build(env.maze)
    encode_fn = encode_fn or (lambda p, o, a: P.encode(p, o, a))
    decode_fn = decode_fn or (lambda p, o, z: P.decode(p, o, z))
    c, windows = prim.c, -(-horizon // prim.c)

    def teacher(s, goal, key):
        return controller(controller_params, s.obs, planner.waypoint(s.obs[:2], goal, key), key)

    def episode(prim, key, oracle: bool):
        k_reset, k_run = jax.random.split(key)
        s = env.reset(k_reset)
        goal = s.info["goal"]

        def window(carry, k):
            s, done, succeeded, t = carry
            keys = jax.random.split(k, c)  # the same waypoint noise for the look-ahead and the act
            if oracle:
                def ahead(ss, kk):
                    a = teacher(ss, goal, kk)
                    return env.step(ss, a), (ss.obs, a)

                _, (obs_seq, act_seq) = jax.lax.scan(ahead, s, keys)
                z = encode_fn(prim, obs_seq, act_seq)
                z = z + z_noise * jax.random.normal(jax.random.fold_in(k, 1), jnp.shape(z))

            def act(inner, kk):
                s, done, succeeded, t = inner
                a = decode_fn(prim, s.obs, z) if oracle else teacher(s, goal, kk)
                nxt = env.step(s, a)
                alive = (done <= 0) & (t < horizon)
                s = jax.tree.map(lambda x, y: jnp.where(alive, x, y), nxt, s)
                succeeded = jnp.maximum(succeeded, jnp.where(alive, nxt.metrics["success"], 0.0))
                done = jnp.where(alive, nxt.done, done)
                return (s, done, succeeded, t + 1), None

            carry, _ = jax.lax.scan(act, (s, done, succeeded, t), keys)
            return carry, None

        c0 = (s, s.done, jnp.zeros((), jnp.float32), jnp.zeros((), jnp.int32))
        (s, _, succeeded, _), _ = jax.lax.scan(window, c0, jax.random.split(k_run, windows))
        flipped = env.upside_down(s.obs).astype(jnp.float32) if hasattr(env, "upside_down") else jnp.zeros(())
        return succeeded, flipped

    keys = jax.random.split(jax.random.PRNGKey(seed), num_episodes)
    out: dict[str, float] = {"oracle_episodes": int(num_episodes), "oracle_z_noise": float(z_noise)}
    for name, oracle in (("oracle", True), ("controller", False))[:2 if with_controller else 1]:
        run = jax.jit(jax.vmap(functools.partial(episode, oracle=oracle), in_axes=(None, 0)))
        succeeded, flipped = jax.device_get(run(prim, keys))  # prim an argument, not folded constants
        out[f"{name}_success"] = float(np.mean(np.asarray(succeeded) > 0))
        if hasattr(env, "upside_down"):
            out[f"{name}_flipped"] = float(np.mean(flipped))
    return out


def held_out_episodes(dataset, steps: int, num_episodes: int, val_fraction: float = PretrainConfig.val_fraction,
                      split_seed: int = PretrainConfig.split_seed):
    """(held-out Dataset, start rows in it) of up to `num_episodes` evenly spaced episodes of the
    pretraining split's held-out part that have at least `steps` rows."""
    dataset = _held_out(dataset, val_fraction, split_seed, "replayed episodes")
    starts = dataset.episode_starts[dataset.episode_lengths >= steps]
    if starts.size == 0:
        raise DatasetError(f"no held-out episode has {steps} steps (--replay-steps; the longest has "
                           f"{int(dataset.episode_lengths.max())})", source=dataset.source)
    if num_episodes < starts.size:
        starts = starts[np.linspace(0, starts.size - 1, num_episodes).round().astype(np.int64)]
    return dataset, starts


@functools.partial(jax.jit, static_argnames=("env", "windows"))
def _prior_final_obs(prim, qpos0, qvel0, *, env, windows: int):
    """(N, ds) last observations from restored states after `windows` windows, each playing the
    primitive policy's mode for c steps with z = the prior mean at the window's first state."""
    def one(qp, qv):
        def window(s, _):
            z = P.prior(prim, s.obs)[0]
            s, _ = jax.lax.scan(lambda s, _: (env.step(s, P.decode(prim, s.obs, z)), None), s, None, length=prim.c)
            return s, None

        s, _ = jax.lax.scan(window, env.restore(qp, qv, jnp.zeros(2, jnp.float32)), None, length=windows)
        return s.obs

    return jax.vmap(one)(qpos0, qvel0)


def replay_episodes(prim: P.Primitives, env, dataset, num_episodes: int, steps: int = 1000,
                    val_fraction: float = PretrainConfig.val_fraction, split_seed: int = PretrainConfig.split_seed,
                    xy_dims=(0, 1)) -> dict[str, float]:
    """Held-out episodes re-played closed-loop from their recorded start states (module docstring)
    -> {'replay_episodes', 'replay_steps', '<way>_xy_error_median'} and, for envs with
    `upside_down` (the ant), {'<way>_flipped'} for way in posterior / prior / replay (and
    'recorded_flipped'): fractions of the episodes that end on the ant's back."""
    if num_episodes < 1:
        raise ConfigError(f"replay episodes: num_episodes={num_episodes} must be >= 1")
    if steps < prim.c or steps % prim.c:
        raise ConfigError(f"replay steps={steps} must be a positive multiple of c={prim.c}")
    data, starts = held_out_episodes(dataset, steps, num_episodes, val_fraction, split_seed)
    n, k, c = len(starts), steps // prim.c, prim.c
    rows = starts[:, None] + np.arange(steps)  # (N, T)
    obs, act = data.observations[rows], data.actions[rows]
    z_post = jax.jit(P.encode)(prim, jnp.asarray(obs.reshape(n, k, c, -1)), jnp.asarray(act.reshape(n, k, c, -1)))
    qpos0, qvel0 = jnp.asarray(data.infos["qpos"][starts]), jnp.asarray(data.infos["qvel"][starts])
    final = {
        "recorded": successor_observations(data)[rows[:, -1]],
        "posterior": np.asarray(_rollout(prim, qpos0, qvel0, jnp.repeat(z_post, c, axis=1), env=env, latent=True)[1]),
        "prior": np.asarray(_prior_final_obs(prim, qpos0, qvel0, env=env, windows=k)),
        "replay": np.asarray(_rollout(None, qpos0, qvel0, jnp.asarray(act), env=env, latent=False)[1]),
    }
    xy = list(xy_dims)
    out: dict[str, float] = {"replay_episodes": int(n), "replay_steps": int(steps)}
    for way, o in final.items():
        if way != "recorded":
            err = np.linalg.norm(o[:, xy] - final["recorded"][:, xy], axis=-1)
            out[f"{way}_xy_error_median"] = float(np.median(err))
        if hasattr(env, "upside_down"):
            out[f"{way}_flipped"] = float(np.mean(np.asarray(env.upside_down(jnp.asarray(o)))))
    return out


def check(prim: P.Primitives, dataset, env, num_windows: int = 1024,
          val_fraction: float = PretrainConfig.val_fraction, split_seed: int = PretrainConfig.split_seed,
          xy_dims=(0, 1)) -> dict[str, float]:
    windows, qpos0, qvel0 = held_out_windows(dataset, prim.c, num_windows, val_fraction, split_seed)
    return summarize(window_fidelity(prim, env, windows, qpos0, qvel0, xy_dims))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m opal_jax primitives check", description=__doc__.split("\n")[0])
    parser.add_argument("--primitives", required=True, help="saved Primitives directory")
    parser.add_argument("--dataset", default=None,
                        help="dataset with infos/qpos and infos/qvel, for the windows and --replay-episodes "
                             "(not needed with --num-windows 0: the whole-episode checks start at the env's reset)")
    parser.add_argument("--env", required=True, help="environment name, e.g. antmaze-medium")
    parser.add_argument("--integrator", default=None,
                        help="the ant's physics (Euler or RK4) when no --dataset records it (default: Euler)")
    parser.add_argument("--num-windows", type=int, default=1024,
                        help="held-out windows replayed, evenly spaced; 0: none (default: %(default)s)")
    parser.add_argument("--val-fraction", type=float, default=PretrainConfig.val_fraction,
                        help="pretraining's held-out fraction")
    parser.add_argument("--split-seed", type=int, default=PretrainConfig.split_seed, help="pretraining's split seed")
    parser.add_argument("--prior-episodes", type=int, default=0,
                        help="also play this many whole evaluation episodes with z from the prior (0: none)")
    parser.add_argument("--replay-episodes", type=int, default=0,
                        help="also re-play this many held-out episodes from their start states, z from the encoder "
                             "and from the prior (0: none)")
    parser.add_argument("--replay-steps", type=int, default=1000, help="steps of each re-played episode")
    parser.add_argument("--oracle-episodes", type=int, default=0,
                        help="also play this many whole evaluation episodes with z encoded from the data's "
                             "controller planned c steps ahead, and the controller alone on the same episodes (0: none)")
    parser.add_argument("--oracle-noise", type=float, default=0.0,
                        help="standard deviation of Gaussian noise added to each oracle z (default: %(default)s)")
    parser.add_argument("--out", default=None, help="write the summary here as JSON")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if args.num_windows < 0:
        raise ConfigError(f"--num-windows {args.num_windows} must be >= 0")
    if args.prior_episodes < 0:
        raise ConfigError(f"--prior-episodes {args.prior_episodes} must be >= 0")
    if args.replay_episodes < 0:
        raise ConfigError(f"--replay-episodes {args.replay_episodes} must be >= 0")
    if args.oracle_episodes < 0:
        raise ConfigError(f"--oracle-episodes {args.oracle_episodes} must be >= 0")
    if args.oracle_noise and not args.oracle_episodes:
        raise ConfigError(f"--oracle-noise {args.oracle_noise:g} noises the oracle's z: give --oracle-episodes N too")
    if not (args.num_windows or args.replay_episodes or args.prior_episodes or args.oracle_episodes):
        raise ConfigError("--num-windows 0 and no --prior-episodes, --replay-episodes or --oracle-episodes: "
                          "nothing to check")
    if args.dataset is None and (args.num_windows or args.replay_episodes):
        what = "--replay-episodes" if not args.num_windows else f"--num-windows {args.num_windows}"
        raise ConfigError(f"{what} replays the data: give --dataset FILE (or --num-windows 0 and only "
                          "--prior-episodes / --oracle-episodes)")
    from opal_jax.data.loaders import load_dataset
    from opal_jax.envs.registry import integrator_label, make_controller, make_env, resolve_integrator

    prim = P.Primitives.load(args.primitives)
    # the physics the dataset was collected with: the re-plays compare with its recorded states
    integrator = resolve_integrator(args.env, args.integrator, args.dataset)
    env = make_env(args.env, terminate_on_success=False, integrator=integrator)
    dataset = load_dataset(args.dataset) if args.dataset else None
    summary = check(prim, dataset, env, args.num_windows, args.val_fraction, args.split_seed) if args.num_windows else {}
    if args.replay_episodes:
        summary.update(replay_episodes(prim, env, dataset, args.replay_episodes, args.replay_steps,
                                       args.val_fraction, args.split_seed))
    if args.prior_episodes:
        summary.update(prior_episodes(prim, make_env(args.env, integrator=integrator), args.prior_episodes))
    if args.oracle_episodes:
        summary.update(oracle_episodes(prim, make_env(args.env, integrator=integrator), *make_controller(args.env),
                                       args.oracle_episodes, z_noise=args.oracle_noise))
    summary.update(primitives=os.path.abspath(args.primitives),
                   dataset=os.path.abspath(args.dataset) if args.dataset else None, env=args.env,
                   integrator=integrator_label(args.env, integrator))
    report_json(summary, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
