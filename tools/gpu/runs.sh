# Shared by tools/gpu/paper.sh and generalization.sh (sourced after they define RUNS, OUT and log):
# the newest checkpoint of a run folder, its iteration, checkpoints carried in as .resume/<run>.tgz,
# and packing a run (newest checkpoint, config, events, train log) into $OUT/run_<run>.tgz.
newest() { ls "$1"/model_*.pt 2>/dev/null | sed 's/.*model_\([0-9]*\)\.pt/\1 &/' | sort -n | tail -1 | cut -d' ' -f2; }
iter_of() { [ -n "$1" ] && basename "$1" .pt | sed 's/model_//' || echo 0; }
unpack_resume() {  # run names: take .resume/<run>.tgz when it is ahead of $RUNS/<run>
  local r have tmp carried
  for r in "$@"; do
    [ -f ".resume/$r.tgz" ] || continue
    have=$(iter_of "$(newest "$RUNS/$r")")
    tmp=$(mktemp -d); tar -C "$tmp" -xzf ".resume/$r.tgz"
    carried=$(iter_of "$(newest "$tmp/$r")")
    if [ "$carried" -gt "$have" ]; then rm -rf "$RUNS/$r"; mv "$tmp/$r" "$RUNS/$r"; log "$r: resuming from the carried checkpoint (iteration $carried)"; fi
    rm -rf "$tmp"
  done
}
pack_run() {  # run name
  local r=$1 ck; ck=$(newest "$RUNS/$r"); [ -n "$ck" ] || return 0
  (cd "$RUNS" && tar -czf "$OUT/run_$r.tgz.tmp" "$r/$(basename "$ck")" "$r/config.json" $(ls "$r"/events.out.tfevents.* "$r"/train*.log 2>/dev/null)) \
    && mv "$OUT/run_$r.tgz.tmp" "$OUT/run_$r.tgz" && log "packed $r at iteration $(iter_of "$ck") -> run_$r.tgz"
}
