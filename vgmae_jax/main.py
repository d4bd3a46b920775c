r"""Entry point: `python -m vgmae_jax.main --config=configs/pretrain.py:tiny
--workdir=DIR [--config.FIELD=VALUE ...]`.

Kept short on purpose (flax examples): parse flags, start the multi-process
runtime when the environment is a multi-host job, log the device layout and
call `train.trainer.train_and_evaluate`; a finished workdir is not rewritten
(one line says so, exit 0) and `--eval_only` reruns only the post-training
tracking evaluation on its newest checkpoint (`evals.post_training`). Bad
input is one line on stderr (`vgmae_jax.cli`; `--verbose` for tracebacks).
Multi-host: `--multihost=auto` (default)
calls `jax.distributed.initialize()` (which reads SLURM, Open MPI, TPU-VM and
JAX_COORDINATOR_ADDRESS settings itself) when one of those environments says
there is more than one process; `--multihost=true|false` forces it. A lost
peer ends every survivor within `config.peer_timeout_s` with one line and
exit code 75 (`train.interruptions`).
"""
from absl import flags
from absl import logging
import jax
from ml_collections import config_flags

from vgmae_jax import cli
from vgmae_jax.evals import post_training
from vgmae_jax.train import interruptions
from vgmae_jax.train import run_status
from vgmae_jax.train import sharding
from vgmae_jax.train import trainer

FLAGS = flags.FLAGS
flags.DEFINE_string('workdir', None, 'Run directory (checkpoints, metrics).')
flags.DEFINE_bool('eval_only', False,
                  'Only (re)run the post-training tracking evaluation on the '
                  "workdir's newest checkpoint.")
flags.DEFINE_enum('multihost', 'auto', ['auto', 'true', 'false'],
                  'Call jax.distributed.initialize() (auto: if the env shows '
                  'a multi-process job).')
config_flags.DEFINE_config_file(
    'config', None, 'Config file, e.g. configs/pretrain.py:tiny.',
    lock_config=True)
flags.mark_flags_as_required(['config', 'workdir'])


def main(argv):
  del argv  # cli.run rejects extra arguments
  watch = None
  if FLAGS.multihost == 'true' or (FLAGS.multihost == 'auto'
                                   and sharding.multihost_from_env()):
    watch = interruptions.initialize_multihost(FLAGS.config, FLAGS.workdir)
  with interruptions.watching(watch):
    _run()


def _run():
  """The run itself (in `main`, under the peer watch)."""
  try:  # Keep TensorFlow (data pipeline, summaries) off the accelerators.
    import tensorflow as tf  # pylint: disable=g-import-not-at-top
    tf.config.set_visible_devices([], 'GPU')
  except ImportError:
    pass
  logging.info('JAX process %d/%d, %d local / %d global devices (%s)',
               jax.process_index(), jax.process_count(),
               jax.local_device_count(), jax.device_count(),
               jax.devices()[0].platform)
  if FLAGS.eval_only:
    post_training.evaluate_only(
        FLAGS.config, FLAGS.workdir,
        after_training=post_training.evaluate_after_training)
  elif run_status.is_finished(FLAGS.config, FLAGS.workdir):
    print(run_status.finished_line(FLAGS.workdir), flush=True)
    return
  else:
    trainer.train_and_evaluate(
        FLAGS.config, FLAGS.workdir,
        after_training=post_training.evaluate_after_training)
  if jax.process_index() == 0:
    print(run_status.outputs_line(FLAGS.workdir), flush=True)


if __name__ == '__main__':
  jax.config.config_with_absl()
  cli.run(main)
