#!/usr/bin/env bash
# One device call of the offline-RL row of one antmaze dataset (issue 5):
#   bash experiments/gpu/offline_antmaze.sh ENV "method:seconds ..."
# Generates the 1e6-transition dataset unless data/<env>.hdf5 exists (it stays there while the
# machine is warm), then runs the methods ONE AFTER ANOTHER, each `offline` call with
# --time-limit <seconds>; repeating the call on a warm machine resumes every phase from the
# checkpoints under runs/gpu/<env> (OPAL pretraining and fine-tuning are not redone).
# Do not start the methods side by side: with five processes sharing one H100 an evaluation took
# 209 s instead of 9 s (2026-12-13, docs/BENCHMARKS.md).
# PRETRAIN=SECONDS:UPDATES first pretrains OPAL in its own time-limited run (runs/gpu/<env>/opal,
# paper-size nets, batch 256; skipped once its summary.json exists) and hands it to cql_opal with
# --primitives, so pretraining is not capped by the preset's 20k updates. PRETRAIN_SEEDS (default
# 0,1,2,3: one set of primitives per seed) = 0 trains one set, shared by the 4 CQL seeds: the
# vmapped seeds cost about their number in update rate, so one set gets ~4x the updates.
# Results, logs and the training CSVs come back as tarballs in $OUT (seed 0's primitives too,
# ~10 MB). PRETRAIN_INIT=DIR starts that pretraining from saved primitives (carried in: an earlier
# call's primitives_seed0.tgz, unpacked) instead of random weights. PRETRAIN_CKPT: checkpoint
# interval of that run (25000 updates). PRETRAIN_ARGS: more `pretrain` flags (e.g. "--decoder-layers 3
# --decoder-hidden 256"), with PRETRAIN_NAME (default opal) naming its run dir, runs/gpu/<env>/<NAME>,
# so other primitives never resume the default run. A PLAN item TAG=METHOD:SECONDS runs METHOD with
# `--tag TAG` and the extra flags in $ARGS_TAG (results/<env>/TAG.json, run dir runs/gpu/<env>/TAG),
# e.g. ARGS_cql_opal_r1="--reward-scale 1 --reward-shift -1" and "cql_opal_r1=cql_opal:300".
# With --sweep NAME=V1,V2 in $ARGS_TAG the item trains every value with the 4 seeds in one jit
# and writes TAG_<NAME><value>.json per value (EVAL_AGAIN reads its step from those).
# PRIMITIVES=DIR instead of PRETRAIN hands saved primitives (one set, a primitives/seed_<i> folder
# carried in, e.g. under .whl/) to cql_opal as they are: no pretraining, so two calls' arms
# share one set.
# INTEGRATOR=RK4 collects and evaluates with D4RL's integrator instead of ours (Euler): data in
# data/<env>-RK4.hdf5, run dirs under runs/gpu/<env>-RK4, and every PLAN item needs a TAG
# (INTEGRATOR=Euler is the default, as if unset; experiments/gpu/physics.sh).
# EVAL_AGAIN="FLAGS" (e.g. "--eval-policy sample"): after the plan, each item's latest checkpoint is
# evaluated again with those `offline` flags, into runs/gpu/results_again (nothing is trained;
# ~1 min an item, mostly loading, relabelling and compiling): keep time for it out of CALL_BUDGET.
# With --eval-replan in it, only the latent methods (cql_opal, cql_opal_c1) are evaluated again.
# A PLAN item METHOD:0 trains nothing in this call; it is there for EVAL_AGAIN, which evaluates its
# latest checkpoint (saves the ~40 s of loading and compiling that a short resume would cost).
# A PLAN item METHOD:rest gets what is left of CALL_BUDGET (seconds, counted from the call's
# start, data and pretraining included, less 70 s of margin): so one call can generate data,
# pretrain and train for as long as the call allows, e.g. with `timeout 588` around it,
# CALL_BUDGET=588 ... "cql_opal_rk4=cql_opal:rest". Only the last item may take `rest`.
# EVAL_EVERY (default 50000 updates) spaces the 100-episode evaluations; RK4 steps cost ~4x Euler's
# (CPU, docs/notes/ant.md), so under RK4 an evaluation takes a larger share of a time-limited call.
# Run from the repo root on the device machine (the `run`
# tool, carry=[".whl"]).
set -u
ENV=${1:-antmaze-medium-diverse}
PLAN=${2-"cql_opal:240 iql:90 cql:90 cql_opal_c1:60 bc:40"}  # "" = data (+ PRETRAIN) only
OUT=${OUT:-runs/gpu/out}
. experiments/gpu/physics.sh  # INTEGRATOR checked (Euler = unset), data_file, runs_dir
read -ra items <<< "$PLAN"; n=${#items[@]}; i=0; plan=()
for mt in $PLAN; do  # a TAG=METHOD tag names $ARGS_TAG: check them all before any device time goes
  m=${mt%%:*}; [ "${m#*=}" = "$m" ] || [[ ${m%%=*} =~ ^[A-Za-z_][A-Za-z0-9_]*$ ]] \
    || { echo "offline_antmaze.sh: tag '${m%%=*}' must be a shell name (letters, digits, _)"; exit 2; }
  t=${mt##*:}; [[ $t =~ ^[0-9]+$ ]] || { [ "$t" = rest ] && [[ ${CALL_BUDGET:-} =~ ^[0-9]+$ ]]; } \
    || { echo "offline_antmaze.sh: '$mt': give seconds, or 'rest' with CALL_BUDGET=<seconds of the call> set"; exit 2; }
  [ "$t" = rest ] || t=$((10#$t))  # seconds as a number: 00 and 060 are 0 and 60
  i=$((i + 1)); [ "$t" != rest ] || [ "$i" = "$n" ] \
    || { echo "offline_antmaze.sh: '$mt': only the last item may take 'rest' (what it leaves is nothing)"; exit 2; }
  [ "$t" != 0 ] || [ -n "${EVAL_AGAIN:-}" ] \
    || { echo "offline_antmaze.sh: '$mt': 0 s trains nothing; it is for EVAL_AGAIN, which is not set"; exit 2; }
  [ -z "${INTEGRATOR:-}" ] || [ "${m#*=}" != "$m" ] \
    || { echo "offline_antmaze.sh: with INTEGRATOR=$INTEGRATOR give every item a tag (e.g. cql_opal_rk4=cql_opal:300): '$m' would share its results file with the Euler runs"; exit 2; }
  plan+=("${mt%:*}:$t")
done
PLAN="${plan[*]:-}"  # checked, with each item's seconds as a number
if [ -n "${PRIMITIVES:-}" ]; then  # also before any device time goes
  [ -z "${PRETRAIN:-}" ] || { echo "offline_antmaze.sh: set PRETRAIN or PRIMITIVES, not both"; exit 2; }
  [ -f "$PRIMITIVES/config.json" ] || { echo "offline_antmaze.sh: PRIMITIVES=$PRIMITIVES has no config.json"; exit 2; }
fi
. experiments/gpu/setup.sh
DATA=$(data_file "$ENV")
ensure_data "$ENV"
echo "data ready after $(since) s"
RUNS=$(runs_dir "$ENV")
OPAL_DIR=$RUNS/${PRETRAIN_NAME:-opal}; PRIM_ARGS=""
if [ -n "${PRIMITIVES:-}" ]; then
  PRIM_ARGS="--primitives $PRIMITIVES"
elif [ -n "${PRETRAIN:-}" ]; then
  PSEEDS=${PRETRAIN_SEEDS:-0,1,2,3}
  [ -f "$OPAL_DIR/summary.json" ] || python3 -m opal_jax pretrain --dataset "$DATA" --seeds "$PSEEDS" --paper \
    --batch-size 256 ${PRETRAIN_INIT:+--init-from "$PRETRAIN_INIT"} ${PRETRAIN_ARGS:-} --num-updates "${PRETRAIN##*:}" --time-limit "${PRETRAIN%%:*}" --log-every 1000 \
    --eval-every 10000 --checkpoint-every ${PRETRAIN_CKPT:-25000} --no-plots --no-progress --run-dir "$OPAL_DIR" \
    > "runs/gpu/logs/${RUNS##*/}_${OPAL_DIR##*/}_pretrain.log" 2>&1
  tail -5 "runs/gpu/logs/${RUNS##*/}_${OPAL_DIR##*/}_pretrain.log"; cat "$OPAL_DIR/summary.json" | head -4
  PRIM_ARGS="--primitives $OPAL_DIR"; [ "$PSEEDS" = 0 ] && PRIM_ARGS="--primitives $OPAL_DIR/primitives/seed_0"
  tar czf "$OUT/primitives_seed0.tgz" "$OPAL_DIR/primitives/seed_0" "$OPAL_DIR"/*.csv "$OPAL_DIR"/*.json
fi
echo "primitives ready after $(since) s"
plan_item() {  # a PLAN item -> m (method), tag, X (its --tag and $ARGS_<TAG>), and OFFLINE: the
  local P=""    # `offline` flags every call of the item shares
  m=${1%%:*}; tag=$m; X=""
  if [ "${m#*=}" != "$m" ]; then  # TAG=METHOD: a variant with its own results file, flags from $ARGS_<TAG>
    tag=${m%%=*}; m=${m#*=}; local V="ARGS_$tag"; X="--tag $tag ${!V:-}"
  fi
  case $m in cql_opal) P=$PRIM_ARGS;; esac
  OFFLINE=(--env "$ENV" --dataset "$DATA" --method "$m" --seeds 0,1,2,3 $P $X --run-dir "$RUNS" --no-progress)
}
for mt in $PLAN; do
  plan_item "$mt"; t=${mt##*:}
  if [ "$t" = rest ]; then  # what is left of CALL_BUDGET, less 70 s for the kill margin and the tarballs
    t=$(( CALL_BUDGET - $(since) - 70 ))
    [ "$t" -ge 60 ] || { echo "[$(since) s] $tag: only $t s left of CALL_BUDGET=$CALL_BUDGET; not started"; continue; }
  fi
  [ "$t" != 0 ] || { echo "[$(since) s] $tag: 0 s, not trained in this call (EVAL_AGAIN only)"; continue; }
  case $m in bc) N=100000;; *) N=1000000;; esac
  echo "[$(since) s] $tag: offline --method $m $X (limit $t s)"
  timeout $(( t + 60 )) python3 -m opal_jax offline "${OFFLINE[@]}" --num-updates $N --eval-every ${EVAL_EVERY:-50000} \
    --time-limit "$t" --results-dir runs/gpu/results >> "runs/gpu/logs/${ENV}_$tag.log" 2>&1
  grep -E "^\[" "runs/gpu/logs/${ENV}_$tag.log" | tail -3
done
if [ -n "${EVAL_AGAIN:-}" ]; then  # each item's latest checkpoint evaluated again with these flags
  for mt in $PLAN; do
    plan_item "$mt"
    case " $EVAL_AGAIN " in *" --eval-replan "*|*" --eval-replan="*)  # re-picks latents: flat methods have none
      case $m in cql_opal*) ;; *) echo "[$(since) s] $tag: --eval-replan picks latents, $m has none: not evaluated again"; continue;; esac;;
    esac
    # updates_done of $tag.json, or of a --sweep item's first file (<tag>_<NAME><value>.json)
    n=$(python3 -c "
import glob, json, os
d, t = 'runs/gpu/results/$ENV', '$tag'
for p in [f'{d}/{t}.json'] + sorted(glob.glob(f'{d}/{t}_*.json')):
    r = json.load(open(p)) if os.path.exists(p) else {}
    if r.get('tag') == t or r.get('sweep', {}).get('run_dir_tag') == t:
        print(r['updates_done'])
        break
else:
    raise SystemExit(1)" 2>/dev/null) \
      || { echo "$tag: no results to evaluate again"; continue; }
    echo "[$(since) s] $tag: its step $n evaluated again with $EVAL_AGAIN"
    python3 -m opal_jax offline "${OFFLINE[@]}" --num-updates "$n" --eval-every ${EVAL_EVERY:-50000} $EVAL_AGAIN \
      --results-dir runs/gpu/results_again >> "runs/gpu/logs/${ENV}_${tag}_again.log" 2>&1
    grep -E "^\[offline\] $ENV" "runs/gpu/logs/${ENV}_${tag}_again.log" | tail -1
  done
fi
tar czf "$OUT/results.tgz" runs/gpu/results* runs/gpu/logs
find "$RUNS" -name "*.csv" -print0 | tar czf "$OUT/csv.tgz" --null -T -
P=$RUNS/cql_opal/pretrain/primitives/seed_0
[ -d "$P" ] && [ ! -f "$OUT/primitives_seed0.tgz" ] && tar czf "$OUT/primitives_seed0.tgz" "$P"
echo "call took $(since) s"; ls -la "$OUT"
