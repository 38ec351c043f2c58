#!/usr/bin/env bash
# One short device call that checks main's code on CUDA and measures what fits in BUDGET seconds, in
# order of value: (1) the GPU soak of issue 13 (>= 1e7 env-steps of random and full-speed driving at
# 4096 envs through the real env, NaN/Inf/overflow/memory watched), (2) end-to-end training
# throughput at 4096 envs (the baseline learner), (3) the SLAM stage table at 8192 envs.
# Each stage has its own timeout; logs and JSON under $OUT. TINY=1: CPU sizes (script test).
set -uo pipefail
OUT=${OUT:-results/gpu}; mkdir -p "$OUT"
BUDGET=${BUDGET:-400}; PY=${PY:-python}; export PYTHONUNBUFFERED=1
if [ "${TINY:-0}" = "1" ]; then SN=4; SS=20; TN=4; TS=8; SL=8; DEV="--device cpu"; else SN=4096; SS=1250; TN=4096; TS=128; SL=8192; DEV=""; fi
start=$SECONDS
left() { echo $((BUDGET - (SECONDS - start))); }
stage() {  # name wanted-seconds cmd...
  local name=$1 want=$2 t; shift 2
  t=$(( $(left) - 10 )); [ "$t" -gt "$want" ] && t=$want
  [ "$t" -lt 20 ] && { echo "[$name] skipped: out of time" | tee -a "$OUT/smoke.log"; return; }
  echo "=== [$name] timeout ${t}s: $*" | tee -a "$OUT/smoke.log"
  timeout -k 10 "$t" "$@" 2>&1 | grep --line-buffered -v "^Module " > "$OUT/$name.log"
  echo "=== [$name] exit ${PIPESTATUS[0]} after $((SECONDS - start)) s" | tee -a "$OUT/smoke.log"
  tail -25 "$OUT/$name.log"
}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null | tee -a "$OUT/smoke.log"
stage soak 210 $PY -m aslam soak --num-envs "$SN" --steps "$SS" --out "$OUT/soak.json" $DEV
stage train_bench 150 $PY -m aslam train --bench 2 --num-envs "$TN" --steps-per-env "$TS" --ppo.num-mini-batches 4 $DEV
stage bench_slam 110 $PY -m aslam bench --what slam --sizes "$SL" --reps 5 --out "$OUT/bench_slam.json" $DEV
ls -la "$OUT"
