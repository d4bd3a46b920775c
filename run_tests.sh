#!/usr/bin/env bash
# README command two: installs into ./.venv if needed, then runs the test suite on CPU.
# Extra arguments go to pytest, e.g. `bash run_tests.sh -m "not slow"`.
# Tests run in parallel on every CPU core (pytest-xdist; PYTEST_WORKERS=0 runs them in
# this process); the 25 slowest are listed at the end.
set -euo pipefail
cd "$(dirname "$0")"
source launch/setup_venv.sh train,test,photos,lk
export TF_CPP_MIN_LOG_LEVEL=3
python -m pytest -q -n "${PYTEST_WORKERS:-auto}" --durations=25 tests "$@"
