#!/usr/bin/env bash
# Issue 15 in one device call (at most $BUDGET s, default 570): the SLAM stage timing of the default
# and the gradient covariance variants at 8192 envs (target: within 10 % of 'anchor'), then the
# covariance-consistency table (docs/validation.md) on env1, env2, env3, warehouse for the wander,
# frontier, policy and random drivers and the corridor. Writes under $OUT: bench_slam.json/.log,
# accuracy.json/.log. TINY=1: the same at tiny sizes on the CPU (a smoke test of this script).
set -uo pipefail
OUT=${OUT:-results/gpu}; mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
VARIANTS=(anchor "gradient covariance" "gradient + map variance")
if [ "${TINY:-0}" = 1 ]; then
  SLAM_ARGS=(--sizes 4 --device cpu --reps 1 --repeats 1); ACC_ARGS=(--device cpu --accuracy-envs 1 --accuracy-steps 5)
  T_SLAM=300; T_ACC=600
else
  command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
  SLAM_ARGS=(--sizes 8192); ACC_ARGS=(--accuracy-envs "${ACC_ENVS:-64}" --accuracy-steps "${ACC_STEPS:-600}")
  BUDGET=${BUDGET:-570}; T_SLAM=$((BUDGET / 4)); T_ACC=$((BUDGET - T_SLAM - 10))
fi
timeout -k 15 "$T_SLAM" python -m aslam bench --what slam "${SLAM_ARGS[@]}" --slam-variants "${VARIANTS[@]}" \
  --out "$OUT/bench_slam.json" 2>&1 | grep -v "^Module " | tee "$OUT/bench_slam.log"
timeout -k 15 "$T_ACC" python -m aslam bench --what accuracy "${ACC_ARGS[@]}" --slam-variants "${VARIANTS[@]}" \
  --out "$OUT/accuracy.json" 2>&1 | grep -v "^Module " | tee "$OUT/accuracy.log"
