"""Test setup (runs before JAX is imported): CPU only, 8 forced CPU devices.

The suite is bound by XLA's CPU compiles, so it compiles
  * without XLA's expensive backend optimisations (`FAST_COMPILE_FLAGS`: the
    programs compute the same values, they are only compiled faster and run
    a little slower), and
  * through JAX's persistent compilation cache, shared by the pytest-xdist
    workers and by the subprocesses the tests start, so a program that
    several tests build (the tiny train step, say) is compiled once per run.
    It lives in `$VGMAE_TEST_XLA_CACHE` (default: a per-user folder in the
    temp dir); keys include the program, the flags and the JAX version.
Set XLA_FLAGS or JAX_COMPILATION_CACHE_DIR yourself to override either.
"""
import getpass
import os
import tempfile

FAST_COMPILE_FLAGS = ('--xla_backend_optimization_level=0 '
                      '--xla_llvm_disable_expensive_passes=true')

os.environ.setdefault(
    'XLA_FLAGS',
    f'--xla_force_host_platform_device_count=8 {FAST_COMPILE_FLAGS}')
os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '3')
os.environ.setdefault('JAX_PLATFORMS', 'cpu')
os.environ.setdefault('JAX_COMPILATION_CACHE_DIR', os.environ.get(
    'VGMAE_TEST_XLA_CACHE',
    os.path.join(tempfile.gettempdir(),
                 f'vgmae_jax_test_xla_cache_{getpass.getuser()}')))
# Cache every program, however small or quick to compile.
os.environ.setdefault('JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS', '0')
os.environ.setdefault('JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES', '0')

import jax  # noqa: E402  pylint: disable=g-import-not-at-top

jax.config.update('jax_platforms', 'cpu')


def pytest_configure(config):
  config.addinivalue_line('markers', 'slow: tests slower than ~10 s')
