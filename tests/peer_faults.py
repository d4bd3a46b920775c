"""`python -m vgmae_jax.main` with one test fault (tests/test_dead_peer.py).

  VGMAE_TEST_DIE_BEFORE_RECORD=<process>:<step>: JAX process <process>
  SIGKILLs itself once orbax has committed checkpoint <step> and before its
  digest record is written (process 0 writes records), leaving a committed
  step without a record, as a death at that moment would.
Then runs `vgmae_jax.main` as `python -m` would.
"""
import os
import runpy
import signal

from vgmae_jax.train import checkpoint_digests


def _die_before_record(spec: str) -> None:
  process, step = (int(x) for x in spec.split(':'))
  make_record = checkpoint_digests.make_record

  def dying_make_record(record_step, *args, **kwargs):
    if record_step == step and int(os.environ['SLURM_PROCID']) == process:
      os.kill(os.getpid(), signal.SIGKILL)
    return make_record(record_step, *args, **kwargs)

  checkpoint_digests.make_record = dying_make_record


if __name__ == '__main__':
  if os.environ.get('VGMAE_TEST_DIE_BEFORE_RECORD'):
    _die_before_record(os.environ['VGMAE_TEST_DIE_BEFORE_RECORD'])
  runpy.run_module('vgmae_jax.main', run_name='__main__', alter_sys=True)
