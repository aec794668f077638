#!/usr/bin/env bash
# One GPU job: train the tracker on the real clips for a time budget, then evaluate it; all to $OUT.
#   bash tools/gpu_train_tracker.sh LIB SECONDS [RESUME_CKPT]   (wheels installed: PYTHONPATH=/tmp/site:.)
set -uo pipefail
export PYTHONPATH=/tmp/site:. WARP_CACHE_PATH=/tmp/warpcache PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
LIB=$1; SECS=$2; RESUME=${3:-}
python recipes/train_tracker.py --recipe recipes/tracker_gpu.yaml --motions "$LIB" --out "$OUT/run" \
    ${RESUME:+--resume "$RESUME"} time_limit_s="$SECS" iterations=100000 log_every=5 2>&1 \
    | tr '\r' '\n' | grep -v "^Module\|it/s\]$" | tail -15
cp "$OUT/run/last.pt" "$OUT/tracker_last.pt" 2>/dev/null
python recipes/evaluate.py --stage tracker --checkpoint "$OUT/run/last.pt" --motions "$LIB" --device cuda \
    --num-envs 64 --json "$OUT/eval_tracker.json" 2>&1 | grep -v "^Module" | tail -8
cp "$OUT/run/summary.json" "$OUT/train_summary.json" 2>/dev/null
rm -rf "$OUT/run/tb"
