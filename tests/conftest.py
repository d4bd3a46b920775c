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
  * through JAX's persistent compilation cache, shared by the pytest-xdist
    workers and by the subprocesses the tests start, so a program that
    several tests build (the tiny train step, say) is compiled once per run.
    It lives in `$VGMAE_TEST_XLA_CACHE` (default: a per-user folder in the
    temp dir); keys include the program, the flags and the JAX version.
    The cache has a size limit, which makes JAX take a file lock around
    every read and write of it: without one an entry is written in place,
    and a worker that reads an executable another process is still writing
    deserialises a truncated one and crashes (a segfault in
    `get_executable_and_time`, an abort in `put_executable_and_time`).
    Only programs that take 0.2 s or more to compile are cached (below).
Set XLA_FLAGS or JAX_COMPILATION_CACHE_DIR yourself to override either.
"""
import getpass
import os
import tempfile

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
os.environ.setdefault('JAX_COMPILATION_CACHE_DIR', os.environ.get(
    'VGMAE_TEST_XLA_CACHE',
    os.path.join(tempfile.gettempdir(),
                 f'vgmae_jax_test_xla_cache_locked_{getpass.getuser()}')))
# A limit turns on JAX's locked reads and writes (the folder must hold no
# entries written without it: they lack the access-time files it reads).
os.environ.setdefault('JAX_COMPILATION_CACHE_MAX_SIZE', str(16 * 2**30))
# Cache the programs that take 0.2 s or more to compile. Most programs of a
# run are single eager ops (jit_add, jit_broadcast_in_dim, ...: 95% of the
# ~7000 a run made with no threshold) that compile in milliseconds; caching
# them cost more than compiling them (each write scans the whole folder under
# the lock), and every write serialises an executable, which has crashed a
# worker (a segfault in `executable.serialize()`) too.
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
