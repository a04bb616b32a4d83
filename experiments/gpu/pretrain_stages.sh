#!/usr/bin/env bash
# One device call: OPAL pretraining (paper-size nets, seed 0, batch 256) in stages, with the
# primitives of every stage kept and checked, to see how primitive quality grows with updates:
#   bash experiments/gpu/pretrain_stages.sh ENV "updates:seconds ..."
# e.g. "60000:110 130000:130 200000:130". Each stage resumes the same run (runs/gpu/<env>/<RUN_NAME>,
# orbax checkpoints) up to `updates` within `seconds`; then its primitives come back as
# $OUT/<RUN_NAME>_u<updates reached>.tgz (primitives/, the CSVs, summary.json) and are checked by `primitives check --prior-episodes 100`
# (10-step fidelity, and whole episodes driven by the prior alone: success, flipped; PRIOR_EPISODES
# of them, default 100; CHECK=0 skips the checks, to run them on another machine).
# PRETRAIN_INIT=DIR starts from saved primitives instead of random weights (a carried-in stage).
# PRETRAIN_ARGS: more `pretrain` flags, with RUN_NAME (default opal) naming the run and its
# stages, e.g. RUN_NAME=opal_cut PRETRAIN_ARGS="--cut-flips 20" (train without the flips).
# The medium dataset is regenerated unless data/<env>.hdf5 exists (it stays while the machine
# is warm, as do the checkpoints: repeating the call with larger stages continues the run).
# INTEGRATOR=RK4: data/<env>-RK4.hdf5, run dir runs/gpu/<env>-RK4/<RUN_NAME>, stages
# <RUN_NAME>_RK4_u<updates>, checked under RK4 (the integrator the data file records).
# Run from the repo root on the device machine (the `run` tool, carry=[".whl"]).
set -u
ENV=${1:-antmaze-medium-diverse}
STAGES=${2:-"60000:110 130000:130 200000:130"}
OUT=${OUT:-runs/gpu/out}
. experiments/gpu/physics.sh  # INTEGRATOR checked (Euler = unset), data_file, runs_dir
mkdir -p runs/gpu/stages
. experiments/gpu/setup.sh
DATA=$(data_file "$ENV")
ensure_data "$ENV"
echo "data ready after $(since) s"
RUN_NAME=${RUN_NAME:-opal}; RUN=$(runs_dir "$ENV")/$RUN_NAME  # INTEGRATOR=RK4: runs/gpu/<env>-RK4/...
for st in $STAGES; do
  n=${st%%:*}; t=${st##*:}
  python3 -m opal_jax pretrain --dataset "$DATA" --seeds 0 --paper --batch-size 256 \
    ${PRETRAIN_INIT:+--init-from "$PRETRAIN_INIT"} ${PRETRAIN_ARGS:-} --num-updates "$n" --time-limit "$t" --log-every 1000 \
    --eval-every 10000 --checkpoint-every 10000 --no-plots --no-progress --run-dir "$RUN" \
    >> "runs/gpu/logs/${ENV}_${RUN_NAME}_pretrain.log" 2>&1
  done_n=$(python3 -c "import json; print(json.load(open('$RUN/summary.json'))['steps_done'])" 2>/dev/null || echo x)
  NAME=${RUN_NAME}${INTEGRATOR:+_$INTEGRATOR}_u$done_n; S=runs/gpu/stages/$NAME; rm -rf "$S"; mkdir -p "$S"
  cp -r "$RUN/primitives/seed_0" "$S/primitives"; cp "$RUN"/*.csv "$RUN/summary.json" "$S/" 2>/dev/null
  echo "stage $n: reached $done_n updates after $(since) s"
  if [ "${CHECK:-1}" != 0 ]; then  # CHECK=0: no device time on the checks (run them elsewhere)
    python3 -m opal_jax primitives check --primitives "$S/primitives" --dataset "$DATA" --env "${ENV%-diverse}" \
      --prior-episodes "${PRIOR_EPISODES:-100}" --out "$S/fidelity_prior.json" > "$S/check.log" 2>&1
    tail -3 "$S/check.log"; echo "checked after $(since) s"
  fi
  tar czf "$OUT/$NAME.tgz" -C runs/gpu/stages "$NAME"  # one file a stage: $OUT keeps 8 files, 2 folders down
done
tar czf "$OUT/logs.tgz" runs/gpu/logs
echo "call took $(since) s"; du -sh "$OUT"
