#!/usr/bin/env bash
# Creates ./.venv (if missing) and installs vgmae_jax with the given extras.
# Usage: source launch/setup_venv.sh [extras]   (default extras: train,test)
# Idempotent: a stamp file records the hash of setup.py, so re-runs are fast.
set -euo pipefail
EXTRAS="${1:-train,test}"
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="${PYTHON:-python3}"
if [ ! -x "$ROOT/.venv/bin/python" ]; then
  "$PY" -m venv "$ROOT/.venv"
fi
STAMP="$ROOT/.venv/.vgmae_stamp_${EXTRAS//,/_}"
HASH="$(sha256sum "$ROOT/setup.py" | cut -d' ' -f1)"
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$HASH" ]; then
  "$ROOT/.venv/bin/python" -m pip install -q --upgrade pip
  "$ROOT/.venv/bin/python" -m pip install -q -e "$ROOT[$EXTRAS]"
  echo "$HASH" > "$STAMP"
fi
export PATH="$ROOT/.venv/bin:$PATH"
