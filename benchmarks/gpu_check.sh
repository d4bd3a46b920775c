#!/usr/bin/env bash
# GPU check (benchmarks/gpu_check.py): one table of the renderer's fwd+bwd
# time (128 x 16 frames, 224x224, 256 Gaussians), the base train step time and
# peak memory at batch 8 and 16 per model.attention (blockwise, cudnn, xla),
# and the tiny config's steps/s. Under 8 minutes on one H100 (--budget_s=400
# stops starting checks; later ones read 'n/a (not run: time budget)').
# Needs a CUDA jaxlib:
#   .venv/bin/pip install -U "jax[cuda12]==$(.venv/bin/python -c 'import jax; print(jax.__version__)')"
#
# Usage: bash benchmarks/gpu_check.sh [--json=PATH] [--budget_s=S] [--tiny] ...
#   default --json=benchmarks/results_gpu_check.json; flags: python -m benchmarks.gpu_check --help
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python3 )}"
export TF_CPP_MIN_LOG_LEVEL="${TF_CPP_MIN_LOG_LEVEL:-3}"
# As launch/gpu_single.sh: XLA may take most of the GPU (each check runs in
# its own process, one at a time).
export XLA_PYTHON_CLIENT_MEM_FRACTION="${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.92}"
exec "$PYTHON" -m benchmarks.gpu_check --json=benchmarks/results_gpu_check.json "$@"
