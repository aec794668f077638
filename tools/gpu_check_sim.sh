#!/usr/bin/env bash
# One GPU job: the Warp backend's GPU tests, then the physics and env benchmarks (JSON to $OUT).
#   bash tools/gpu_check_sim.sh   (after the wheels are installed: PYTHONPATH=/tmp/site:.)
set -uo pipefail
export PYTHONPATH=/tmp/site:. WARP_CACHE_PATH=/tmp/warpcache PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
python -m pytest -q -x -p no:cacheprovider tests/test_backends.py tests/test_env.py 2>&1 | tail -25 | tee "$OUT/pytest.log"
python tools/bench_physics.py --backend warp --num-envs 1024 8192 32768 --json "$OUT/bench_physics_warp.json" 2>&1 | grep -v "^Module" | tail -12
python tools/bench_env.py --backend warp --num-envs 1024 8192 32768 --steps 200 --json "$OUT/bench_env_warp.json" 2>&1 | grep -v "^Module" | tail -8
