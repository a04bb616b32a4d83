#!/usr/bin/env bash
# One GPU call: train the ant goal-reaching controller with PPO on MJX, evaluate it with the
# planner in the medium maze, then (time permitting) measure AntMaze env steps/s.
# Run from the repo root on the device machine (the `run` tool, carry=[".whl"]); writes $OUT.
#   bash experiments/gpu/ant_expert.sh [TRAIN_SECONDS] [extra expert flags...]
set -u
OUT=${OUT:-runs/gpu}
TRAIN_SECONDS=${1:-270}; shift || true
. experiments/gpu/setup.sh
python3 -m opal_jax expert --train-seconds "$TRAIN_SECONDS" --out "$OUT/expert" \
  --weights "$OUT/ant_controller.msgpack" --results "$OUT/ant_controller.json" "$@" 2>&1 | tee "$OUT/expert.log"
# env steps/s of the medium AntMaze (zero actions, no policy), while the call has time left
BENCH_SECONDS=${BENCH_SECONDS:-90}
[ "$BENCH_SECONDS" -gt 0 ] && timeout "$BENCH_SECONDS" python3 - "$OUT/bench.json" <<'PY' 2>&1 | tee "$OUT/bench.log"
import json, sys, time
import jax, jax.numpy as jnp
from opal_jax.envs.antmaze import AntMaze
from opal_jax.envs.core import VmapWrapper
res = {"device": str(jax.devices()[0].device_kind)}
for n in (4096, 256, 1):
    env = VmapWrapper(AntMaze("medium", terminate_on_success=False), n)
    s = jax.jit(env.reset)(jax.random.PRNGKey(0))
    T = 50
    roll = jax.jit(lambda s: jax.lax.scan(lambda s, _: (env.step(s, jnp.zeros((n, 8))), None), s, None, T)[0])
    t = time.time(); s = roll(s); jax.block_until_ready(s.obs); c = time.time() - t
    t = time.time(); s = roll(s); jax.block_until_ready(s.obs); dt = time.time() - t
    res[str(n)] = {"env_steps_per_s": n * T / dt, "compile_s": c}
    print(n, res[str(n)], flush=True)
    json.dump(res, open(sys.argv[1], "w"), indent=1)
PY
ls -la "$OUT" "$OUT/expert"
