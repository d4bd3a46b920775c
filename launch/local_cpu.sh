#!/usr/bin/env bash
# Local CPU run (the README demo, used by ./run_demo.sh): tiny Video-GMAE
# pretraining on the built-in synthetic dataset, then the final eval (PSNR vs
# the mean-colour floor) and, when vgmae_jax.evals.evaluator is present, zero-shot
# tracking. Everything lands in WORKDIR (metrics.jsonl, final_metrics.json,
# training_curve.png, checkpoints/, tensorboard/). Rerunning with the same
# WORKDIR resumes from its newest checkpoint.
#
# Usage: bash launch/local_cpu.sh WORKDIR [--config.FIELD=VALUE ...]
#   CONFIG=configs/pretrain.py:tiny  (default) selects the config file:argument.
# Example: bash launch/local_cpu.sh /tmp/tiny --config.total_steps=200
set -euo pipefail
if [ $# -lt 1 ]; then
  echo "usage: $0 WORKDIR [--config.FIELD=VALUE ...]" >&2
  exit 2
fi
WORKDIR="$1"; shift
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python3 )}"
export JAX_PLATFORMS=cpu            # never pick up a stray accelerator plugin
export TF_CPP_MIN_LOG_LEVEL="${TF_CPP_MIN_LOG_LEVEL:-3}"
mkdir -p "$WORKDIR"
exec "$PYTHON" -m vgmae_jax.main \
  --config="${CONFIG:-configs/pretrain.py:tiny}" \
  --workdir="$WORKDIR" --multihost=false "$@"
