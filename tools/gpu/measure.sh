#!/usr/bin/env bash
# One device call that re-measures the three throughput targets on one card:
# sim + lidar (issue 2), the Warp SLAM stages and accuracy with its variants (issue 3), and end-to-end
# training throughput at 4096 x 128 and 8192 x 64 (issue 5). Tables to stdout and $OUT/*.log.
set -uo pipefail
OUT=${OUT:-results/gpu}; mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
filt() { grep -v "^Module "; }
timeout 200 python -m aslam bench --what slam --sizes 4096 8192 16384 --out "$OUT/bench_slam.json" 2>&1 | filt | tee "$OUT/bench_slam.log"
timeout 90 python -m aslam bench --what accuracy --slam-variants anchor "anchor, nearest coarse" --out "$OUT/bench_accuracy.json" 2>&1 | filt | tee "$OUT/bench_accuracy.log"
timeout 120 python -m aslam bench --what sim --sizes 4096 8192 --sim-variants "2 substeps, mesh lidar" "5 substeps, mesh lidar" \
  --out "$OUT/bench_sim.json" 2>&1 | filt | tee "$OUT/bench_sim.log"
for cfg in "4096 128" "8192 64"; do
  set -- $cfg
  timeout 150 python -m aslam train --bench 3 --num-envs "$1" --steps-per-env "$2" --ppo.num-mini-batches 4 2>&1 | filt | tee -a "$OUT/train_bench.log"
done
