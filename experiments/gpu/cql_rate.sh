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
if [ -n "${REF:-}" ] && [ ! -d "$REF/opal_jax" ]; then echo "cql_rate.sh: REF=$REF has no opal_jax/"; exit 2; fi
. experiments/gpu/setup.sh
OUT=$(cd "$OUT" && pwd)  # absolute: the reference runs from its own directory
ARGS="--learner cql --steps ${STEPS:-4000} --log-every ${LOG_EVERY:-1000}"
# rates DIR PREFIX: every SEEDS row of the package in DIR, written to $OUT/<PREFIX>cql_seeds<S>.json
rates() {
  for S in ${SEEDS:-1 8}; do
    (cd "$1" && PYTHONPATH=/tmp/site:$PWD python3 -m opal_jax.train.sharding $ARGS --seeds "$S" \
      --out "$OUT/${2}cql_seeds$S.json") || echo "cql_rate.sh: ${2}seeds $S failed"
    echo "[$(since) s] ${2}seeds $S"
  done
}
rates . ""
[ -n "${REF:-}" ] && rates "$REF" ref_
echo "call took $(since) s"
