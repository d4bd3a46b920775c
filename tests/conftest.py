"""Test setup: 8 forced CPU devices (set before JAX is imported), TF off the GPU."""
import os

os.environ.setdefault('XLA_FLAGS', '--xla_force_host_platform_device_count=8')
os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '3')
os.environ.setdefault('JAX_PLATFORMS', 'cpu')

import jax  # noqa: E402  pylint: disable=g-import-not-at-top

jax.config.update('jax_platforms', 'cpu')


def pytest_configure(config):
  config.addinivalue_line('markers', 'slow: tests slower than ~10 s')
