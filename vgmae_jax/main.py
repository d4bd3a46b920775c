r"""Entry point: `python -m vgmae_jax.main --config=configs/pretrain.py:tiny
--workdir=DIR [--config.FIELD=VALUE ...]`.

Kept short on purpose (flax examples): parse flags, start the multi-process
runtime when the environment is a multi-host job, log the device layout and
call `train.train_and_evaluate` with the evaluator's post-training tracking
hook (`evaluate.evaluate_after_training`). Multi-host: `--multihost=auto`
(default) calls `jax.distributed.initialize()` (which reads SLURM, Open MPI, TPU-VM and
JAX_COORDINATOR_ADDRESS settings itself) when one of those environments says
there is more than one process; `--multihost=true|false` forces it.
"""
from absl import app
from absl import flags
from absl import logging
import jax
from ml_collections import config_flags

from vgmae_jax import evaluate
from vgmae_jax import sharding
from vgmae_jax import train

FLAGS = flags.FLAGS
flags.DEFINE_string('workdir', None, 'Run directory (checkpoints, metrics).')
flags.DEFINE_enum('multihost', 'auto', ['auto', 'true', 'false'],
                  'Call jax.distributed.initialize() (auto: if the env shows '
                  'a multi-process job).')
config_flags.DEFINE_config_file(
    'config', None, 'Config file, e.g. configs/pretrain.py:tiny.',
    lock_config=True)
flags.mark_flags_as_required(['config', 'workdir'])


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'Unexpected arguments: {argv[1:]}')
  if FLAGS.multihost == 'true' or (FLAGS.multihost == 'auto'
                                   and sharding.multihost_from_env()):
    jax.distributed.initialize()
  try:  # Keep TensorFlow (data pipeline, summaries) off the accelerators.
    import tensorflow as tf  # pylint: disable=g-import-not-at-top
    tf.config.set_visible_devices([], 'GPU')
  except ImportError:
    pass
  logging.info('JAX process %d/%d, %d local / %d global devices (%s)',
               jax.process_index(), jax.process_count(),
               jax.local_device_count(), jax.device_count(),
               jax.devices()[0].platform)
  train.train_and_evaluate(
      FLAGS.config, FLAGS.workdir,
      after_training=evaluate.evaluate_after_training)


if __name__ == '__main__':
  jax.config.config_with_absl()
  app.run(main)
