#!/usr/bin/env bash
# README command two: installs into ./.venv if needed, then runs the test suite on CPU.
# Extra arguments go to pytest, e.g. `bash run_tests.sh -m "not slow"`.
# Tests run in parallel on every CPU core (pytest-xdist; PYTEST_WORKERS=0 runs them in
# this process); the 25 slowest are listed at the end.
# Without arguments the suite runs in two parts: the tests marked `multidevice` on 8
# forced CPU devices, then the rest on one device (XLA compiles each program for every
# device of its mesh, so one device compiles faster; tests/conftest.py). With arguments,
# one run on 8 devices. On 2 CPU cores: 15 to 30 min in all after the first install.
set -euo pipefail
cd "$(dirname "$0")"
source launch/setup_venv.sh train,test,photos,lk
export TF_CPP_MIN_LOG_LEVEL=3
pytest_args=(-q -n "${PYTEST_WORKERS:-auto}" --durations=25)
if [ "$#" -gt 0 ]; then
  exec python -m pytest "${pytest_args[@]}" tests "$@"
fi
# A part whose only failures are tests that killed their worker (a native crash
# inside XLA; tests/conftest.py) reruns those tests once, in a fresh process.
rerun_file="$(mktemp)"
trap 'rm -f "$rerun_file"' EXIT
run_part() {  # run_part DEVICES PYTEST_ARGS...
  local devices="$1"; shift
  : > "$rerun_file"
  if VGMAE_TEST_DEVICES="$devices" VGMAE_TEST_RERUN_FILE="$rerun_file" \
      python -m pytest "${pytest_args[@]}" "$@" tests; then
    return 0
  fi
  if [ ! -s "$rerun_file" ]; then
    return 1
  fi
  echo "rerunning, once, the tests whose worker crashed:"; cat "$rerun_file"
  mapfile -t crashed < "$rerun_file"
  VGMAE_TEST_DEVICES="$devices" python -m pytest -q -n 0 "${crashed[@]}"
}
status=0   # both parts run; the script fails if either does
run_part 8 -m multidevice || status=$?
run_part 1 -m "not multidevice" || status=$?
exit "$status"
