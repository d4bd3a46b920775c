"""Test setup (runs before JAX is imported): CPU only, forced CPU devices.

Devices: `$VGMAE_TEST_DEVICES` forced host CPU devices (default 8). Tests
that need more than one device are marked `multidevice` and fail (never
skip) with fewer than 8. run_tests.sh runs them on 8 devices and the rest on
one, since XLA compiles every program for all the devices a mesh spans and
most tests do not need more than one (the lr=1e30 finite-guard test, two
tiny trainings: 96 s on one device, 143 s on 8, on 2 shared CPU cores).

The suite is bound by XLA's CPU compiles, so it compiles
  * without XLA's expensive backend optimisations (`FAST_COMPILE_FLAGS`: the
    programs compute the same values, they are only compiled faster and run
    a little slower), and
  * without JAX's persistent compilation cache, unless
    `$VGMAE_TEST_XLA_CACHE` names a folder for it (then shared by the
    pytest-xdist workers and the subprocesses the tests start, locked by a
    size limit, and holding the programs that take 0.2 s or more to
    compile). Off by default: it did not make a fresh run faster on 2 CPU
    cores (both fresh runs, with it and without it, had 28% of the tests
    done after ~10 min; the run without it took 30 min), and each write
    serialises an executable, one more place where XLA has crashed a
    worker (below).
Set XLA_FLAGS or JAX_COMPILATION_CACHE_DIR yourself to override either.
"""
import os

import pytest

FAST_COMPILE_FLAGS = ('--xla_backend_optimization_level=0 '
                      '--xla_llvm_disable_expensive_passes=true')

MULTI_DEVICES = 8
NUM_DEVICES = int(os.environ.get('VGMAE_TEST_DEVICES', str(MULTI_DEVICES)))

os.environ.setdefault(
    'XLA_FLAGS',
    f'--xla_force_host_platform_device_count={NUM_DEVICES} '
    f'{FAST_COMPILE_FLAGS}')
os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '3')
os.environ.setdefault('JAX_PLATFORMS', 'cpu')
if os.environ.get('VGMAE_TEST_XLA_CACHE'):
  os.environ.setdefault('JAX_COMPILATION_CACHE_DIR',
                        os.environ['VGMAE_TEST_XLA_CACHE'])
  # A limit turns on JAX's locked reads and writes: without one an entry is
  # written in place, and a worker reading an entry another process is still
  # writing deserialises a truncated executable. (The folder must hold no
  # entries written without a limit: they lack the access-time files it
  # reads.)
  os.environ.setdefault('JAX_COMPILATION_CACHE_MAX_SIZE', str(16 * 2**30))
  # Single eager ops (jit_add, ...: 95% of a run's programs) compile in
  # milliseconds; caching them costs more than compiling them.
  os.environ.setdefault('JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS', '0.2')
  os.environ.setdefault('JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES', '0')

import jax  # noqa: E402  pylint: disable=g-import-not-at-top

jax.config.update('jax_platforms', 'cpu')


def pytest_configure(config):
  config.addinivalue_line('markers', 'slow: tests slower than ~10 s')
  config.addinivalue_line(
      'markers', f'multidevice: needs {MULTI_DEVICES} (forced CPU) devices')


def pytest_runtest_setup(item):
  if (item.get_closest_marker('multidevice')
      and jax.device_count() < MULTI_DEVICES):
    pytest.fail(f'{item.nodeid} needs {MULTI_DEVICES} devices, this run has '
                f'{jax.device_count()}: run it with VGMAE_TEST_DEVICES='
                f'{MULTI_DEVICES} (the default)', pytrace=False)


# Worker crashes. A native crash inside XLA's CPU compiler kills a
# pytest-xdist worker now and then (a segfault in `backend_compile_and_load`
# or `executable.serialize()`, in a different test from run to run; each
# passes alone). With `$VGMAE_TEST_RERUN_FILE` set, the controller writes there
# the tests whose worker died, but only when they are the run's only failures;
# run_tests.sh then reruns those once, in a fresh process. A test that fails
# any other way is never rerun.
_FAILED: set[str] = set()
_CRASHED: set[str] = set()


@pytest.hookimpl(optionalhook=True)
def pytest_handlecrashitem(crashitem, report, sched):  # pylint: disable=unused-argument
  _CRASHED.add(crashitem)


def pytest_runtest_logreport(report):
  if report.failed:
    _FAILED.add(report.nodeid)


def pytest_sessionfinish(session, exitstatus):  # pylint: disable=unused-argument
  path = os.environ.get('VGMAE_TEST_RERUN_FILE')
  if path and not hasattr(session.config, 'workerinput'):  # the controller
    with open(path, 'w') as f:
      if _CRASHED and _FAILED <= _CRASHED:
        f.write('\n'.join(sorted(_CRASHED)) + '\n')
