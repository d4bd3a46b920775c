#!/usr/bin/env bash
# Cloud TPU VM (single host or pod slice). Runs the same command on every
# worker with `gcloud compute tpus tpu-vm ssh --worker=all`; on each worker
# vgmae_jax.main calls jax.distributed.initialize() (--multihost=true), which
# finds the other workers through the TPU metadata. One process per worker
# drives its local TPU chips; the 'data' mesh axis spans all chips.
#
# Usage:
#   launch/tpu_vm.sh setup TPU_NAME ZONE            # copy repo, install deps
#   launch/tpu_vm.sh run   TPU_NAME ZONE WORKDIR [--config.FIELD=VALUE ...]
#   launch/tpu_vm.sh stop  TPU_NAME ZONE            # SIGTERM: save + exit
#   CONFIG=configs/pretrain.py:base,dataset=video_files (default)
# WORKDIR must be a directory every worker sees (e.g. a gcsfuse mount of a
# GCS bucket or an NFS/Filestore mount): all workers write checkpoint shards
# there, worker 0 writes metrics. Rerunning `run` resumes from WORKDIR.
# Example:
#   launch/tpu_vm.sh run my-v4-32 us-central2-b /mnt/gcs/runs/base \
#     --config.data.video_glob='/mnt/gcs/k400/train/*.mp4'
set -euo pipefail
if [ $# -lt 3 ]; then
  sed -n '2,20p' "$0" >&2
  exit 2
fi
ACTION="$1"; TPU="$2"; ZONE="$3"; shift 3
REMOTE_DIR="${REMOTE_DIR:-vgmae_jax}"          # relative to $HOME on workers
ssh_all() {
  gcloud compute tpus tpu-vm ssh "$TPU" --zone="$ZONE" --worker=all \
    --command="$1"
}
case "$ACTION" in
  setup)
    cd "$(dirname "$0")/.."
    git archive --format=tar.gz -o /tmp/vgmae_jax_src.tar.gz HEAD
    gcloud compute tpus tpu-vm scp /tmp/vgmae_jax_src.tar.gz "$TPU":~/ \
      --zone="$ZONE" --worker=all
    JAX_VERSION="$(python3 -c 'import re;print(re.search(r"jax>=([0-9.]+)",open("setup.py").read()).group(1))')"
    ssh_all "mkdir -p ~/$REMOTE_DIR && tar xzf ~/vgmae_jax_src.tar.gz -C ~/$REMOTE_DIR \
      && cd ~/$REMOTE_DIR && python3 -m venv .venv \
      && .venv/bin/pip install -q -e '.[train]' 'jax[tpu]==$JAX_VERSION'"
    ;;
  run)
    if [ $# -lt 1 ]; then echo "run needs WORKDIR" >&2; exit 2; fi
    WORKDIR="$1"; shift
    EXTRA="$(printf ' %q' "$@")"
    CONFIG="${CONFIG:-configs/pretrain.py:base,dataset=video_files}"
    ssh_all "cd ~/$REMOTE_DIR && mkdir -p $(printf %q "$WORKDIR") && \
      TF_CPP_MIN_LOG_LEVEL=3 nohup .venv/bin/python -m vgmae_jax.main \
      --config=$(printf %q "$CONFIG") --workdir=$(printf %q "$WORKDIR") \
      --multihost=true$EXTRA > ~/vgmae_train.log 2>&1 & echo \$! > ~/vgmae_train.pid; \
      echo started on \$(hostname), log ~/vgmae_train.log"
    ;;
  stop)
    ssh_all "[ -f ~/vgmae_train.pid ] && kill -TERM \$(cat ~/vgmae_train.pid) || true"
    ;;
  *)
    echo "unknown action $ACTION (setup | run | stop)" >&2
    exit 2
    ;;
esac
