#!/usr/bin/env bash
# Issue 24 on a GPU: `aslam bench --what sim` of a former tree and of this one, in one call on one card,
# then this tree's table with `--compare` against the former's numbers (lidar time, total, env-steps/s).
#   OLD: a tarball of the former package, made on the development machine with
#        git archive <commit> aslam | gzip > old_aslam.tgz   (6da5598: before the ray kernels merged)
# Usage (device, after the bundle is staged):  OLD=old_aslam.tgz bash tools/gpu/lidar_compare.sh
# CPU check: OLD=/tmp/old_aslam.tgz OUT=/tmp/lc SIZES=4 REPS=2 REPEATS=1 bash tools/gpu/lidar_compare.sh
# Short:     VARIANTS_ONLY="2 substeps, mesh lidar;2 substeps, per-world layouts, grid lidar" (any subset)
set -uo pipefail
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
OUT=${OUT:-results/gpu}; mkdir -p "$OUT"; OUT=$(cd "$OUT" && pwd)
OLD=${OLD:?OLD=<tarball of the former aslam package>}
SIZES=${SIZES:-"1024 8192"}; REPS=${REPS:-20}; REPEATS=${REPEATS:-5}; ONE=${ONE_TIMEOUT:-240}
PY=${PY:-python}
VARIANTS=("2 substeps, mesh lidar" "2 substeps, per-world layouts" "2 substeps, per-world layouts, grid lidar" "5 substeps, mjwarp rays + bvh")
# VARIANTS_ONLY="a;b": a subset of the variants, separated by ';' (a short call when device time is scarce)
if [ -n "${VARIANTS_ONLY:-}" ]; then IFS=';' read -r -a VARIANTS <<< "$VARIANTS_ONLY"; fi
export PYTHONUNBUFFERED=1
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
# the former tree beside this one: its own package, this tree's assets (scenes, layouts)
OLDDIR=$(mktemp -d /tmp/aslam_old.XXXX); trap 'rm -rf "$OLDDIR"' EXIT
tar -xzf "$OLD" -C "$OLDDIR" && ln -sfn "$ROOT/assets" "$OLDDIR/assets"
bench() {  # $1 label, $2 folder the package is imported from, then extra args
  local label=$1 dir=$2; shift 2
  # run from the package's folder: `python -m` puts the working directory first on sys.path
  (cd "$dir" && PYTHONPATH="$dir:${PYTHONPATH:-}" timeout -k 10 "$ONE" $PY -m aslam bench --what sim --sizes $SIZES \
    --sim-variants "${VARIANTS[@]}" --reps "$REPS" --repeats "$REPEATS" "$@") 2>&1 | grep -v "^Module " | tee "$OUT/$label.log"
}
bench old "$OLDDIR" --out "$OUT/old.json"
bench new "$ROOT" --out "$OUT/new.json" --compare "$OUT/old.json"
echo "lidar_compare: done (old.json, new.json, old.log, new.log under $OUT)"
