#!/usr/bin/env bash
# Issue 16 on a GPU: env1-only vs procedural-layout training with the same env-step budget, then the
# held-out evaluation (docs/generalization.md). ONE device call of at most BUDGET seconds that goes on
# from wherever the last call stopped and always leaves a usable result:
#   1. train PPO_uncertainty on env1 ("env1") and on per-world procedural layouts with the easy -> hard
#      curriculum ("procgen"), each to TARGET_STEPS env-steps, resuming from $RUNS/<run> or from
#      .resume/<run>.tgz carried in from an earlier call; each run is bounded by --time-limit-min
#      (the time left, split between the runs still to train) and a timeout as a safety net;
#   2. when both are trained (or EVAL_FORCE=1): `aslam eval` of both policies and the frontier
#      explorer on each scene of SCENES (procedural:test env2 env3 warehouse), one agent and scene
#      per eval (the same seed gives every agent the same starts), each skipped when done earlier
#      and bounded by the time left (EVAL_STEPS, default 3000, shortens the runs);
#   3. copy out: $OUT/run_<run>.tgz (newest checkpoint, config, events, log) for the next call,
#      $OUT/eval.tgz (every finished evaluation), $OUT/generalization_report.md (tools/generalization_report.py),
#      $OUT/generalization.log.
# Usage (device):  BUDGET=560 bash tools/gpu/generalization.sh
# CPU smoke test (tests/test_generalization_script.py): TINY=1 OUT=/tmp/x bash tools/gpu/generalization.sh
set -uo pipefail
T0=$(date +%s)
OUT=${OUT:-results/gpu}; mkdir -p "$OUT"
BUDGET=${BUDGET:-560}
RESERVE=${RESERVE:-40}                      # seconds kept for packing and copying out
RUNS=${RUNS:-/tmp/aslam_gen_runs}; EVALS=${EVALS:-/tmp/aslam_gen_eval}
SCENES=${SCENES:-"procedural:test env2 env3 warehouse"}
export PYTHONUNBUFFERED=1
PY=${PY:-python}
if [ "${TINY:-0}" = "1" ]; then            # a CPU smoke test of the whole script
  NUM_ENVS=${NUM_ENVS:-2}; STEPS=${STEPS:-4}; TARGET_STEPS=${TARGET_STEPS:-16}; MB=1; EPOCHS=1
  EVAL_STEPS=${EVAL_STEPS:-3}; EVAL_RUNS=1; DEVICE="--device cpu"; SAVE=1; EXTRA_TRAIN="--env.slam toy"
  BANK="--env.sim.layouts.count 4 --env.sim.layouts.spawn-per-layout 8"; RAMP=2
  SCENES=${SCENES_TINY:-"procedural:test:2 env2"}; MIN_TRAIN_S=5; MIN_EVAL_S=5
else
  NUM_ENVS=${NUM_ENVS:-4096}; STEPS=${STEPS:-128}; TARGET_STEPS=${TARGET_STEPS:-50000000}; MB=${MB:-4}; EPOCHS=${EPOCHS:-4}
  EVAL_STEPS=${EVAL_STEPS:-3000}; EVAL_RUNS=${EVAL_RUNS:-100}; DEVICE=""; SAVE=${SAVE:-20}; EXTRA_TRAIN=""
  BANK="--env.sim.layouts.count ${BANK_LAYOUTS:-512}"; RAMP=${RAMP:-0}
  MIN_TRAIN_S=${MIN_TRAIN_S:-150}; MIN_EVAL_S=${MIN_EVAL_S:-90}
fi
PER_IT=$((NUM_ENVS * STEPS))
TARGET_IT=$(( (TARGET_STEPS + PER_IT - 1) / PER_IT ))
[ "$RAMP" = "0" ] && RAMP=$(( TARGET_IT * 3 / 5 > 0 ? TARGET_IT * 3 / 5 : 1 ))   # curriculum: the whole bank after 60 % of the iterations
LOG="$OUT/generalization.log"
log() { echo "[generalization.sh +$(( $(date +%s) - T0 ))s] $*" | tee -a "$LOG"; }
left() { echo $(( BUDGET - RESERVE - ($(date +%s) - T0) )); }
. "$(dirname "$0")/runs.sh"                 # newest, iter_of, unpack_resume, pack_run
scene_of() { [ "$1" = "env1" ] && echo env1 || echo procedural; }
extra_of() { [ "$1" = "env1" ] && echo "" || echo "$BANK --env.curriculum.enabled --env.curriculum.ramp-iterations $RAMP"; }

mkdir -p "$RUNS" "$EVALS"
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee -a "$LOG"
log "budget ${BUDGET}s, target ${TARGET_IT} iterations of ${NUM_ENVS} x ${STEPS} per run (${TARGET_STEPS} env-steps)"

unpack_resume env1 procgen              # checkpoints carried in from an earlier call


# --- 1. training: both runs to the same env-step budget ------------------------------------------
all_trained=1
todo=0; for r in env1 procgen; do [ "$(iter_of "$(newest "$RUNS/$r")")" -lt "$TARGET_IT" ] && todo=$((todo + 1)); done
for r in env1 procgen; do
  k=$(iter_of "$(newest "$RUNS/$r")")
  if [ "$k" -ge "$TARGET_IT" ]; then log "$r: trained ($k >= $TARGET_IT iterations)"; pack_run "$r"; continue; fi
  l=$(left); share=$(( l / (todo > 0 ? todo : 1) )); todo=$((todo - 1))
  if [ "$share" -lt "$MIN_TRAIN_S" ]; then log "$r: not started, ${share}s for it"; all_trained=0; continue; fi
  mins=$(awk -v s="$share" 'BEGIN { printf "%.2f", (s - 60) / 60 }')   # start-up (bank, compile) and the last save fit in 60 s
  if [ "$k" -gt 0 ]; then how="--resume $RUNS/$r"; else how="--run-name $r"; fi
  log "$r: iteration $k -> $TARGET_IT on $(scene_of $r), --time-limit-min $mins ($how)"
  ts=$(date +%s)
  timeout -k 15 "$share" $PY -m aslam train --scene "$(scene_of $r)" --variant uncertainty --num-envs "$NUM_ENVS" --steps-per-env "$STEPS" \
    --ppo.num-mini-batches "$MB" --ppo.num-learning-epochs "$EPOCHS" --iterations $((TARGET_IT - k)) --time-limit-min "$mins" \
    --save-interval "$SAVE" --log-root "$RUNS" $how $DEVICE $EXTRA_TRAIN $(extra_of $r) 2>&1 | grep -v "^Module " | tee -a "$RUNS/train_$r.log" >>"$LOG"
  k2=$(iter_of "$(newest "$RUNS/$r")")
  cp "$RUNS/train_$r.log" "$RUNS/$r/train_$r.log" 2>/dev/null
  log "$r: now at iteration $k2 ($(( (k2 - k) * PER_IT )) env-steps in $(( $(date +%s) - ts ))s)"
  pack_run "$r"
  [ "$k2" -ge "$TARGET_IT" ] || all_trained=0
done

# --- 2. evaluation on held-out scenes -----------------------------------------------------------
eval_one() {  # $1 scene, $2 agent label, $3 agent spec, $4 seconds: one agent on one scene (same seed -> same starts)
  local s=$1 a=$2 spec=$3 l=$4 name; name="gen_$(echo "$s" | tr ':' '_')_$a"
  [ -f "$EVALS/$name/metrics.json" ] && { log "eval $name: done earlier"; return 0; }
  log "eval $name: $spec, up to $EVAL_STEPS steps"
  timeout -k 10 "$l" $PY -m aslam eval --agent "$spec" --scenes "$s" --runs "$EVAL_RUNS" --steps "$EVAL_STEPS" \
    --name "$name" --out-root "$EVALS" $DEVICE >"$EVALS/$name.log" 2>&1 || log "eval $name: stopped (status $?)"
  grep -v "^Module " "$EVALS/$name.log" | grep -E "^(ppo|frontier|random)" | tee -a "$LOG"
}
if [ "$all_trained" = "1" ] || [ "${EVAL_FORCE:-0}" = "1" ]; then
  for s in $SCENES; do
    for a in procgen env1 frontier; do
      if [ "$a" = "frontier" ]; then spec=frontier; else spec=$(newest "$RUNS/$a"); [ -n "$spec" ] || continue; fi
      l=$(left); [ "$l" -lt "$MIN_EVAL_S" ] && { log "eval $s $a: not started, ${l}s left"; continue; }
      eval_one "$s" "$a" "$spec" "$l"
    done
  done
else
  log "evaluation waits until both runs are trained (EVAL_FORCE=1 evaluates what there is)"
fi
if ls "$EVALS"/*/metrics.json >/dev/null 2>&1; then
  (cd "$EVALS" && tar -czf "$OUT/eval.tgz" .) && log "packed evaluations -> eval.tgz"
  $PY tools/generalization_report.py "$EVALS" --out "$OUT/generalization_report.md" >>"$LOG" 2>&1 && log "report -> generalization_report.md"
fi
log "done; $(left)s of the budget unused"
ls -la "$OUT" | tee -a "$LOG"
