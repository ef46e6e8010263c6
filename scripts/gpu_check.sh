#!/usr/bin/env bash
# The GPU check, one prepared script within 10 minutes: (1) the gsplat (CUDA) rasterizer against the torch
# and cpu backends, values and gradients, and a speed table; (2) `sadgs run` on a real capture on CUDA
# (geometry 3000 iterations, semantic 2000, query, eval), its stage times as one JSON line.
# Needs a CUDA GPU, the CUDA toolkit (gsplat JIT-compiles its kernels on first use) and a Python with
# this repository installed (`pip install -e ".[dev]"`).
#   DATA=path/to/bird OUT=/tmp/gpu_check PYTHON=/path/to/python scripts/gpu_check.sh
# The capture must be inside the copy that reaches the GPU machine (e.g. copy shared/data/bird into an
# ignored folder of the checkout and carry it).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
DATA="${DATA:?set DATA to a capture folder, e.g. a copy of shared/data/bird}"
OUT="${OUT:-/tmp/sadgs_gpu_check}"
export MAX_JOBS="${MAX_JOBS:-$(nproc)}"          # parallel nvcc jobs for gsplat's first-use build
export PYTHONUNBUFFERED=1
rm -rf "$OUT" "${OUT}_inputs"
started=$(date +%s)
timeout 330 "$PYTHON" scripts/gpu_check.py
echo "backend check: $(( $(date +%s) - started )) s"
timeout $(( 590 - ($(date +%s) - started) )) "$PYTHON" scripts/gpu_run_timing.py --data "$DATA" --out "$OUT"
