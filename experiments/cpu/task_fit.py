"""How well BC+OPAL's task policy predicts the encoder's z away from its own demos (CPU, ~6 min
on the ant):
    python -m experiments.cpu.task_fit PRIMITIVES_DIR [--env antmaze-medium-diverse] [--task-init prior]
        [--steps N] [--lr LR] [--demo-noise S] [--out FILE.json]
Collects the imitation run's 10 training demos (experiments/imitation.py: demo seed 10 000,
action noise 0.1) and 20 held-out demos of the same expert (another seed), labels every window
with the encoder's mean, fits the task policy pi_psi(z|s) on the training windows exactly as
`imitation --methods bc_opal` does (3x256, Adam 3e-4, batch 256, 10k updates), and reports on the
training and the held-out windows:
- `z_rmse`: RMS error against the encoder's z of the task policy's mode, of the prior's mean
  rho(z|s0) (trained on the undirected data, knows no goal), of the training labels' mean (a
  constant) and of the nearest training window's z (`nearest_demo`: the training window whose
  first state is nearest, each observation dimension scaled by its training std; 0 on `train`);
- `action_rmse`: RMS error of the decoder's mode actions, on the windows' own states, against the
  demos' actions, with each of those latents and with the encoder's own z.
If the task policy is no closer to the encoder than the prior on held-out states, the demos do not
teach it which z to pick there (docs/notes/opal.md, "Can the task policy be learned?")."""

from __future__ import annotations

import argparse
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from experiments.imitation import (
    TASK_INITS,
    cached_env,
    collect_demos,
    demo_windows,
    make_bc_opal,
    parse_seeds,
)
from opal_jax.errors import ConfigError
from opal_jax.primitives import Primitives, decode_mode, encode, prior
from opal_jax.train.logging import report_json


def _rmse(a, b) -> float:
    return round(float(np.sqrt(np.mean(np.square(np.asarray(a) - np.asarray(b))))), 4)


def labelled(prim: Primitives, windows) -> dict[str, np.ndarray]:
    """{'obs' (N, c, obs), 'act' (N, c, act), 'z' (N, dim z): the encoder's mean} of a WindowBatch."""
    obs, act = jnp.asarray(windows.observations), jnp.asarray(windows.actions)
    z = jax.jit(lambda p, o, a: encode(p, o, a))(prim, obs, act)  # prim an argument: no constant folding
    return {"obs": np.asarray(obs), "act": np.asarray(act), "z": np.asarray(z)}


def nearest_labels(train_s0: np.ndarray, train_z: np.ndarray, s0: np.ndarray) -> np.ndarray:
    """Per row of `s0` (N, obs): the z of the training row nearest to it, each observation
    dimension divided by its std over `train_s0` (a constant dimension counts as scale 1)."""
    scale = train_s0.std(0)
    scale = np.where(scale > 0, scale, 1.0)
    a, b = train_s0 / scale, s0 / scale
    d = (b * b).sum(1)[:, None] - 2 * b @ a.T + (a * a).sum(1)[None]
    return train_z[np.argmin(d, axis=1)]


def fit_report(prim: Primitives, train: dict, test: dict, seeds=(0, 1), steps: int = 10_000,
               hidden=(256, 256, 256), lr: float = 3e-4, batch_size: int = 256, from_prior: bool = False) -> dict:
    """The task policy fitted on `train` (one per seed, vmapped) and the errors of the module
    docstring on `train` and `test` (dicts of `labelled`); task-policy figures are per seed.
    `from_prior`: the task policy starts as the prior (`imitation --task-init prior`)."""
    from opal_jax.train.loop import TrainConfig
    from opal_jax.train.loop import train as run_train

    # imitation's own BC+OPAL learner (decoder frozen), so the batches are the imitation run's
    net, init_fn, step_fn = make_bc_opal(prim, tuple(hidden), lr, 0.0, batch_size, from_prior=from_prior)
    res = run_train(init_fn, step_fn, {"x": jnp.asarray(train["obs"][:, 0]), "y": jnp.asarray(train["z"])},
                    TrainConfig(steps, math.gcd(steps, 1000), progress=False), list(seeds))
    params = res.state.task.params
    task = jax.jit(jax.vmap(lambda p, s: net.apply(p, s).mode(), in_axes=(0, None)))
    dec = jax.jit(lambda p, o, z: decode_mode(p, o, jnp.broadcast_to(z[:, None], o.shape[:2] + z.shape[-1:])))
    pri = jax.jit(lambda p, s: prior(p, s)[0])
    mean_label = train["z"].mean(0)
    out = {"windows": {"train": int(train["z"].shape[0]), "test": int(test["z"].shape[0])}, "seeds": list(seeds),
           "steps": int(steps), "lr": lr, "task_init": "prior" if from_prior else "random", "label_std": [round(float(v), 3) for v in train["z"].std(0)]}
    for name, d in (("train", train), ("test", test)):
        s0 = jnp.asarray(d["obs"][:, 0])
        z_task = np.asarray(task(params, s0))  # (seeds, N, dim z)
        z_prior = np.asarray(pri(prim, s0))
        z_const = np.broadcast_to(mean_label, d["z"].shape)
        z_near = nearest_labels(train["obs"][:, 0], train["z"], d["obs"][:, 0])
        act = functools.partial(lambda o, z: dec(prim, o, jnp.asarray(z, jnp.float32)), jnp.asarray(d["obs"]))
        out[name] = {
            "z_rmse": {"task_policy": [_rmse(z, d["z"]) for z in z_task], "prior_mean": _rmse(z_prior, d["z"]),
                       "label_mean": _rmse(z_const, d["z"]), "nearest_demo": _rmse(z_near, d["z"])},
            "z_rmse_per_dim": {"task_policy": [round(float(v), 3) for v in
                                               np.sqrt(np.mean(np.square(z_task - d["z"]), axis=(0, 1)))],
                               "prior_mean": [round(float(v), 3) for v in np.sqrt(np.mean(np.square(z_prior - d["z"]), 0))]},
            "action_rmse": {"encoder_z": _rmse(act(d["z"]), d["act"]),
                            "task_policy": [_rmse(act(z), d["act"]) for z in z_task],
                            "prior_mean": _rmse(act(z_prior), d["act"]), "label_mean": _rmse(act(z_const), d["act"]),
                            "nearest_demo": _rmse(act(z_near), d["act"])},
        }
    return out


def demo_sets(prim: Primitives, env_name: str, num_train: int = 10, num_test: int = 20, train_seed: int = 10_000,
              test_seed: int = 20_000, noise: float = 0.1):
    """(train, test) `labelled` windows of the imitation expert's demos on `env_name`."""
    from opal_jax.data import Dataset
    from opal_jax.envs.planner import get_planner
    from opal_jax.envs.registry import make_controller, parse_name

    spec = parse_name(env_name)
    env = cached_env(spec.env_name)
    controller, cparams = make_controller(spec.env_name)
    out = []
    for n, seed in ((num_train, train_seed), (num_test, test_seed)):
        demos, _ = collect_demos(env, controller, cparams, get_planner(spec.maze), n, jax.random.PRNGKey(seed),
                                 action_noise=noise)
        out.append(labelled(prim, demo_windows(Dataset.from_episodes(demos, source=f"<{n} demos>"), prim.c)))
    return tuple(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("primitives")
    p.add_argument("--env", default="antmaze-medium-diverse")
    p.add_argument("--num-train", type=int, default=10)
    p.add_argument("--num-test", type=int, default=20)
    p.add_argument("--demo-noise", type=float, default=0.1)
    p.add_argument("--steps", type=int, default=10_000)
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--task-init", choices=TASK_INITS, default="random",
                   help="the task policy's start, as imitation --task-init")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    for name in ("num_train", "num_test", "steps"):
        if getattr(a, name) < 1:
            raise ConfigError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(a, name)}")
    if not (a.demo_noise >= 0.0 and a.lr > 0.0):  # NaN fails too
        raise ConfigError(f"--demo-noise must be >= 0 and --lr > 0, got {a.demo_noise} and {a.lr}")

    prim = Primitives.load(a.primitives)
    train, test = demo_sets(prim, a.env, a.num_train, a.num_test, noise=a.demo_noise)
    out = {"primitives": a.primitives, "env": a.env, "demo_noise": a.demo_noise,
           **fit_report(prim, train, test, parse_seeds(a.seeds), a.steps, lr=a.lr,
                       from_prior=a.task_init == "prior")}
    report_json(out, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
