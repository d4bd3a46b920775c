#!/usr/bin/env bash
# README command one: installs into ./.venv if needed, then runs the main job on the
# embedded default: tiny pretraining on the synthetic dataset + zero-shot tracking eval.
# Output goes to ${WORKDIR:-runs/demo}; extra arguments go to vgmae_jax.main.
set -euo pipefail
cd "$(dirname "$0")"
source launch/setup_venv.sh train,test,photos
exec bash launch/local_cpu.sh "${WORKDIR:-runs/demo}" "$@"
