#!/usr/bin/env bash
# aslam bench on the GPU; tables to stdout and $OUT/bench_<what>.log, raw numbers to $OUT/bench_<what>.json
set -uo pipefail
OUT=${OUT:-results/gpu}; mkdir -p "$OUT"
WHAT=${1:-all}
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
timeout "${BENCH_TIMEOUT:-560}" python -m aslam bench --what "$WHAT" --out "$OUT/bench_$WHAT.json" 2>&1 | grep -v "^Module " | tee "$OUT/bench_$WHAT.log"
