#!/usr/bin/env bash
# Multi-host GPU training under SLURM: one JAX process per node (it drives all
# the node's GPUs); `srun` starts them, `jax.distributed.initialize()` (called
# by vgmae_jax.main, --multihost=true) reads the coordinator address,
# process count and process id from the SLURM environment, and the node's
# GPU list from JAX_LOCAL_DEVICE_IDS (set below: JAX's SLURM detection alone
# would give each process only GPU number SLURM_LOCALID). Each process reads
# its own slice of every global batch (create_pretrain_iterator with
# process_index/process_count); parameters are replicated; XLA all-reduces the
# gradients over the 'data' mesh axis spanning every GPU of every node.
#
# Submit:  sbatch --nodes=8 launch/slurm_multihost.sh /shared/runs/base \
#            --config.data.video_glob='/shared/k400/train/*.mp4'
#   CONFIG=configs/pretrain.py:base,dataset=video_files (default shown below).
# WORKDIR must be on a filesystem every node sees (NFS, Lustre, gcsfuse):
# all processes write checkpoint shards there, process 0 writes the logs.
# Preemption / time limit: SLURM sends SIGTERM (--signal below) to every task;
# JAX's preemption sync makes all processes save the same step and exit 0;
# with --requeue the job restarts and resumes from WORKDIR automatically.
#SBATCH --job-name=vgmae
#SBATCH --nodes=8
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=32
#SBATCH --time=48:00:00
#SBATCH --signal=TERM@600
#SBATCH --requeue
#SBATCH --output=%x-%j.out
set -euo pipefail
if [ $# -lt 1 ]; then
  echo "usage: sbatch $0 WORKDIR [--config.FIELD=VALUE ...]" >&2
  exit 2
fi
WORKDIR="$1"; shift
# Under sbatch the script runs from a spool copy; use the submit directory
# (run `sbatch` from the repository root) or set REPO explicitly.
REPO="${REPO:-${SLURM_SUBMIT_DIR:-$(cd "$(dirname "$0")/.." && pwd)}}"
cd "$REPO"
PYTHON="${PYTHON:-$REPO/.venv/bin/python}"
export TF_CPP_MIN_LOG_LEVEL="${TF_CPP_MIN_LOG_LEVEL:-3}"
export XLA_PYTHON_CLIENT_MEM_FRACTION="${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.92}"
# One process per node must see every GPU of its node ('0,1,...,7').
GPUS_PER_NODE="${SLURM_GPUS_ON_NODE:-8}"
export JAX_LOCAL_DEVICE_IDS="${JAX_LOCAL_DEVICE_IDS:-$(seq -s, 0 $((GPUS_PER_NODE - 1)))}"
mkdir -p "$WORKDIR"
srun --kill-on-bad-exit=1 --ntasks-per-node=1 \
  "$PYTHON" -m vgmae_jax.main \
  --config="${CONFIG:-configs/pretrain.py:base,dataset=video_files}" \
  --workdir="$WORKDIR" --multihost=true "$@"
