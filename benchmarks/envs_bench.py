"""Environment speed: MJX env steps/s at several batch sizes next to CPU MuJoCo (one thread) on
the same model. `python -m benchmarks.envs_bench [--quick] [--envs pointmaze-medium ...]`, or via
`python -m opal_jax bench --only envs`.

MJX: one jit of `lax.scan` over `steps` env steps of `VmapWrapper(env)` with uniform random
actions (the ball/ant keeps hitting walls, so contacts are exercised), started from random free
cells; called once to compile, then `reps` times; the median call gives batch * steps / t.
CPU MuJoCo: a Python loop of `mj_step` (n_frames per env step, with the env's own per-substep
velocity clip for PointMaze) on `env.mj_model`, the same model MJX runs.
`--auto-reset`: also the training wrapper (`wrap_for_training`: episodes of 1 000 steps and a
fresh reset computed every step, as SAC, PPO and data generation step), next to the same wrapper
on the env whose reset ends with a full `mjx.forward` (`forward_reset`), in the same run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np


def _device() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')}".rstrip(":")


def forward_reset(env):
    """A shallow copy of `env` whose `pipeline_init` ends with a full `mjx.forward`, the
    reference of the auto-reset rows. Before e3c0196 the reset ran that forward alone; here it
    follows the kinematics, which forward computes again (one pass more than the old code).
    The steps are the same."""
    import copy

    from mujoco import mjx

    ref = copy.copy(env)
    ref.pipeline_init = lambda qpos, qvel: mjx.forward(env.sys, env.pipeline_init(qpos, qvel))
    return ref


def bench_mjx(env, batch: int, steps: int, reps: int = 3, auto_reset: bool = False) -> tuple[float, float]:
    """(env steps/s of `batch` envs, seconds of the reset and the first call, compiles included);
    `auto_reset`: through `wrap_for_training` (episodes of 1 000 steps, a reset computed every
    step) instead of the bare `VmapWrapper`."""
    from opal_jax.envs.core import VmapWrapper, wrap_for_training

    venv = wrap_for_training(env, 1000, batch) if auto_reset else VmapWrapper(env)
    low, high = jnp.asarray(env.action_low), jnp.asarray(env.action_high)

    def roll(state, key):
        def f(s, k):
            a = jax.random.uniform(k, (batch, env.action_size), minval=low, maxval=high)
            return venv.step(s, a), None

        return jax.lax.scan(f, state, jax.random.split(key, steps))[0]

    t0 = time.perf_counter()
    state = jax.jit(venv.reset)(jax.random.split(jax.random.PRNGKey(0), batch))
    run = jax.jit(roll)
    state = jax.block_until_ready(run(state, jax.random.PRNGKey(1)))  # compile + warm up
    first_s = time.perf_counter() - t0
    times = []
    for r in range(reps):
        t = time.perf_counter()
        state = jax.block_until_ready(run(state, jax.random.PRNGKey(2 + r)))
        times.append(time.perf_counter() - t)
    return batch * steps / statistics.median(times), first_s


def bench_cpu_mujoco(env, steps: int) -> float:
    import mujoco

    m = env.mj_model
    d = mujoco.MjData(m)
    start = env.maze.cell_to_xy(env.maze.free_cells[len(env.maze.free_cells) // 2])
    qpos, qvel = jax.device_get(env.init_qpos_qvel(jax.random.PRNGKey(0), jnp.asarray(start)))
    d.qpos[:], d.qvel[:] = np.asarray(qpos), np.asarray(qvel)
    rng = np.random.default_rng(0)
    actions = rng.uniform(env.action_low, env.action_high, size=(steps, env.action_size))
    clip = getattr(sys.modules.get(type(env).__module__), "MAX_SPEED", None)
    t = time.perf_counter()
    for a in actions:
        for _ in range(env.n_frames):
            if clip is not None:
                np.clip(d.qvel, -clip, clip, out=d.qvel)
            d.ctrl[:] = a
            mujoco.mj_step(m, d)
    return steps / (time.perf_counter() - t)


def run(quick: bool = False, envs: list[str] | None = None, batches: tuple[int, ...] | None = None,
        steps: int | None = None, reps: int | None = None, auto_reset: bool = False) -> list[dict]:
    """Rows {what, env, batch, steps_per_s, device, steps_timed}. `steps` (env steps per timed
    call) and `reps` override the defaults, e.g. few steps for 4 096 ants on a CPU. `auto_reset`
    adds rows 'mjx_auto_reset/<env>' and 'mjx_auto_reset_forward_reset/<env>' per batch. MJX rows
    also hold `first_call_s`: the reset and the first call, both compiles included."""
    from opal_jax.envs.registry import make_env

    if envs is None:
        envs = ["pointmaze-medium"]
        try:  # the ant is someone else's file; benchmark it when it is there
            from opal_jax.envs import antmaze  # noqa: F401

            if hasattr(antmaze, "AntMaze"):
                envs.append("antmaze-medium")
        except ImportError:
            pass
    if batches is None:
        batches = (1, 256) if quick else (1, 256, 4096)
    rows = []
    for name in envs:
        env = make_env(name, terminate_on_success=False, start="random")
        cpu_steps = 500 if quick else 5000
        rows.append({"what": f"mujoco_cpu_1thread/{name}", "env": name, "batch": 1,
                     "steps_per_s": bench_cpu_mujoco(env, cpu_steps), "device": "cpu:mujoco",
                     "steps_timed": cpu_steps})
        print(json.dumps(rows[-1]), flush=True)
        for b in batches:
            n = steps or ((20 if b >= 256 else 50) if quick else (100 if b <= 256 else 50))
            cases = [("mjx", env, False)]
            if auto_reset:
                cases += [("mjx_auto_reset", env, True), ("mjx_auto_reset_forward_reset", forward_reset(env), True)]
            for what, e, ar in cases:
                rate, first_s = bench_mjx(e, b, n, reps=reps or (2 if quick else 3), auto_reset=ar)
                rows.append({"what": f"{what}/{name}", "env": name, "batch": b, "steps_per_s": rate,
                             "device": _device(), "steps_timed": b * n, "first_call_s": round(first_s, 2)})
                print(json.dumps(rows[-1]), flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--envs", nargs="*", default=None)
    p.add_argument("--batches", default=None, help="comma-separated parallel envs (default 1,256,4096)")
    p.add_argument("--steps", type=int, default=None, help="env steps per timed call")
    p.add_argument("--reps", type=int, default=None, help="timed calls (the median is reported)")
    p.add_argument("--auto-reset", action="store_true",
                   help="also the training wrapper (a reset every step), next to it with a full-forward reset")
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    args = p.parse_args(argv)
    batches = tuple(int(b) for b in args.batches.split(",")) if args.batches else None
    rows = run(args.quick, args.envs, batches, args.steps, args.reps, args.auto_reset)
    for r in rows:
        first = f"  first call {r['first_call_s']:.1f} s" if "first_call_s" in r else ""
        print(f"{r['what']:<52} batch {r['batch']:>5}  {r['steps_per_s']:>12,.0f} env steps/s  {r['device']}{first}")
    if args.out:
        from opal_jax.train.logging import write_json  # strict JSON, like the results files
        write_json(args.out, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
