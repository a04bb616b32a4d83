#!/usr/bin/env bash
# One device call of online RL on antmaze-medium (issue 6), runs ONE AFTER ANOTHER:
#   bash experiments/gpu/online_antmaze.sh PRIMITIVES "methods:reward:seconds[:extra,args] ..."
# e.g. PRIMITIVES=runs/gpu/antmaze-medium-diverse/opal/primitives/seed_0 (from offline_antmaze.sh
# PRETRAIN=... on the same warm machine, or carried in), plan "sac_opal:sparse:230 sac_opal:dense:230".
# Each run is `online --time-limit <seconds>`: it stops in time, evaluates and writes its results
# with the env steps reached, and checkpoints under runs/online/ (replay buffer included, ~1 GB
# for 4 seeds: it cannot travel back), so the same plan again on a warm machine resumes each run.
# sac_bc needs the dataset (regenerated here unless data/ has it); sac reads none (PRIMITIVES is
# then unused: any word).
# An optional 4th field is more `online` arguments, commas for spaces, e.g.
# "sac_opal:sparse:230:--kl-weight,0.001,--eval-sampled,--tag,kl0.001" (give a --tag, so the
# run does not overwrite the default-settings results). Commas become spaces, so a list-valued
# flag cannot go there: SEEDS=4,5,6,7 picks the seeds (default 0,1,2,3).
# Results and logs come back as $OUT/online.tgz (each run appends to its log, so a resumed run keeps the earlier call's lines). Run from the repo root (the `run` tool,
# carry=[".whl"] plus the primitives if they are carried in).
set -u
PRIM=${1:?primitives dir (any word when no job is sac_opal)}
PLAN=${2:?plan, e.g. "sac_opal:sparse:230 sac_opal:dense:230"}
SEEDS=${SEEDS:-0,1,2,3}
OUT=${OUT:-runs/gpu/out}
. experiments/gpu/physics.sh  # INTEGRATOR checked (Euler = unset), data_file
for job in $PLAN; do  # before any device time goes
  IFS=: read -r methods reward t extra <<< "$job"
  case $methods in
    sac_opal) [ -f "$PRIM/config.json" ] \
      || { echo "online_antmaze.sh: '$job' needs saved primitives: $PRIM has no config.json"; exit 2; };;
    sac | sac_bc) ;;
    *) echo "online_antmaze.sh: '$job': give sac_opal, sac or sac_bc, one method a run"; exit 2;;
  esac
  [[ $reward =~ ^(sparse|dense)$ ]] || { echo "online_antmaze.sh: '$job': the reward is sparse or dense"; exit 2; }
  [[ $t =~ ^[0-9]+$ ]] && [ "$t" -gt 0 ] || { echo "online_antmaze.sh: '$job': give the run's seconds"; exit 2; }
  [ -z "${INTEGRATOR:-}" ] || [[ $job == *--tag,* ]] \
    || { echo "online_antmaze.sh: with INTEGRATOR=$INTEGRATOR give '$job' a --tag (4th field): its results would share a file with the Euler runs"; exit 2; }
done
mkdir -p runs/gpu/results
. experiments/gpu/setup.sh
ENV=antmaze-medium-diverse; DATA=$(data_file "$ENV")
# INTEGRATOR=RK4: D4RL's integrator (data/<env>-RK4.hdf5 and every rollout); each job needs a --tag
COMMON="--env antmaze-medium --seeds $SEEDS --evals 5 --eval-episodes 100 --out runs/gpu/results --no-progress
  --dataset $DATA ${INTEGRATOR:+--integrator $INTEGRATOR}"
for job in $PLAN; do
  IFS=: read -r methods reward t extra <<< "$job"
  extra=${extra//,/ }; tag=$(sed -n 's/.*--tag \([^ ]*\).*/_\1/p' <<< "$extra")
  case $methods in
    sac_opal) U=256; ARGS="--primitives $PRIM --env-steps ${OPAL_STEPS:-2500000} --num-envs 1024 --learning-starts 20000";;
    sac) U=16; ARGS="--env-steps ${FLAT_STEPS:-2500000} --num-envs 1024";;  # reads no dataset
    *) ensure_data "$ENV"; U=16
       ARGS="--dataset $DATA --env-steps ${FLAT_STEPS:-2500000} --num-envs 1024";;
  esac
  # the default updates per loop step, unless the job gives its own (the recorded command then has one)
  [[ " $extra " == *" --updates-per-step "* ]] || ARGS="$ARGS --updates-per-step $U"
  timeout $(( t + 120 )) python3 -m opal_jax online $COMMON --reward "$reward" --methods "$methods" $ARGS \
    --time-limit "$t" $extra >> "runs/gpu/logs/online_${methods//,/_}_$reward$tag.log" 2>&1
  grep -vE "warp|^\s*$" "runs/gpu/logs/online_${methods//,/_}_$reward$tag.log" | tail -4
  echo "after $(since) s"
  tar czf "$OUT/online.tgz" runs/gpu/results runs/gpu/logs  # after every run: a cut-off call keeps the finished ones
done
echo "call took $(since) s"; ls -la "$OUT"
