"""The smallest real pretraining configs, shared by the trainer tests."""

from configs import pretrain

# Per-compile XLA options that roughly halve a CPU compile of a train step
# (LLVM at -O0); the program computes the same function. For tests whose
# time is compile-bound: `jit_fn.lower(...).compile(FAST_CPU_COMPILE)`.
FAST_CPU_COMPILE = {'xla_backend_optimization_level': 0,
                    'xla_llvm_disable_expensive_passes': True}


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
    for key, value in overrides.items():
      config[key] = value
  return config


def micro_config(**overrides):
  """`tiny_config` with the 'micro' widths (one 32-wide block per side)."""
  config = tiny_config(**overrides)
  with config.unlocked():
    config.model.variant = 'micro'
  return config
