#!/usr/bin/env bash
# Issue 22's GPU recipe (the map policy at scale) as ONE resumable device call of at most BUDGET seconds:
#   1. imitation: `aslam imitate` (DAgger of the frontier explorer on procedural training layouts) for
#      IMITATE_IT iterations at NUM_ENVS envs, resuming from $RUNS/map or .resume/map.tgz (a call on
#      another machine); stops itself before the deadline (--stop-at), checkpointing;
#   2. PPO fine-tuning with the paper's reward: `aslam train --resume $RUNS/map` to PPO_IT iterations,
#      the first call's first WARMUP iterations updating the critic only (--critic-warmup-iterations);
#   3. when both are done: `aslam eval` of the policy beside the frontier explorer (same starts) on each of
#      SCENES (procedural:test = the 100 held-out layouts, env2, env3, warehouse), EVAL_RUNS x EVAL_STEPS;
#   4. copy out: $OUT/run_map.tgz (newest checkpoint, imitation checkpoint and log, config, events) for
#      the next call, $OUT/eval.tgz, $OUT/map.log.
# Usage (device, after the bundle is staged):  BUDGET=560 bash tools/gpu/map.sh       (repeat until "done")
#   HINT=0: without the frontier planner's hint (MapObsConfig.frontier_hint), the crops alone
# CPU smoke test (tests/test_gpu_scripts.py): TINY=1 OUT=/tmp/x bash tools/gpu/map.sh
set -uo pipefail
T0=$(date +%s)
OUT=${OUT:-results/gpu}; mkdir -p "$OUT"
BUDGET=${BUDGET:-560}
RESERVE=${RESERVE:-45}
RUNS=${RUNS:-/tmp/aslam_runs}; EVALS=${EVALS:-/tmp/aslam_eval}
SCENES=${SCENES:-"procedural:test env2 env3 warehouse"}
export PYTHONUNBUFFERED=1
PY=${PY:-python}
if [ "${TINY:-0}" = "1" ]; then
  NUM_ENVS=${NUM_ENVS:-2}; IMITATE_IT=${IMITATE_IT:-2}; CHUNK=4; EPISODE=8; PPO_IT=${PPO_IT:-1}; STEPS=4; MB=1; WARMUP=1
  EVAL_RUNS=1; EVAL_STEPS=${EVAL_STEPS:-3}; DEVICE="--device cpu"; SCENES=${SCENES_TINY:-procedural:test:1}; MIN_S=5
  TRAIN_SCENE=${TRAIN_SCENE:-procedural:train:8}  # a bank of 8 training layouts (the default 256 take ~30 s to generate)
else
  NUM_ENVS=${NUM_ENVS:-1024}; IMITATE_IT=${IMITATE_IT:-300}; CHUNK=${CHUNK:-32}; EPISODE=${EPISODE:-640}; PPO_IT=${PPO_IT:-150}; STEPS=${STEPS:-128}
  MB=${MB:-8}; WARMUP=${WARMUP:-10}; EVAL_RUNS=${EVAL_RUNS:-100}; EVAL_STEPS=${EVAL_STEPS:-3000}; DEVICE=""; MIN_S=${MIN_S:-90}
fi
LOG="$OUT/map.log"
log() { echo "[map.sh +$(( $(date +%s) - T0 ))s] $*" | tee -a "$LOG"; }
left() { echo $(( BUDGET - RESERVE - ($(date +%s) - T0) )); }
. "$(dirname "$0")/runs.sh"                 # newest, iter_of, unpack_resume, pack_run
mkdir -p "$RUNS" "$EVALS"
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee -a "$LOG"
unpack_resume map
imitated() {  # DAgger iterations behind the run's checkpoints (all of them once PPO has started)
  [ "$(iter_of "$(newest "$RUNS/map")")" -gt 0 ] && { echo "$IMITATE_IT"; return; }
  [ -f "$RUNS/map/model_0.pt" ] || { echo 0; return; }
  $PY -c "from aslam.rl.checkpoint import load_checkpoint as l; print(((l('$RUNS/map/model_0.pt').get('infos') or {}).get('imitate') or {}).get('iteration', 0))" 2>/dev/null || echo 0
}
HINTF=""; [ "${HINT:-1}" = "1" ] && HINTF="--env.map-obs.frontier-hint"   # the frontier planner's view in the observation (docs/imitation.md)
TRAIN_SCENE=${TRAIN_SCENE:-procedural}
common="--scene $TRAIN_SCENE --variant map --env.privileged-critic $HINTF --num-envs $NUM_ENVS --log-root $RUNS $DEVICE"

# --- 1. imitation ----------------------------------------------------------------------------
k=$(imitated)
if [ "$k" -lt "$IMITATE_IT" ]; then
  l=$(left)
  if [ "$l" -ge "$MIN_S" ]; then
    how=""; [ -f "$RUNS/map/model_0.pt" ] && how="--resume"
    log "imitation: iteration $k -> $IMITATE_IT ($NUM_ENVS envs) $how"
    timeout -k 15 $((l + 10)) $PY -m aslam imitate $common --run-name map --dagger.iterations "$IMITATE_IT" \
      --dagger.steps-per-iter "$CHUNK" --dagger.episode-steps "$EPISODE" --dagger.segment-steps "$CHUNK" --save-interval 10 \
      --stop-at $(( $(date +%s) + l )) $how 2>&1 | grep -v "^Module " | tee -a "$RUNS/imitate.log" >>"$LOG"
    cp "$RUNS/imitate.log" "$RUNS/map/" 2>/dev/null
    log "imitation: now at iteration $(imitated)"
  fi
fi
pack_run map

# --- 2. PPO fine-tuning ------------------------------------------------------------------------
k=$(imitated); p=$(iter_of "$(newest "$RUNS/map")")
if [ "$k" -ge "$IMITATE_IT" ] && [ "$p" -lt "$PPO_IT" ]; then
  l=$(left)
  if [ "$l" -ge "$MIN_S" ]; then
    warm=""; [ "$p" -eq 0 ] && warm="--critic-warmup-iterations $WARMUP"
    log "PPO: iteration $p -> $PPO_IT $warm"
    timeout -k 15 $((l + 10)) $PY -m aslam train --resume "$RUNS/map" $common --steps-per-env "$STEPS" --ppo.num-mini-batches "$MB" \
      --iterations $((PPO_IT - p)) --stop-at $(( $(date +%s) + l )) --save-interval 10 $warm 2>&1 | grep -v "^Module " | tee -a "$RUNS/ppo.log" >>"$LOG"
    cp "$RUNS/ppo.log" "$RUNS/map/" 2>/dev/null
    log "PPO: now at iteration $(iter_of "$(newest "$RUNS/map")")"
  fi
fi
pack_run map

# --- 3. evaluation -----------------------------------------------------------------------------
p=$(iter_of "$(newest "$RUNS/map")")
if [ "$p" -ge "$PPO_IT" ]; then
  ck=$(newest "$RUNS/map")
  for s in $SCENES; do
    name="map_$(echo "$s" | tr ':' '_')"
    [ -f "$EVALS/$name/metrics.json" ] && { log "eval $name: done earlier"; continue; }
    l=$(left); [ "$l" -lt "$MIN_S" ] && { log "eval $s: not started, ${l}s left"; continue; }
    log "eval $name: $ck + frontier, $EVAL_RUNS runs x $EVAL_STEPS steps"
    timeout -k 10 "$l" $PY -m aslam eval --agent "$ck" frontier --scenes "$s" --runs "$EVAL_RUNS" --steps "$EVAL_STEPS" \
      --name "$name" --out-root "$EVALS" $DEVICE >"$EVALS/$name.log" 2>&1 || log "eval $name: stopped (status $?)"
    grep -v "^Module " "$EVALS/$name.log" | grep -E "^(ppo|frontier)" | tee -a "$LOG"
  done
else
  log "evaluation waits for imitation ($(imitated)/$IMITATE_IT) and PPO ($p/$PPO_IT)"
fi
if ls "$EVALS"/*/metrics.json >/dev/null 2>&1; then (cd "$EVALS" && tar -czf "$OUT/eval.tgz" .) && log "packed evaluations -> eval.tgz"; fi
log "done; $(left)s of the budget unused"
ls -la "$OUT" | tee -a "$LOG"
