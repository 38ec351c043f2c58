#!/usr/bin/env bash
# Issue 14 on a preemptible GPU: ONE device call of at most BUDGET seconds that goes on with the
# paper-budget work from wherever the last call stopped, and always leaves a usable result:
#   1. train PPO_uncertainty, then PPO_exploratory, on env1 to TARGET_STEPS env-steps each
#      (resuming from $RUNS/<variant>, or from .resume/<variant>.tgz carried in from an earlier
#      call on another machine); each run stops itself before the call's deadline (--stop-at),
#      checkpointing with its tensorboard events, and SIGTERM does the same;
#   2. when both are trained: `aslam eval` of both policies, frontier and random on each scene of
#      SCENES (one scene at a time, each bounded by the time left);
#   3. copy out: $OUT/run_<variant>.tgz (newest checkpoint, config, events, train log) for the next
#      call or `aslam train --resume`, $OUT/eval.tgz, $OUT/paper.log.
# Usage (device, after the bundle is staged):  BUDGET=560 [VARIANTS=uncertainty] [BASELINES_BESIDE=1] bash tools/gpu/paper.sh
# CPU smoke test (tests/test_gpu_scripts.py): TINY=1 OUT=/tmp/x bash tools/gpu/paper.sh
set -uo pipefail
T0=$(date +%s)
OUT=${OUT:-results/gpu}; mkdir -p "$OUT"
BUDGET=${BUDGET:-560}
RESERVE=${RESERVE:-45}                      # seconds kept for packing and copying out
RUNS=${RUNS:-/tmp/aslam_runs}; EVALS=${EVALS:-/tmp/aslam_eval}
VARIANTS=${VARIANTS:-"uncertainty exploratory"}
SCENES=${SCENES:-"env2 env3 warehouse env1"}
export PYTHONUNBUFFERED=1
PY=${PY:-python}
if [ "${TINY:-0}" = "1" ]; then            # a CPU smoke test of the whole script
  NUM_ENVS=${NUM_ENVS:-2}; STEPS=${STEPS:-4}; TARGET_STEPS=${TARGET_STEPS:-16}; MB=1; EPOCHS=1
  EVAL_RUNS=${EVAL_RUNS:-1}; EVAL_STEPS=${EVAL_STEPS:-3}; DEVICE="--device cpu"; SAVE=1; EXTRA_TRAIN="--env.slam toy"
  SCENES=${SCENES_TINY:-env2}; MIN_TRAIN_S=5; MIN_EVAL_S=5
else
  NUM_ENVS=${NUM_ENVS:-4096}; STEPS=${STEPS:-128}; TARGET_STEPS=${TARGET_STEPS:-190000000}; MB=${MB:-4}; EPOCHS=${EPOCHS:-4}
  EVAL_RUNS=${EVAL_RUNS:-100}; EVAL_STEPS=${EVAL_STEPS:-3000}; DEVICE=""; SAVE=${SAVE:-20}; EXTRA_TRAIN=""
  MIN_TRAIN_S=${MIN_TRAIN_S:-150}; MIN_EVAL_S=${MIN_EVAL_S:-90}
fi
PER_IT=$((NUM_ENVS * STEPS))
TARGET_IT=$(( (TARGET_STEPS + PER_IT - 1) / PER_IT ))
LOG="$OUT/paper.log"
log() { echo "[paper.sh +$(( $(date +%s) - T0 ))s] $*" | tee -a "$LOG"; }
left() { echo $(( BUDGET - RESERVE - ($(date +%s) - T0) )); }
. "$(dirname "$0")/runs.sh"                 # newest, iter_of, unpack_resume, pack_run

mkdir -p "$RUNS" "$EVALS"
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee -a "$LOG"
log "budget ${BUDGET}s, target ${TARGET_IT} iterations of ${NUM_ENVS} x ${STEPS} per variant (${TARGET_STEPS} env-steps)"

# --- 0. checkpoints carried in from an earlier call on another machine -----------------------------
unpack_resume $VARIANTS

# --- 1a. baselines (frontier, random) need no training: with BASELINES_BESIDE=1 they are evaluated in
# a background process beside the training (same seed -> the same starts as the policies' evaluation)
eval_scene() {  # $1 scene, $2 name, $3 seconds, agents...
  local s=$1 name=$2 l=$3; shift 3
  [ -f "$EVALS/$name/metrics.json" ] && { log "eval $name: done earlier"; return 0; }
  log "eval $name: agents $*, $EVAL_RUNS runs x $EVAL_STEPS steps"
  timeout -k 10 "$l" $PY -m aslam eval --agent "$@" --scenes "$s" --runs "$EVAL_RUNS" --steps "$EVAL_STEPS" \
    --name "$name" --out-root "$EVALS" $DEVICE >"$EVALS/$name.log" 2>&1 || log "eval $name: stopped (status $?)"
  grep -v "^Module " "$EVALS/$name.log" | grep -E "^(ppo|frontier|random)" | tee -a "$LOG"
}
base_pid=""
if [ "${BASELINES_BESIDE:-0}" = "1" ]; then
  ( for s in $SCENES; do l=$(left); [ "$l" -lt "$MIN_EVAL_S" ] && break; eval_scene "$s" "base_$s" "$l" frontier random; done ) &
  base_pid=$!
fi

# --- 1b. training, one variant after the other --------------------------------------------------
all_trained=1
for v in $VARIANTS; do
  k=$(iter_of "$(newest "$RUNS/$v")")
  if [ "$k" -ge "$TARGET_IT" ]; then log "$v: trained ($k >= $TARGET_IT iterations)"; pack_run "$v"; continue; fi
  l=$(left)
  if [ "$l" -lt "$MIN_TRAIN_S" ]; then log "$v: not started, ${l}s left"; all_trained=0; continue; fi
  stop_at=$(( $(date +%s) + l ))
  if [ "$k" -gt 0 ]; then how="--resume $RUNS/$v"; else how="--run-name $v"; fi
  log "$v: iteration $k -> $TARGET_IT, stop by $(date -d @$stop_at +%T) ($how)"
  ts=$(date +%s)
  # SIGTERM 20 s before the end (the runner checkpoints after the iteration in progress), SIGKILL 15 s later
  timeout -k 15 $((l + 10)) $PY -m aslam train --variant "$v" --scene env1 --num-envs "$NUM_ENVS" --steps-per-env "$STEPS" \
    --ppo.num-mini-batches "$MB" --ppo.num-learning-epochs "$EPOCHS" --iterations $((TARGET_IT - k)) --stop-at "$stop_at" \
    --save-interval "$SAVE" --log-root "$RUNS" $how $DEVICE $EXTRA_TRAIN 2>&1 | grep -v "^Module " | tee -a "$RUNS/train_$v.log" >>"$LOG"
  k2=$(iter_of "$(newest "$RUNS/$v")")
  cp "$RUNS/train_$v.log" "$RUNS/$v/train_$v.log" 2>/dev/null
  log "$v: now at iteration $k2 ($(( (k2 - k) * PER_IT )) env-steps in $(( $(date +%s) - ts ))s of wall time)"
  pack_run "$v"
  [ "$k2" -ge "$TARGET_IT" ] || all_trained=0
done

# --- 2. evaluation (both policies trained) -----------------------------------------------------
[ -n "$base_pid" ] && wait "$base_pid"
if [ "$all_trained" = "1" ] || [ "${EVAL_FORCE:-0}" = "1" ]; then
  agents=""; for v in $VARIANTS; do c=$(newest "$RUNS/$v"); [ -n "$c" ] && agents="$agents $c"; done
  for s in $SCENES; do
    l=$(left); [ "$l" -lt "$MIN_EVAL_S" ] && { log "eval $s: not started, ${l}s left"; continue; }
    if [ -f "$EVALS/base_$s/metrics.json" ]; then eval_scene "$s" "paper_$s" "$l" $agents; else eval_scene "$s" "paper_$s" "$l" $agents frontier random; fi
  done
else
  log "policy evaluation waits until every variant is trained"
fi
if ls "$EVALS"/*/metrics.json >/dev/null 2>&1; then (cd "$EVALS" && tar -czf "$OUT/eval.tgz" .) && log "packed evaluations -> eval.tgz"; fi
log "done; $(left)s of the budget unused"
ls -la "$OUT" | tee -a "$LOG"
