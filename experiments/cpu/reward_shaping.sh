#!/usr/bin/env bash
# CPU ablation of the per-step reward shaping r' = scale * r + shift of CQL+OPAL and flat CQL on
# the demo's data (PointMaze umaze diverse, 20k transitions, seed 0), 6 seeds, the `pointmaze`
# presets otherwise (4k offline updates, evaluations at 2k and 4k, 100 episodes per seed):
#   bash experiments/cpu/reward_shaping.sh            # ~32 min on 2 cores
#   ENV=pointmaze-medium-diverse bash experiments/cpu/reward_shaping.sh   # another maze; with 20k
#     transitions (45 episodes, 25 reward steps) the 10 r - 5 and 4 r - 2 CQL+OPAL arms both gave
#     0 % on all 6 seeds (2026-12-16): too little data there to tell the shapings apart
# The CQL+OPAL arms share one pretraining run (one set of primitives per seed, the first arm's),
# so they differ only in the shaping. Results: results/<env>/shaping_*.json
# (docs/RESULTS.md, "Reward shaping"). Run dirs: runs/shaping/<env>/.
set -eu
PY=${PY:-.venv/bin/python}
ENV=${ENV:-pointmaze-umaze-diverse}
D=data/$ENV-20000.hdf5
SEEDS=${SEEDS:-0,1,2,3,4,5}
[ -f "$D" ] || $PY -m opal_jax data generate --env $ENV --num-transitions 20000 --seed 0 --out "$D" --no-plot
run() { $PY -m opal_jax offline --env $ENV --dataset "$D" --seeds "$SEEDS" --results-dir results --run-dir runs/shaping/$ENV \
  --no-progress "$@"; }
P=runs/shaping/$ENV/shaping_cql_opal_r10/pretrain
run --method cql_opal --tag shaping_cql_opal_r10 --reward-scale 10 --reward-shift -5
run --method cql_opal --tag shaping_cql_opal_r4 --reward-scale 4 --reward-shift -2 --primitives $P
run --method cql_opal --tag shaping_cql_opal_r1 --reward-scale 1 --reward-shift -1 --primitives $P
run --method cql --tag shaping_cql_r10 --reward-scale 10 --reward-shift -5
run --method cql --tag shaping_cql_r4 --reward-scale 4 --reward-shift -2
run --method cql --tag shaping_cql_r1 --reward-scale 1 --reward-shift -1
