#!/usr/bin/env bash
# The GPU jobs that produce the shipped checkpoints, one device call each (<= 10 min), resumable:
# state lives in /tmp/jobs on the warm machine; what is shipped or measured goes to $OUT.
#
#   bash tools/gpu_jobs.sh install K N        # copy wheel part .gpuK; at K == N install them
#        (PART_MB=34 bash ../shared/tools/gpu_wheels.sh: a part + the working tree, 24 MB with the
#        shipped checkpoints, + .gpulib must stay under the 64 MB upload of one call)
#   bash tools/gpu_jobs.sh tracker SECS NAME...  # train trackers concurrently, then evaluate
#        NAME: all   = every real clip (.gpulib/real_lib), evaluated on it (the shipped tracker)
#              split = .gpulib/train_lib (CMU subjects 07, 08, 09 held out), evaluated on both
#   bash tools/gpu_jobs.sh pulse SECS         # distil the 'all' tracker, then evaluate
#   bash tools/gpu_jobs.sh measure SECS       # throughput only: SECS of PULSE distillation from
#        the shipped tracker, then the controller benchmark with the shipped behaviour model
set -uo pipefail
JOB=$1
export PYTHONPATH=/tmp/site:. WARP_CACHE_PATH=/tmp/warpcache PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
J=${JOBS:-/tmp/jobs}; DEV=${DEV:-cuda}   # DEV=cpu EXTRA_T=... EXTRA_P=... JOBS=...: a CPU dry run
quiet() { tr '\r' '\n' | grep -v "^Module\|it/s\]$\|s/it\]$" ; }

case "$1" in
install)
    mkdir -p /tmp/gpuw && cp ".gpu$2"/* /tmp/gpuw/
    if [ "$2" = "$3" ]; then bash /tmp/gpuw/install.sh > "$OUT/install.log" 2>&1; tail -3 "$OUT/install.log"
        python -c "import torch, warp, mujoco_warp, torchrl; print(torch.cuda.get_device_name(), warp.__version__)"
    fi ;;
tracker)
    # one run: the recipe's 16,384 envs; several share the GPU (slower in total: launch-bound)
    SECS=$2; shift 2; N=$#; SHARE=""; mkdir -p "$J"
    [ "$N" -gt 1 ] && SHARE="env.num_envs=$(( 8192 / N )) ppo.minibatch_size=16384"
    nvidia-smi --query-gpu=name --format=csv,noheader > "$OUT/gpu.txt" 2>/dev/null
    for NAME in "$@"; do
        LIB=.gpulib/real_lib; [ "$NAME" = split ] && LIB=.gpulib/train_lib
        R=""; [ -f "$J/$NAME/last.pt" ] && R="--resume $J/$NAME/last.pt"
        python recipes/train_tracker.py --recipe recipes/tracker_gpu.yaml --motions "$LIB" --out "$J/$NAME" \
            $R --no-tensorboard time_limit_s="$SECS" $SHARE \
            log_every=10 ${EXTRA_T:-} > "$J/$NAME.log" 2>&1 &
    done
    wait
    for NAME in "$@"; do
        echo "== $NAME"; quiet < "$J/$NAME.log" | tail -4
        cp "$J/$NAME/summary.json" "$OUT/tracker_${NAME}_summary.json"; cp "$J/$NAME/metrics.jsonl" "$OUT/tracker_${NAME}_metrics.jsonl"
        python -c "from uniphys_rl.learning.ppo_tracker import export_tracker as e; e('$J/$NAME/last.pt', '$OUT/tracker_$NAME.pt')"
        LIBS="real_lib"; [ "$NAME" = split ] && LIBS="train_lib heldout_lib"
        for L in $LIBS; do
            python recipes/evaluate.py --stage tracker --checkpoint "$J/$NAME/last.pt" --motions .gpulib/$L \
                --device $DEV --num-envs 64 --json "$OUT/eval_tracker_${NAME}_$L.json" 2>&1 | quiet | tail -3
        done
    done ;;
pulse)
    SECS=$2; R=""; [ -f "$J/pulse/last.pt" ] && R="--resume $J/pulse/last.pt"
    T="$J/all/last.pt"; [ -f "$T" ] || T=uniphys_rl/assets/tracker.pt   # a fresh machine: the shipped one
    python -c "import torch, mujoco_warp" 2>/dev/null || { echo "wheels not installed"; exit 3; }
    python recipes/train_pulse.py --recipe recipes/pulse_gpu.yaml --teacher "$T" \
        --motions .gpulib/real_lib --out "$J/pulse" $R --no-tensorboard time_limit_s="$SECS" \
        log_every=10 ${EXTRA_P:-} 2>&1 | quiet | tail -6
    cp "$J/pulse/summary.json" "$OUT/pulse_summary.json"; cp "$J/pulse/metrics.jsonl" "$OUT/pulse_metrics.jsonl"
    python -c "from uniphys_rl.learning.pulse import export_pulse as e; e('$J/pulse/last.pt', '$OUT/pulse.pt')"
    python recipes/evaluate.py --stage pulse --checkpoint "$J/pulse/last.pt" --teacher "$T" \
        --motions .gpulib/real_lib --device $DEV --num-envs 64 --prior-episodes 64 --prior-seconds 30 \
        --json "$OUT/eval_pulse.json" 2>&1 | quiet | tail -8 ;;
measure)
    SECS=$2; nvidia-smi --query-gpu=name --format=csv,noheader > "$OUT/gpu.txt" 2>/dev/null
    python recipes/train_pulse.py --recipe recipes/pulse_gpu.yaml --teacher uniphys_rl/assets/tracker.pt \
        --motions .gpulib/real_lib --out "$J/pulse_tp" --no-tensorboard time_limit_s="$SECS" \
        log_every=5 ${EXTRA_P:-} 2>&1 | quiet | tail -3
    cp "$J/pulse_tp/summary.json" "$OUT/pulse_throughput_summary.json"
    cp "$J/pulse_tp/metrics.jsonl" "$OUT/pulse_throughput_metrics.jsonl"
    timeout "${BENCH_S:-240}" python tools/bench_controller.py --device $DEV --model uniphys_rl/assets/uniphys.pt \
        --plans 5 ${EXTRA_C:-} --json "$OUT/controller_bench.json" 2>&1 | tail -45 ;;
*) echo "unknown job $1"; exit 2 ;;
esac
# at most 8 files come back from $OUT: the small ones travel as one archive
cd "$OUT" && shopt -s nullglob && SMALL=(*.json *.jsonl *.txt *.log)
[ ${#SMALL[@]} -gt 0 ] && tar czf "results_$JOB.tgz" "${SMALL[@]}" && rm -f "${SMALL[@]}"
ls -la "$OUT"
