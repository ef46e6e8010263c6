#!/usr/bin/env bash
# Compare the gsplat (CUDA) rasterizer backend with the torch and cpu backends and print a speed table.
# Needs a CUDA GPU, the CUDA toolkit (gsplat JIT-compiles its kernels on first use) and a Python with
# torch, gsplat 1.5.3 and this repository's dependencies. One run fits in 10 minutes, compiles included.
#   PYTHON=/path/to/python scripts/gpu_check.sh            # default: python3
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
export MAX_JOBS="${MAX_JOBS:-$(nproc)}"          # parallel nvcc jobs for gsplat's first-use build
exec timeout 590 "$PYTHON" scripts/gpu_check.py "$@"
