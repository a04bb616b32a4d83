#!/usr/bin/env bash
# One device call after offline_antmaze.sh medium (same warm machine: data/ and runs/gpu/ kept;
# else it regenerates the data and pretrains nothing: online then needs --primitives):
#   bash experiments/gpu/extras_medium.sh BUDGET_S
# 1. speed, alone on the card: MJX env steps/s (PointMaze, AntMaze medium; 1/256/4096 envs, next
#    to CPU MuJoCo), the ant controller + planner on umaze/medium/large, the sharded code path
#    on one GPU (issue 7), latent CQL with 1 and 8 vmapped seeds (issue 5);
# 2. online RL on antmaze-medium (issue 6), one run after another (processes sharing the card
#    slow each other down far more than they gain: docs/BENCHMARKS.md).
set -u
BUDGET=${1:-480}
OUT=${OUT:-runs/gpu/out}
T0=$(date +%s)
mkdir -p "$OUT" data runs/gpu/logs runs/gpu/bench runs/gpu/results
. experiments/gpu/setup.sh
export PYTHONUNBUFFERED=1
B=runs/gpu/bench
python3 -m benchmarks.envs_bench --envs pointmaze-medium antmaze-medium --out $B/envs.json 2>&1 | grep -v warp
python3 -m opal_jax expert --eval-only --eval-maze umaze,medium,large --eval-episodes 128 --out $B 2>&1 | grep -v warp
for s in 1 8; do python3 -m opal_jax.train.sharding --learner cql --seeds $s --steps 4000 --log-every 1000 \
  --out $B/cql_seeds$s.json 2>&1 | grep -v warp; done
python3 -m opal_jax.train.sharding --learner opal --devices 1 --force-mesh --seeds 4 --steps 1000 --log-every 250 \
  --check --out $B/opal_mesh1.json 2>&1 | grep -v warp
python3 -m opal_jax.train.sharding --learner cql --devices 1 --force-mesh --seeds 4 --steps 2000 --log-every 500 \
  --check --out $B/cql_mesh1.json 2>&1 | grep -v warp
echo "benchmarks done after $(( $(date +%s) - T0 )) s"
ENV=antmaze-medium-diverse; DATA=data/$ENV.hdf5; PRIM=runs/gpu/$ENV/cql_opal/pretrain/primitives/seed_0
[ -f "$DATA" ] || python3 -m opal_jax data generate --env $ENV --seed 0 --out "$DATA" 2>&1 | tail -2
LEFT=$(( (BUDGET - ($(date +%s) - T0) - 20) / 3 ))  # seconds per online run
COMMON="--env antmaze-medium --seeds 0,1,2,3 --dataset $DATA --evals 4 --eval-episodes 100 --out runs/gpu/results --no-progress"
if [ -f "$PRIM/config.json" ]; then
  for r in sparse dense; do
    timeout $LEFT python3 -m opal_jax online $COMMON --reward $r --methods sac_opal --primitives "$PRIM" \
      --env-steps ${OPAL_STEPS:-2500000} --num-envs 1024 --updates-per-step 64 --learning-starts 20000 \
      > runs/gpu/logs/online_sac_opal_$r.log 2>&1
  done
fi
timeout $LEFT python3 -m opal_jax online $COMMON --reward sparse --methods sac,sac_bc --env-steps ${FLAT_STEPS:-1000000} \
  --num-envs 1024 --updates-per-step 8 > runs/gpu/logs/online_flat_sparse.log 2>&1
for f in runs/gpu/logs/online_*.log; do echo "== $f"; grep -vE "warp|^\s*$" "$f" | tail -6; done
tar czf "$OUT/extras.tgz" runs/gpu/bench runs/gpu/results runs/gpu/logs
echo "call took $(( $(date +%s) - T0 )) s"; ls -la "$OUT"
