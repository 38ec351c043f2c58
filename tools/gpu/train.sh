#!/usr/bin/env bash
# A training run on env1 under a wall-clock limit (checkpointing where it stops); copies the newest
# checkpoint, config and tensorboard events to $OUT. Optional end-to-end throughput benchmark first.
set -uo pipefail
OUT=${OUT:-results/gpu}; mkdir -p "$OUT"
ITERS=${1:-200}; shift || true
export PYTHONUNBUFFERED=1
RUNS=${RUNS:-/tmp/aslam_runs}
NUM_ENVS=${NUM_ENVS:-4096}; STEPS=${STEPS:-128}; MINUTES=${MINUTES:-8}
if [ "${BENCH:-0}" = "1" ]; then
  timeout 150 python -m aslam train --bench 3 --num-envs "$NUM_ENVS" --steps-per-env "$STEPS" --ppo.num-mini-batches 4 "$@" 2>&1 | grep -v "^Module " | tee "$OUT/train_bench.log"
fi
timeout "${TRAIN_TIMEOUT:-590}" python -m aslam train --num-envs "$NUM_ENVS" --steps-per-env "$STEPS" --ppo.num-mini-batches 4 \
  --iterations "$ITERS" --time-limit-min "$MINUTES" --save-interval "${SAVE:-25}" --log-root "$RUNS" --run-name "${RUN:-env1}" "$@" 2>&1 \
  | grep -v "^Module " | tee "$OUT/train.log"
last=$(ls -t "$RUNS/${RUN:-env1}"/model_*.pt 2>/dev/null | head -1)
[ -n "$last" ] && cp "$last" "$OUT/"
cp "$RUNS/${RUN:-env1}"/*.json "$OUT/" 2>/dev/null
cp "$RUNS/${RUN:-env1}"/events.out.tfevents.* "$OUT/" 2>/dev/null
ls -la "$OUT"
