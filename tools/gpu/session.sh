#!/usr/bin/env bash
# One device call of at most BUDGET seconds (default 590): the Warp SLAM stage benchmark at 4096 and
# 8192 envs (both coarse lookups), then a training run on env1 that stops itself in time
# (--time-limit-min) and copies its newest checkpoint, config and tensorboard events to $OUT.
set -uo pipefail
OUT=${OUT:-results/gpu}; mkdir -p "$OUT"
BUDGET=${BUDGET:-590}
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
timeout 170 python -m aslam bench --what slam --sizes ${SIZES:-4096 8192} --slam-variants anchor "anchor, per-env block 256" "anchor, nearest coarse" \
  --out "$OUT/bench_slam.json" 2>&1 | grep -v "^Module " | tee "$OUT/bench_slam.log"
left=$((BUDGET - SECONDS - 15))
# build + kernel compilation before the first iteration: up to ~100 s on a cold cache
minutes=$(python -c "print(max(0.5, ($left - 110) / 60))")
echo "training: ${left}s left in this call, time limit ${minutes} min"
TRAIN_TIMEOUT=$left MINUTES=$minutes bash tools/gpu/train.sh "${ITERS:-1000}" "$@"
