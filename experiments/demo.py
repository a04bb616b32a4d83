"""`python -m opal_jax demo` (`make demo`): the whole OPAL pipeline on the CPU default.

1. generate a PointMaze umaze "diverse" dataset (D4RL recipe, MJX; cached under data/),
2. CQL+OPAL: pretrain OPAL, relabel, fine-tune the primitive policy, CQL over latents,
3. flat CQL on the same data,
4. evaluate both under the D4RL protocol (100 episodes per seed) and print the table, with the
   committed results of the same commands (results/<env>/) beside it.

Results go to runs/demo/results/<env>/<method>.json (`--results-dir results` replaces the
committed files instead), checkpoints and logs to runs/demo/.

Every phase shows a progress bar; settings are the `pointmaze` presets of
experiments/configs/offline.py (small networks, a few thousand updates), sized to finish in a
few minutes on 2 CPU cores. `--quick` shrinks everything further (a smoke run).
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m opal_jax demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="pointmaze-umaze-diverse", help="environment (default: %(default)s)")
    p.add_argument("--seeds", default="0,1", help="seeds, comma-separated (default: %(default)s)")
    p.add_argument("--num-transitions", type=int, default=None, help="default: the preset (20000)")
    p.add_argument("--dataset", default=None, help="use this file instead of generating/caching one")
    p.add_argument("--results-dir", default=os.path.join("runs", "demo", "results"),
                   help="where <env>/<method>.json go (default: %(default)s; `results` rewrites the committed files)")
    p.add_argument("--run-dir", default=os.path.join("runs", "demo"), help="checkpoints and logs (default: %(default)s)")
    p.add_argument("--methods", default="cql_opal,cql", help="comma-separated offline methods (default: %(default)s)")
    p.add_argument("--quick", action="store_true", help="tiny step counts (a smoke run, not a result)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = p.parse_args(list(sys.argv[1:] if argv is None else argv))

    from experiments import offline, table
    from experiments.configs.offline import preset
    from opal_jax.envs.registry import parse_name

    t0 = time.time()
    spec = parse_name(args.env)
    n = args.num_transitions or preset(args.env, "cql")["num_transitions"]
    if args.quick:
        n = args.num_transitions or 4000
    dataset = args.dataset or os.path.join("data", f"{spec.dataset_name}-{n}.hdf5")
    if not os.path.exists(dataset):
        from opal_jax.data.writers import write_d4rl
        from opal_jax.envs.datagen import collect

        print(f"[demo] generating {n} transitions of {spec.dataset_name} -> {dataset}")
        ds, meta = collect(args.env, n, 0, progress=not args.no_progress)
        os.makedirs(os.path.dirname(os.path.abspath(dataset)), exist_ok=True)
        write_d4rl(ds, dataset, metadata=meta)

    quick = ["--pretrain-updates", "100", "--finetune-updates", "50", "--num-updates", "100",
             "--eval-every", "100", "--eval-episodes", "10", "--log-every", "50", "--c", "5"] if args.quick else []
    for method in args.methods.split(","):
        argv_m = ["--env", args.env, "--method", method, "--seeds", args.seeds, "--dataset", dataset,
                  "--results-dir", args.results_dir, "--run-dir", args.run_dir, *quick]
        if args.no_progress:
            argv_m.append("--no-progress")
        print(f"[demo] python -m opal_jax offline {' '.join(argv_m)}")
        offline.run(offline.parse_args(argv_m), argv_m)
    print()
    print(table.render(args.results_dir, with_details=False))
    ref = [] if args.quick else committed_reference(spec.dataset_name, args.methods.split(","), args.results_dir)
    if ref:
        print("\n[demo] the committed results of these commands, for comparison (MJX rollouts are not bit-identical "
              "across machines, and 2-seed figures move with them: docs/RESULTS.md, PointMaze umaze):")
        print("\n".join(ref))
    print(f"\n[demo] done in {time.time() - t0:.0f} s")
    return 0


def committed_reference(dataset_name: str, methods: list[str], results_dir: str, committed: str = "results") -> list[str]:
    """One line per method whose committed results/<env>/<method>.json ran on the same seeds and
    dataset file as this run's <results_dir>/<env>/<method>.json (and a results dir other than
    the committed one): its success per seed and mean +- std, device and date."""
    import json

    import numpy as np

    from experiments import table

    if os.path.abspath(results_dir) == os.path.abspath(committed):
        return []
    lines = []
    for method in methods:
        path = os.path.join(committed, dataset_name, f"{method}.json")
        mine = os.path.join(results_dir, dataset_name, f"{method}.json")
        if os.path.exists(path) and os.path.exists(mine):
            with open(path) as f:
                r = json.load(f)
            with open(mine) as f:
                m = json.load(f)
            if (r.get("seeds"), r.get("data")) != (m.get("seeds"), m.get("data")):
                continue  # other seeds or data: not the same command
            success = 100 * np.asarray(table.seed_success(r), float)
            lines.append(f"  {path}: {success.mean():.1f} +- {success.std():.1f} % over {success.size} seeds "
                         f"({', '.join(f'{x:.0f}' for x in success)}; {r.get('device', '?')}, {r.get('date', '?')})")
    return lines


if __name__ == "__main__":
    sys.exit(main())
