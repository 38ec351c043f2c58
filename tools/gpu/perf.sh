#!/usr/bin/env bash
# Issue 19 in ONE device call of at most $BUDGET s (default 530): the card's ceilings, the learner
# variants (8192 envs x 64 steps, FakeEnv), end-to-end training throughput at 8192 envs (default
# learner against the fast variants; the first Warp use compiles the kernels: ~100 s on a cold
# cache), the scaling table (N = 1024 ... 32768, one process per N, memory per env) and the floor
# table with measured ratios. Each stage runs under its own `timeout`, so one failure leaves the
# others' results. Writes under $OUT at most 8 files: summary.txt (the short tables, also printed
# last), learner.json, e2e.json, graphcheck.json, scaling.json, ceilings.json, floor.json and
# perf_logs.tar.gz (every log): 8 files.
# TINY=1: the same stages at tiny sizes (CPU test of the script; no ceilings without CUDA). A stage
# gets SIGTERM at its time-out (the training loop then stops at the iteration's end) and SIGKILL 15 s
# later; learner and scaling results are saved after each variant / size.
set -uo pipefail
OUT=${OUT:-results/gpu}; mkdir -p "$OUT"
BUDGET=${BUDGET:-530}
TINY=${TINY:-0}
SCALE=${SCALE:-$([ "$TINY" = 1 ] && echo 4 || echo 1)}  # stage time-outs x SCALE (a slow CPU for TINY)
PY=${PYTHON:-python}
export PYTHONUNBUFFERED=1
LOGS="$OUT/logs"; mkdir -p "$LOGS"
start=$SECONDS
left() { echo $((BUDGET - (SECONDS - start))); }
# stage NAME SECONDS CMD...: runs CMD under timeout min(SECONDS, time left - 20), log in $LOGS/NAME.log
stage() {
  local name=$1 want=$2; shift 2
  want=$((want * SCALE))
  local t; t=$(( $(left) - 20 )); [ "$t" -gt "$want" ] && t=$want
  if [ "$t" -lt 10 ]; then echo "[$name] skipped: out of time" | tee "$LOGS/$name.log"; return; fi
  echo "=== [$name] timeout ${t}s: $*"
  timeout -k 15 "$t" "$@" 2>&1 | grep --line-buffered -v "^Module \|^Actor Model\|^Critic Model" > "$LOGS/$name.log"
  echo "=== [$name] exit ${PIPESTATUS[0]} after $((SECONDS - start)) s" | tee -a "$LOGS/$name.log"
}
if [ "$TINY" = 1 ]; then
  N=8; T=8; SIZES="4 8"; E2E_N=4; REPS=1; LV=(--learner-variants rsl-rl "exact (graph + sync-free)" "exact + tf32")
  E2E_V=(--variants rsl-rl "exact fast"); SCALE_T=8; CHECK_N=4
else
  N=8192; T=64; SIZES="1024 4096 8192 16384 32768"; E2E_N=8192; REPS=10; LV=(); E2E_V=(); SCALE_T=32; CHECK_N=256
fi
(nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm,clocks.max.sm --format=csv,noheader 2>/dev/null || echo "no nvidia-smi") > "$LOGS/gpu.txt"
cat "$LOGS/gpu.txt"
if $PY -c "import torch,sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
  stage ceilings 30 $PY -m aslam.perf.floor --measure-ceilings "$OUT/ceilings.json" --n $N
fi
stage learner 100 $PY -m aslam bench --what learner --sizes $N --learner-steps $T --repeats 2 "${LV[@]}" --out "$OUT/learner.json"
stage e2e 200 $PY -m aslam.perf.e2e --num-envs $E2E_N --steps-per-env $T --iterations 2 "${E2E_V[@]}" --budget-s 150 --out "$OUT/e2e.json"
stage graphcheck 40 $PY -m aslam.perf.graphcheck --num-envs $CHECK_N --out "$OUT/graphcheck.json"
stage scaling 140 $PY -m aslam bench --what scaling --sizes $SIZES --reps $REPS --scaling-steps $SCALE_T --scaling-budget-s 115 --out "$OUT/scaling.json"
ceil=(); [ -f "$OUT/ceilings.json" ] && ceil=(--ceilings "$OUT/ceilings.json")
stage floor 20 $PY -m aslam.perf.floor --n $N --steps-per-env $T "${ceil[@]}" --scaling "$OUT/scaling.json" --train "$OUT/e2e.json" --learner "$OUT/learner.json" --out "$OUT/floor.json"
# the short tables, last
{
  echo "# perf.sh $(date -u +%FT%TZ) on $(head -1 "$LOGS/gpu.txt"), TINY=$TINY, $((SECONDS - start)) s"
  for s in learner e2e graphcheck scaling floor; do
    echo; echo "## $s"
    case $s in
      learner) sed -n '/^learner (PPO/,/^$/p' "$LOGS/learner.log" | head -30 ;;
      e2e) sed -n '/^end to end,/,$p' "$LOGS/e2e.log" | head -12 ;;
      graphcheck) grep "^graph check" "$LOGS/graphcheck.log" | cut -c1-400 ;;
      scaling) sed -n '/^scaling (/,$p' "$LOGS/scaling.log" | head -40 ;;
      floor) grep "^|\|^floor" "$LOGS/floor.log" | head -16 ;;
    esac
    grep -h "FAILED\|Traceback\|Error:\|capture failed\|exit [1-9]" "$LOGS/$s.log" | grep -v "^graph check" | head -5
  done
} > "$OUT/summary.txt" 2>/dev/null
tar -czf "$OUT/perf_logs.tar.gz" -C "$OUT" logs && rm -rf "$LOGS"
cat "$OUT/summary.txt"
