"""Spreading training over several devices with JAX's own sharding (docs/notes/sharding.md).

A device mesh has two named axes:

    'seeds'  the stacked run axis (axis 0 of every state leaf: seeds / hyperparameter rows).
             Runs never talk to each other, so this axis costs no communication.
    'data'   the per-update batch inside each run. Parameters stay replicated; the compiler
             (GSPMD) partitions the forward/backward pass over the batch and inserts the
             all-reduce that averages gradients.

`train(..., mesh=make_mesh(...))` (opal_jax/train/loop.py) places the state with
`NamedSharding(mesh, P('seeds'))`, the dataset replicated, and jits its chunk with matching
`in_shardings`/`out_shardings` inside `jax.set_mesh(mesh)`. A learner samples its own batch
inside `step_fn`, so the trainer cannot see it; the learner opts in to data parallelism with
one call on the sampled batch:

    batch = shard_batch(sample_windows(data, key, cfg.batch_size, cfg.c))

`shard_batch` reads the mesh JAX holds in context while the trainer traces (no global of our
own) and is the identity when there is none, or when the 'data' axis has one device, so
single-device code is unchanged to the bit.

Several hosts: call `initialize_distributed()` (behind the `--distributed` flag, never by
default) before anything touches a device; the mesh then spans every host's devices.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

from opal_jax.errors import ConfigError

SEEDS, DATA = "seeds", "data"
AXES = (SEEDS, DATA)


def parse_devices(value: str | int | None) -> int | None:
    """'N' -> N (>= 1); 'all' or None -> None (every visible device)."""
    if value is None:
        return None
    if isinstance(value, int) and not isinstance(value, bool):
        n = value
    else:
        text = str(value).strip().lower()
        if text == "all":
            return None
        try:
            n = int(text)
        except ValueError:
            raise ConfigError(f"--devices must be a positive integer or 'all', got {value!r}") from None
    if n < 1:
        raise ConfigError(f"--devices must be >= 1 or 'all', got {value!r}")
    return n


def _select_devices(devices: int | None) -> list:
    available = jax.devices()
    if devices is None:
        return list(available)
    if devices > len(available):
        raise ConfigError(
            f"--devices {devices} asks for more devices than the {len(available)} visible "
            f"({available[0].platform}); use --devices all or a number <= {len(available)}"
        )
    return list(available[:devices])


def mesh_shape_for(runs: int, devices: int) -> tuple[int, int]:
    """(seeds, data) for `runs` stacked runs on `devices` devices.

    Runs go first (gcd(runs, devices) of them side by side: no communication at all); the
    devices left over split each run's batch. 4 seeds on 4 devices -> (4, 1); 1 run -> (1, 4);
    2 seeds on 4 -> (2, 2); 3 seeds on 4 -> (1, 4)."""
    if runs < 1 or devices < 1:
        raise ConfigError(f"runs and devices must be >= 1, got runs={runs}, devices={devices}")
    seeds = math.gcd(runs, devices)
    return seeds, devices // seeds


def make_mesh(
    devices: int | None = None,
    axes: Sequence[str] = AXES,
    *,
    shape: Sequence[int] | None = None,
    runs: int = 1,
) -> Mesh:
    """A mesh over the first `devices` devices (None: all), axes named `axes`.

    `shape` (one size per axis) fixes the layout; without it the default ('seeds', 'data')
    layout is `mesh_shape_for(runs, n)`, so a single run is purely data-parallel and a sweep
    spreads its seeds first. Axes are `AxisType.Auto`: shardings are hints the compiler
    propagates (GSPMD), not part of every array's type, so learner code needs no changes
    beyond `shard_batch`."""
    axes = tuple(axes)
    if len(set(axes)) != len(axes) or not axes:
        raise ConfigError(f"mesh axes must be distinct names, got {axes}")
    devs = _select_devices(devices)
    n = len(devs)
    if shape is None:
        if axes != AXES:
            raise ConfigError(f"give shape= for mesh axes {axes} (only {AXES} has a default layout)")
        shape = mesh_shape_for(runs, n)
    shape = tuple(int(s) for s in shape)
    if len(shape) != len(axes):
        raise ConfigError(f"mesh shape {shape} has {len(shape)} sizes for {len(axes)} axes {axes}")
    if math.prod(shape) != n or min(shape) < 1:
        raise ConfigError(f"mesh shape {shape} does not multiply to the {n} devices selected")
    return jax.make_mesh(shape, axes, axis_types=(AxisType.Auto,) * len(axes), devices=devs)


def axis_size(mesh: Any, name: str) -> int:
    """Devices along `name` (1 if the mesh is None/empty or has no such axis)."""
    if mesh is None or mesh.empty or name not in mesh.axis_names:
        return 1
    return int(dict(mesh.shape)[name])


def run_sharding(mesh: Mesh) -> NamedSharding:
    """Stacked runs (axis 0) over 'seeds'; every other axis replicated."""
    return NamedSharding(mesh, PartitionSpec(SEEDS) if SEEDS in mesh.axis_names else PartitionSpec())


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def check_runs(mesh: Mesh, runs: int) -> None:
    s = axis_size(mesh, SEEDS)
    if runs % s:
        raise ConfigError(
            f"{runs} runs cannot be split over a '{SEEDS}' mesh axis of {s} devices; use a "
            f"number of seeds divisible by {s}, or make_mesh(..., runs={runs}) to pick the layout"
        )


def place(tree: Any, sharding: NamedSharding) -> Any:
    """Put every array leaf of `tree` on the mesh with `sharding`.

    With one process this is `jax.device_put`; with several, each process builds its own
    shards from its (identical) host copy via `jax.make_array_from_callback`, which is how a
    global array is made from data every host holds."""
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def put(x):
        if isinstance(x, jax.Array) and x.sharding == sharding:
            return x
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])

    return jax.tree.map(put, tree)


def shard_batch(batch: Any) -> Any:
    """Constrain a freshly sampled batch to be split over the 'data' mesh axis (axis 0 of
    every leaf); the identity when no mesh is in context or its 'data' axis has one device.

    Call it inside `step_fn` right after sampling. It must run under tracing by `train(...,
    mesh=...)` (which enters `jax.set_mesh`); under the trainer's vmap over runs the stacked
    run axis is put on 'seeds' (`spmd_axis_name`). A batch size that does not divide the
    'data' axis still works (XLA pads the last shard), at the cost of the padding."""
    mesh = jax.sharding.get_abstract_mesh()
    if mesh.empty or DATA not in mesh.axis_names or dict(mesh.shape)[DATA] == 1:
        return batch

    def constrain(x):
        if getattr(x, "ndim", 0) == 0:  # scalars (e.g. a batch-wide weight) stay replicated
            return x
        return jax.lax.with_sharding_constraint(x, PartitionSpec(DATA))

    return jax.tree.map(constrain, batch)


def initialize_distributed(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
) -> None:
    """`jax.distributed.initialize` for a multi-host run; arguments default to what the
    cluster (SLURM, Open MPI, Kubernetes, Cloud TPU) tells JAX. Must run before any device is
    touched. Never called unless a command is given `--distributed`."""
    jax.distributed.initialize(
        coordinator_address=coordinator_address, num_processes=num_processes, process_id=process_id
    )


def add_device_arguments(parser: argparse.ArgumentParser) -> None:
    """--devices N|all (default 1: no mesh, exactly the single-device path) and --distributed."""
    parser.add_argument(
        "--devices", default="1", type=parse_devices_arg, metavar="N|all",
        help="devices to spread runs and batches over (default 1; 'all' = every visible device)",
    )
    parser.add_argument(
        "--distributed", action="store_true",
        help="call jax.distributed.initialize() first (multi-host; coordinator from the cluster env)",
    )


def parse_devices_arg(value: str) -> int | None:
    """argparse `type=`: like parse_devices, but reports bad values as argparse errors."""
    try:
        return parse_devices(value)
    except ConfigError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def mesh_from_flags(devices: int | None, runs: int, distributed: bool = False) -> Mesh | None:
    """What a command does with --devices/--distributed: None (no mesh, the default
    single-device path) when that selects one device on one host, else
    `make_mesh(devices, runs=runs)`."""
    if distributed:
        initialize_distributed()
    if len(_select_devices(devices)) == 1 and jax.process_count() == 1:
        return None
    return make_mesh(devices, runs=runs)


def describe(mesh: Mesh | None) -> str:
    """One line for logs: 'seeds=2 x data=2 over 4 gpu devices' or 'one device (no mesh)'."""
    if mesh is None:
        return "one device (no mesh)"
    axes = " x ".join(f"{k}={v}" for k, v in dict(mesh.shape).items())
    return f"{axes} over {mesh.size} {mesh.devices.flat[0].platform} devices"


# ----------------------------------------------------------------------------- check / benchmark

def synthetic_job(learner: str, batch_size: int, hidden: int, gru_layers: int = 1, num_cql_actions: int = 10,
                  seed: int = 0):
    """(cfg, init_fn, step_fn, data) of a real learner on random data of antmaze's sizes (ds=29,
    da=8, dz=8), with the learner's own make_step_fn, which passes its sampled batch through
    `shard_batch`. Nothing is downloaded."""
    import jax.numpy as jnp

    rng = np.random.default_rng(seed)
    ds, da, dz = 29, 8, 8
    if learner == "opal":
        from opal_jax.agents import opal
        from opal_jax.data.dataset import Dataset

        cfg = opal.OPALConfig(obs_dim=ds, act_dim=da, latent_dim=dz, hidden=hidden, gru_layers=gru_layers,
                              batch_size=batch_size)
        episodes = [{"observations": rng.normal(size=(200, ds)).astype(np.float32),
                     "actions": rng.uniform(-0.9, 0.9, size=(200, da)).astype(np.float32)} for _ in range(50)]
        data = Dataset.from_episodes(episodes).to_device(cfg.c)
        return cfg, (lambda key: opal.init(key, cfg)), opal.make_step_fn(cfg), data  # calls shard_batch
    if learner == "cql":
        from opal_jax.agents import cql
        from opal_jax.data.relabel import Transitions

        m = 10_000
        cfg = cql.CQLConfig(obs_dim=ds, action_dim=dz, batch_size=batch_size, num_cql_actions=num_cql_actions,
                            actor_hidden=(hidden,) * 3, critic_hidden=(hidden,) * 3)
        data = jax.tree.map(jnp.asarray, Transitions(
            observations=rng.normal(size=(m, ds)).astype(np.float32),
            actions=rng.uniform(-0.9, 0.9, size=(m, dz)).astype(np.float32),
            rewards=(rng.uniform(size=m) < 0.05).astype(np.float32),
            next_observations=rng.normal(size=(m, ds)).astype(np.float32),
            dones=(rng.uniform(size=m) < 0.01).astype(np.float32),
            discount_sum=np.ones(m, np.float32)))

        return cfg, cql.make_init_fn(cfg), cql.make_step_fn(cfg), data  # calls shard_batch
    raise ConfigError(f"--learner must be 'opal' or 'cql', got {learner!r}")


def main(argv: list[str] | None = None) -> int:
    """`python -m opal_jax.train.sharding`: train a real learner on random data on a mesh,
    print updates/s as JSON and, with --check, the largest difference to the same run on one
    device without a mesh."""
    import json

    from opal_jax.train.loop import TrainConfig, train

    p = argparse.ArgumentParser(prog="python -m opal_jax.train.sharding", description=main.__doc__)
    add_device_arguments(p)
    p.add_argument("--learner", default="opal", choices=["opal", "cql"])
    p.add_argument("--seeds", type=int, default=1, help="runs trained side by side (vmapped, 'seeds' axis)")
    p.add_argument("--steps", type=int, default=600, help="updates per run")
    p.add_argument("--log-every", type=int, default=200, help="updates per jitted chunk (first one = compile)")
    p.add_argument("--batch-size", type=int, default=None, help="default: 50 (opal), 256 (cql)")
    p.add_argument("--hidden", type=int, default=None, help="default: 200 (opal), 256 (cql)")
    p.add_argument("--gru-layers", type=int, default=4)
    p.add_argument("--force-mesh", action="store_true",
                   help="use a mesh even on one device (runs the sharded code path there)")
    p.add_argument("--check", action="store_true", help="also train without a mesh and compare")
    p.add_argument("--out", default=None, help="also write the JSON here")
    a = p.parse_args(argv)
    if a.steps < 2 * a.log_every:
        p.error("--steps must be >= 2 * --log-every (the first chunk compiles and is not timed)")
    if a.distributed:
        initialize_distributed()
    batch = a.batch_size or (50 if a.learner == "opal" else 256)
    hidden = a.hidden or (200 if a.learner == "opal" else 256)
    _, init_fn, step_fn, data = synthetic_job(a.learner, batch, hidden, a.gru_layers)
    mesh = make_mesh(a.devices, runs=a.seeds) if a.force_mesh else mesh_from_flags(a.devices, runs=a.seeds)
    cfg = TrainConfig(num_steps=a.steps, log_every=a.log_every, progress=False, desc=a.learner)
    seeds = list(range(a.seeds))
    res = train(init_fn, step_fn, data, cfg, seeds=seeds, mesh=mesh)
    out = {
        "learner": a.learner, "mesh": describe(mesh), "device_kind": jax.devices()[0].device_kind,
        "runs": a.seeds, "batch_size": batch, "hidden": hidden, "steps": a.steps,
        "updates_per_s_per_run": round(res.steps_per_second, 2),
        "updates_per_s_all_runs": round(res.steps_per_second * a.seeds, 2),
        "final_loss": [r.get("loss", r.get("critic_loss")) for r in res.history[-a.seeds:]],
    }
    if mesh is not None:
        out["state_sharding"] = str(jax.tree.leaves(res.state)[0].sharding.spec)
    if a.check:
        ref = train(init_fn, step_fn, data, cfg, seeds=seeds)
        diffs = [float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
                 for x, y in zip(jax.tree.leaves(res.state), jax.tree.leaves(ref.state), strict=True)
                 if np.issubdtype(np.asarray(x).dtype, np.floating)]
        out["max_abs_diff_vs_one_device"] = max(diffs)
        out["one_device_updates_per_s_per_run"] = round(ref.steps_per_second, 2)
    text = json.dumps(out)
    print(text)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
