#!/usr/bin/env bash
# One GPU host (1..8 GPUs, one process drives all local GPUs; data-parallel
# over them through the 'data' mesh axis). Needs a CUDA build of jaxlib:
#   .venv/bin/pip install -U "jax[cuda12]==$(.venv/bin/python -c 'import jax; print(jax.__version__)')"
#
# Usage: bash launch/gpu_single.sh WORKDIR [--config.FIELD=VALUE ...]
#   CONFIG=configs/pretrain.py:base (default); e.g. CONFIG=configs/pretrain.py:tiny
#   CUDA_VISIBLE_DEVICES=0,1 to restrict the GPUs.
# config.batch_size is the GLOBAL batch and must divide by the GPU count.
# Example (ViT-B on Kinetics files, batch 32 on one 80 GB GPU):
#   CONFIG=configs/pretrain.py:base,dataset=video_files bash launch/gpu_single.sh \
#     /runs/base --config.data.video_glob='/data/k400/train/*.mp4' --config.batch_size=32
set -euo pipefail
if [ $# -lt 1 ]; then
  echo "usage: $0 WORKDIR [--config.FIELD=VALUE ...]" >&2
  exit 2
fi
WORKDIR="$1"; shift
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python3 )}"
export TF_CPP_MIN_LOG_LEVEL="${TF_CPP_MIN_LOG_LEVEL:-3}"
# Let XLA take most of the GPU memory up front (TF is hidden from the GPU in
# vgmae_jax.main, so the data pipeline does not compete for it).
export XLA_PYTHON_CLIENT_MEM_FRACTION="${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.92}"
mkdir -p "$WORKDIR"
exec "$PYTHON" -m vgmae_jax.main \
  --config="${CONFIG:-configs/pretrain.py:base}" \
  --workdir="$WORKDIR" --multihost=false "$@"
