#!/usr/bin/env bash
# End-to-end throughput benchmark, then a training run on env1 (stopped by a wall-clock limit
# if needed); copies the newest checkpoint, config and tensorboard events to $OUT.
set -uo pipefail
OUT=${OUT:-results/gpu}; mkdir -p "$OUT"
ITERS=${1:-200}; shift || true
export PYTHONUNBUFFERED=1
RUNS=/tmp/aslam_runs
NUM_ENVS=${NUM_ENVS:-4096}; STEPS=${STEPS:-128}
if [ "${BENCH:-1}" = "1" ]; then
  timeout 150 python -m aslam train --bench 3 --num-envs 4096 --steps-per-env 128 --ppo.num-mini-batches 4 "$@" 2>&1 | grep -v "^Module " | tee "$OUT/train_bench.log"
fi
timeout "${TRAIN_TIMEOUT:-400}" python -m aslam train --num-envs "$NUM_ENVS" --steps-per-env "$STEPS" --ppo.num-mini-batches 4 \
  --iterations "$ITERS" --save-interval "${SAVE:-25}" --log-root "$RUNS" --run-name env1 "$@" 2>&1 | grep -v "^Module " | tee "$OUT/train.log"
last=$(ls -t "$RUNS"/env1/model_*.pt 2>/dev/null | head -1)
[ -n "$last" ] && cp "$last" "$OUT/"
cp "$RUNS"/env1/*.json "$OUT/" 2>/dev/null
cp "$RUNS"/env1/events.out.tfevents.* "$OUT/" 2>/dev/null
ls -la "$OUT"
