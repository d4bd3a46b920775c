"""The smallest real pretraining configs, shared by the trainer tests."""

import functools
import os

import jax

from benchmarks.bench_train import FAST_CPU_COMPILE  # noqa: F401  (re-export)
from configs import pretrain

# XLA's default CPU compile (optimisation level 3, every LLVM pass), for the
# tests that compare two programs to float32 rounding: the suite otherwise
# compiles with conftest.FAST_COMPILE_FLAGS, whose unoptimised arithmetic
# rounds differently (e.g. 5e-5 vs 3e-5 on decoder gradients of up to 3).
OPTIMIZED_CPU_COMPILE = {'xla_backend_optimization_level': 3,
                         'xla_llvm_disable_expensive_passes': False}


def tiny_config(**overrides):
  """The smallest real model: 16x16, 8-px patches, 2 frames, 8 Gaussians."""
  config = pretrain.get_config('tiny')
  with config.unlocked():
    config.model.image_size = 16
    config.model.patch_size = 8
    config.model.num_frames = 2
    config.model.num_gaussians = 8
    config.model.render_tile_size = 16
    config.batch_size = 8
    config.total_steps = 4
    config.warmup_steps = 2
    config.log_every = 1
    config.checkpoint_every = 2
    config.eval_num_clips = 8
    config.track_eval.enabled = False
    config.track_eval.pretrained_checkpoint = ''
    config.track_eval.showcase_checkpoint = ''
    for key, value in overrides.items():
      config[key] = value
  return config


def micro_config(**overrides):
  """`tiny_config` with the 'micro' widths (one 32-wide block per side)."""
  config = tiny_config(**overrides)
  with config.unlocked():
    config.model.variant = 'micro'
  return config


def one_device_xla_flags():
  """This run's XLA_FLAGS without the forced device count (one CPU device).

  For the subprocesses and notebook kernels that run as a user would (one
  device); keeps the suite's fast-compile flags (conftest.py).
  """
  return ' '.join(f for f in os.environ.get('XLA_FLAGS', '').split()
                  if not f.startswith('--xla_force_host_platform_device_count'))


def init_params(module, rngs, *args, **kwargs):
  """`module.init(rngs, *args, **kwargs)` as one compiled program.

  Flax's eager `init` runs (and compiles) op by op: about 3x slower than one
  jitted program on CPU (32 s vs 10 s for the comparisons' tiny model).
  Keyword arguments (train=, method=, ...) are bound statically.
  """
  return jax.jit(functools.partial(module.init, **kwargs))(rngs, *args)
