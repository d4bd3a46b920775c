#!/usr/bin/env bash
# README command two: installs into ./.venv if needed, then runs the test suite on CPU.
# Extra arguments go to pytest, e.g. `bash run_tests.sh -m "not slow"`.
# Tests run in parallel on every CPU core (pytest-xdist; PYTEST_WORKERS=0 runs them in
# this process); the 25 slowest are listed at the end.
# Without arguments the suite runs in two parts: the tests marked `multidevice` on 8
# forced CPU devices, then the rest on one device (XLA compiles each program for every
# device of its mesh, so one device compiles faster; tests/conftest.py). With arguments,
# one run on 8 devices. On 2 CPU cores: 0.3 + 7.4 min (quiet) to ~15 min in all after the
# first install.
set -euo pipefail
cd "$(dirname "$0")"
source launch/setup_venv.sh train,test,photos,lk
export TF_CPP_MIN_LOG_LEVEL=3
pytest_args=(-q -n "${PYTEST_WORKERS:-auto}" --durations=25)
if [ "$#" -gt 0 ]; then
  exec python -m pytest "${pytest_args[@]}" tests "$@"
fi
status=0   # both parts run; the script fails if either does
VGMAE_TEST_DEVICES=8 python -m pytest "${pytest_args[@]}" -m multidevice tests || status=$?
VGMAE_TEST_DEVICES=1 python -m pytest "${pytest_args[@]}" -m "not multidevice" tests \
  || status=$?
exit "$status"
