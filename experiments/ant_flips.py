"""Does the ant flip less with D4RL's contacts or integrator? Our controller, perturbed, with each physics.

Most failed antmaze episodes of our learned policies end with the ant on its back
(docs/RESULTS.md). Our ant lets only the torso and the four ankles touch the floor
(`PhysicsConfig.contacts='feet'`); D4RL's lets every geom touch it ('all'). This measures how often
the committed goal-reaching controller ends upside down in the open arena (random targets, a new
one on reaching each, as it was trained) when its actions are perturbed, once per contact set,
on the same keys:

- `noise`: Gaussian noise of that std added to every action (the data recipe uses 0.1);
- `hold`: each `--hold`-step segment is, with that probability, one uniform random action held
  for the whole segment instead of the controller's (a wrong primitive for c = 10 steps).

    python -m experiments.ant_flips --episodes 64 --steps 1000 --out results/ant-arena/flip_contacts.json

`--integrators Euler,RK4` runs every contact set with each integrator too (D4RL's ant uses RK4;
ours Euler, for MJX speed: docs/notes/ant.md).

Per setting it writes the fraction of episodes that were ever upside down (`antmaze.upside_down`;
an ant on its back cannot get up), the mean step of the first flip, and the targets reached per
episode (so a contact set that merely slows the ant down shows). Nothing is trained: the
controller was trained with 'feet' contacts, so 'all' runs it on a model it never saw (the two
agree while the ant is upright: its upper legs stay clear of the floor).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

SETTINGS = ((0.1, 0.0), (0.5, 0.0), (1.0, 0.0), (0.0, 0.25), (0.0, 0.5), (0.1, 0.5))  # (noise, hold)


def make_run(contacts: str, episodes: int, steps: int, hold_len: int, integrator: str = "Euler"):
    """-> jitted `run(key, noise, hold) -> dict` of per-episode arrays for one contact set and
    integrator."""
    from opal_jax.envs import antmaze
    from opal_jax.envs.expert import AntGoalArena, load_controller

    env = AntGoalArena(antmaze.PhysicsConfig(contacts=contacts, integrator=integrator))
    controller, params = load_controller()
    n_seg = -(-steps // hold_len)

    def episode(key, noise, hold):
        k_reset, k_run = jax.random.split(key)
        state = env.reset(k_reset)

        def segment(carry, key):
            k_on, k_a, k_steps = jax.random.split(key, 3)
            random_on = jax.random.bernoulli(k_on, hold)
            random_a = jax.random.uniform(k_a, (antmaze.ACTION_SIZE,), minval=-1.0, maxval=1.0)

            def step(carry, k):  # obs: the ant's observation of `state`, built once per step
                state, obs, first_flip, reached, t = carry
                a = jnp.where(random_on, random_a, controller(params, obs, state.info["target"], None))
                a = jnp.clip(a + noise * jax.random.normal(k, a.shape), -1.0, 1.0)
                state = env.step(state, a)
                obs = antmaze.observation(state.data.qpos, state.data.qvel)
                first_flip = jnp.where(antmaze.upside_down(obs) & (first_flip < 0), t, first_flip)
                return (state, obs, first_flip, reached + state.metrics["reached"], t + 1), None

            carry, _ = jax.lax.scan(step, carry, jax.random.split(k_steps, hold_len))
            return carry, None

        obs = antmaze.observation(state.data.qpos, state.data.qvel)
        init = (state, obs, jnp.int32(-1), jnp.float32(0.0), jnp.int32(0))
        (state, obs, first_flip, reached, _), _ = jax.lax.scan(segment, init, jax.random.split(k_run, n_seg))
        end_flipped = antmaze.upside_down(obs)
        return {"first_flip": first_flip, "end_flipped": end_flipped, "reached": reached}

    return jax.jit(lambda key, noise, hold: jax.vmap(episode, in_axes=(0, None, None))(
        jax.random.split(key, episodes), noise, hold))


def parse_settings(text: str) -> list[tuple[float, float]]:
    """'noise,hold;noise,hold;...' -> [(noise, hold), ...]; noise >= 0, hold a probability."""
    from opal_jax.errors import ConfigError

    out = []
    for item in filter(None, text.split(";")):
        try:
            noise, hold = (float(v) for v in item.split(","))
        except ValueError:
            raise ConfigError(f"--settings: {item!r} is not 'noise,hold' (two numbers)") from None
        if not (noise >= 0 and 0 <= hold <= 1):
            raise ConfigError(f"--settings: {item!r} needs noise >= 0 and 0 <= hold <= 1")
        out.append((noise, hold))
    if not out:
        raise ConfigError("--settings: no 'noise,hold' pair given")
    return out


def summarize(out: dict) -> dict:
    """Per-episode arrays (first_flip: the step of the first flip, -1 if none; end_flipped;
    reached) -> the fractions and means written per row."""
    first = np.asarray(out["first_flip"])
    ever = first >= 0
    return {"ever_flipped": float(ever.mean()), "end_flipped": float(np.asarray(out["end_flipped"]).mean()),
            "mean_first_flip_step": float(first[ever].mean()) if ever.any() else None,
            "targets_reached_per_episode": float(np.asarray(out["reached"]).mean())}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=64)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--hold", type=int, default=10, help="segment length of the 'hold' perturbation")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--contacts", default="feet,all")
    p.add_argument("--integrators", default="Euler",
                   help="comma-separated, each 'Euler' (ours) or 'RK4' (D4RL's); every contact set runs with each")
    p.add_argument("--settings", default=";".join(f"{n},{h}" for n, h in SETTINGS),
                   help="'noise,hold;noise,hold;...'")
    p.add_argument("--out", default="results/ant-arena/flip_contacts.json")
    args = p.parse_args(argv)
    from opal_jax.envs.antmaze import CONTACTS
    from opal_jax.envs.registry import INTEGRATORS
    from opal_jax.errors import ConfigError

    settings = parse_settings(args.settings)
    contact_sets = args.contacts.split(",")
    if not set(contact_sets) <= set(CONTACTS):  # checked before the first (long) run, not after it
        raise ConfigError(f"--contacts: each of {CONTACTS}, got {args.contacts!r}")
    integrators = args.integrators.split(",")
    if not set(integrators) <= set(INTEGRATORS):
        raise ConfigError(f"--integrators: each of {INTEGRATORS}, got {args.integrators!r}")
    if min(args.episodes, args.steps, args.hold) < 1:
        raise ConfigError("--episodes, --steps and --hold must be >= 1")
    key = jax.random.PRNGKey(args.seed)
    rows, t0 = [], time.time()
    for contacts, integrator in ((c, i) for c in contact_sets for i in integrators):
        run = make_run(contacts, args.episodes, args.steps, args.hold, integrator)
        for noise, hold in settings:
            t = time.time()
            row = {"contacts": contacts, "integrator": integrator, "noise": noise, "hold": hold,
                   **summarize(jax.device_get(run(key, noise, hold))), "wall_clock_s": round(time.time() - t, 1)}
            rows.append(row)
            print(f"[ant_flips] contacts={contacts} {integrator} noise={noise} hold={hold}: ever flipped "
                  f"{row['ever_flipped']:.1%}, at the end {row['end_flipped']:.1%}, targets/episode "
                  f"{row['targets_reached_per_episode']:.2f} ({row['wall_clock_s']} s)", flush=True)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"rows": rows, "episodes": args.episodes, "steps": args.steps, "hold_len": args.hold,
                   "seed": args.seed, "device": f"{jax.devices()[0].platform}:{platform.processor() or platform.machine()}",
                   "command": shlex.join(["python", "-m", "experiments.ant_flips", *(argv or sys.argv[1:])]),
                   "wall_clock_s": round(time.time() - t0, 1)}, f, indent=1)
    print(f"[ant_flips] wrote {args.out}")
    return 0


if __name__ == "__main__":
    from opal_jax.errors import OpalError

    try:
        sys.exit(main())
    except OpalError as e:  # bad input: one line, not a traceback (as opal_jax.cli does)
        print(f"ant_flips: {type(e).__name__}: {e}", file=sys.stderr)
        sys.exit(2)
