#!/usr/bin/env bash
# One device call of few-shot imitation (issue 6), runs ONE AFTER ANOTHER:
#   bash experiments/gpu/imitation_antmaze.sh ENV PRIMITIVES "method:suffix:seconds[:extra,args] ..."
# method: bc_opal, bc or bc_pretrained; each run is `imitation --methods <method>` with 10 demos,
# seeds 0-3, 10k BC updates and 100 evaluation episodes per seed, written as
# runs/gpu/il/<ENV>/il_<method>_<suffix>.json. PRIMITIVES is the primitives folder bc_opal uses
# (from pretrain_stages.sh on the same warm machine, e.g. runs/gpu/stages/opal_u163000/primitives,
# or carried in); any word when the plan has no bc_opal. seconds: the run's timeout (`imitation`
# has no time limit of its own). A run cut off writes no results but keeps its demos and its
# checkpoints (runs/imitation, every 1 000 updates of each phase): the same plan again on the warm
# machine resumes it there, on the same demos. Runs of a call with the same demo settings (all
# but --demo-extend in the plan below) share one collection of demos (runs/imitation/<ENV>/demos;
# before 2026-12-25's checkpointing each run drew its own). An optional 4th field is more
# `imitation` arguments, commas for spaces, e.g. "bc_opal:best:120:--task-init,prior,--replan-every,1"
# or "bc_pretrained:pre:85:--pretrain-bc-steps,20000". A run whose timeout no longer fits in
# CALL_BUDGET (default 575 s from the call's start) is skipped. The dataset (bc_pretrained's
# undirected data; the runs' physics, from the integrator it records) is regenerated unless
# data/<ENV>.hdf5 is there (it stays while the machine is warm).
# The 2026-12-25 calls (docs/RESULTS.md), after `CHECK=0 bash experiments/gpu/pretrain_stages.sh
# antmaze-medium-diverse "175000:315"`:
#   bash experiments/gpu/imitation_antmaze.sh antmaze-medium-diverse runs/gpu/stages/opal_u163000/primitives \
#     "bc_opal:gbest:105:--task-init,prior,--replan-every,1,--demo-extend,10,--finetune-steps,2000 \
#      bc_opal:gpaper:105:--finetune-steps,2000 bc:gdemos:90 bc_pretrained:gpre:85:--pretrain-bc-steps,20000"
# Results and logs come back as $OUT/il.tgz, after every run (a cut-off call keeps the finished
# ones). Run from the repo root (the `run` tool, carry=[".whl"] plus the primitives if carried in).
set -u
ENV=${1:?env, e.g. antmaze-medium-diverse}
PRIM=${2:?primitives dir (any word without bc_opal)}
PLAN=${3:?plan, e.g. "bc_opal:paper:105:--finetune-steps,2000 bc:demos:90"}
OUT=${OUT:-runs/gpu/out}
BUDGET=${CALL_BUDGET:-575}
. experiments/gpu/physics.sh  # INTEGRATOR checked (Euler = unset), data_file
for job in $PLAN; do  # before any device time goes
  IFS=: read -r methods suffix t extra <<< "$job"
  case $methods in
    bc_opal) [ -d "$PRIM" ] || { echo "imitation_antmaze.sh: '$job' needs primitives: $PRIM is not a folder"; exit 2; };;
    bc | bc_pretrained) ;;
    *) echo "imitation_antmaze.sh: '$job': give bc_opal, bc or bc_pretrained, one method a run"; exit 2;;
  esac
  [[ $suffix =~ ^[A-Za-z0-9_]+$ ]] || { echo "imitation_antmaze.sh: '$job': the suffix must be letters, digits or _"; exit 2; }
  [[ $t =~ ^[0-9]+$ ]] && [ "$t" -gt 0 ] || { echo "imitation_antmaze.sh: '$job': give the run's seconds"; exit 2; }
done
. experiments/gpu/setup.sh
DATA=$(data_file "$ENV"); ensure_data "$ENV"; echo "data ready after $(since) s"
mkdir -p runs/gpu/il
for job in $PLAN; do
  IFS=: read -r methods suffix t extra <<< "$job"
  [ "$(since)" -le $(( BUDGET - t )) ] || { echo "$methods $suffix: ${t} s do not fit in what is left of CALL_BUDGET=$BUDGET: skipped"; continue; }
  prim=(); [ "$methods" != bc_opal ] || prim=(--primitives "$PRIM")
  log=runs/gpu/logs/il_${ENV}_${methods}_$suffix.log
  timeout "$t" python3 -m opal_jax imitation --env "$ENV" --num-demos 10 --seeds 0,1,2,3 --methods "$methods" \
    "${prim[@]}" --dataset "$DATA" --bc-steps 10000 --eval-episodes 100 --out runs/gpu/il --tag-suffix "_$suffix" \
    ${extra//,/ } --no-progress >> "$log" 2>&1
  echo "$ENV $methods $suffix: rc $? after $(since) s"; grep -vE "warp|^\s*$" "$log" | tail -2
  tar czf "$OUT/il.tgz" runs/gpu/il runs/gpu/logs
done
echo "call took $(since) s"; ls -la "$OUT"
