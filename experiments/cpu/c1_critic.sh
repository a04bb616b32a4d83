#!/usr/bin/env bash
# CPU search for a c = 1 ablation (`cql_opal_c1`) whose critic stays inside the returns its
# reward allows (the antmaze-large and PointMaze-large c = 1 critics left them: docs/RESULTS.md,
# "Not yet measured"). PointMaze medium diverse, 100k transitions (seed 0), 2 seeds, the
# `pointmaze` presets otherwise (r - 1, Lagrange, max-target backup), NUM_UPDATES offline
# updates (default 12000), 100 evaluation episodes at the middle and the end:
#   bash experiments/cpu/c1_critic.sh              # ~6-8 min an arm on 2 cores
#   ARMS="preset nomax" bash experiments/cpu/c1_critic.sh
# Arms (each a --tag c1_<arm>; all but z2 share the preset arm's primitives):
#   preset  the preset as it is
#   nomax   --max-target-backup false (the TD target from one policy sample, not the max of 10)
#   z2      --latent-dim 2 (= PointMaze's action dim: no latent directions the data never uses)
#   w20     --lagrange false --cql-weight 20 (a fixed, 4x stronger CQL weight)
#   zs1     --z-scale 1 (the task policy bounded to [-1, 1]^8 instead of the data's 99.9 % quantile)
#   zsample --z-mode sample (relabel with z sampled from q(z|tau), not its mean: the directions the
#           encoder leaves at the prior carry the prior's spread in the data instead of ~0)
# Results: runs/c1/results/<env>/c1_<arm>.json (field critic_check: Q on the data against the
# return bounds); run dirs runs/c1/<env>/. At the end every arm found there is collected into
# results/<env>/c1ab/ (its JSON, its training CSV every 1k updates) with q_data.png, Q on the
# data's latents against updates for all arms (docs/RESULTS.md, PointMaze medium).
set -eu
PY=${PY:-.venv/bin/python}
ENV=${ENV:-pointmaze-medium-diverse}
D=data/$ENV-100000.hdf5
SEEDS=${SEEDS:-0,1}
N=${NUM_UPDATES:-12000}
[ -f "$D" ] || $PY -m opal_jax data generate --env $ENV --num-transitions 100000 --seed 0 --out "$D" --no-plot
run() { $PY -m opal_jax offline --env $ENV --dataset "$D" --method cql_opal_c1 --seeds "$SEEDS" --num-updates "$N" \
  --eval-every $((N / 2)) --results-dir runs/c1/results --run-dir runs/c1/$ENV --no-progress "$@"; }
P=runs/c1/$ENV/c1_preset/pretrain
for arm in ${ARMS:-preset nomax z2 w20 zs1 zsample}; do
  case $arm in
    preset) run --tag c1_preset ;;
    nomax) run --tag c1_nomax --max-target-backup false --primitives $P ;;
    z2) run --tag c1_z2 --latent-dim 2 ;;
    w20) run --tag c1_w20 --lagrange false --cql-weight 20 --primitives $P ;;
    zs1) run --tag c1_zs1 --z-scale 1 --primitives $P ;;
    zsample) run --tag c1_zsample --z-mode sample --primitives $P ;;
    *) echo "c1_critic.sh: unknown arm '$arm'"; exit 2 ;;
  esac
done
$PY - "$ENV" <<'PYEOF'
import glob, json, os, shutil, sys

import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from opal_jax.train.logging import thin_csv

env = sys.argv[1]
out = f"results/{env}/c1ab"
os.makedirs(out, exist_ok=True)
fig, ax = plt.subplots(figsize=(6.4, 4))
for path in sorted(glob.glob(f"runs/c1/results/{env}/c1_*.json")):
    tag = os.path.basename(path)[:-5]
    shutil.copy(path, out)
    keep = thin_csv(f"runs/c1/{env}/{tag}/offline/cql_opal_c1.csv", f"{out}/{tag}_train_every1k.csv", 1000)
    steps = sorted({int(r["step"]) for r in keep})
    q = np.array([[float(r["q_data"]) for r in keep if int(r["step"]) == s] for s in steps])
    line, = ax.plot(steps, q.mean(1), label=tag[3:] + f" ({100 * np.mean(json.load(open(path))['final_success']):.0f} %)")
    ax.fill_between(steps, q.min(1), q.max(1), color=line.get_color(), alpha=0.2)
ax.axhline(-100, color="k", ls="--", lw=1)
ax.text(0.99, -97, "lowest return of r - 1 (-100)", transform=ax.get_yaxis_transform(), ha="right", va="bottom",
        fontsize=8)
ax.set_xlabel("updates")
ax.set_ylabel("Q on the data's latents (mean, range of seeds)")
ax.set_title(f"c = 1 ablation, {env} (arm: final success)")
ax.legend(fontsize=8, loc="lower left")
fig.tight_layout()
fig.savefig(f"{out}/q_data.png", dpi=110)
print(f"collected into {out}")
PYEOF
