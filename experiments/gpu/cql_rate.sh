#!/usr/bin/env bash
# One device call of the latent-CQL update rate (issue 5's docs/BENCHMARKS.md rows): antmaze
# sizes on random data, 1 and 8 vmapped seeds, and, with REF set, the same commands on another
# version of the package in the same call (the reference the rows are compared with):
#   git archive 793d4d6~1 opal_jax | tar -x -C .whl/ref    # here, before the call (mkdir -p first)
#   SEEDS="1 8" REF=.whl/ref bash experiments/gpu/cql_rate.sh     # on the device (carry=[".whl"])
# The first chunk compiles and is not timed. Rows land in $OUT/cql_seeds<S>.json and
# $OUT/ref_cql_seeds<S>.json; each run prints its JSON line too.
set -u
OUT=${OUT:-runs/gpu/out}
. experiments/gpu/setup.sh
ARGS="--learner cql --steps ${STEPS:-4000} --log-every ${LOG_EVERY:-1000}"
for S in ${SEEDS:-1 8}; do
  python3 -m opal_jax.train.sharding $ARGS --seeds "$S" --out "$OUT/cql_seeds$S.json" \
    || echo "cql_rate.sh: seeds $S failed"
  echo "[$(since) s] seeds $S"
done
if [ -n "${REF:-}" ]; then
  [ -d "$REF/opal_jax" ] || { echo "cql_rate.sh: REF=$REF has no opal_jax/"; exit 2; }
  for S in ${SEEDS:-1 8}; do
    (cd "$REF" && PYTHONPATH=/tmp/site:$PWD python3 -m opal_jax.train.sharding $ARGS --seeds "$S" \
      --out "$OUT/ref_cql_seeds$S.json") || echo "cql_rate.sh: reference, seeds $S failed"
    echo "[$(since) s] reference, seeds $S"
  done
fi
echo "call took $(since) s"
