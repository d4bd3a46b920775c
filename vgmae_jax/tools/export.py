r"""Exports a training checkpoint as a release file: `.npz` params + `.json` config.

  python -m vgmae_jax.tools.export --checkpoint=/tmp/tiny_run \
      --out=pretrained/tiny_2frame.npz [--step=-1]

Writes `<out>.npz` (flat '/'-joined keys, no pickle; `checkpointing.export_npz`)
and `<out>.json` (the pretraining config, plus the `.npz`'s size and sha256
under `release_digest`, checked whenever the `.npz` is loaded), the pair
`loading.load_model` reads without any other argument, e.g.
`--config.checkpoint=<out>.npz` for `python -m vgmae_jax.evals.evaluator` or
`track_eval.pretrained_checkpoint` for the trainer. Only the model parameters are kept (no optimiser state), so the files
are small and load on any device count. The checkpoint is read only if it
passes its integrity check (the newest that does, for --step=-1).
"""
import os

from absl import flags

from vgmae_jax import cli
from vgmae_jax.evals import loading
from vgmae_jax.train import checkpoint_digests
from vgmae_jax.train import checkpointing


def export_checkpoint(checkpoint: str, out: str, *, step: int = -1) -> str:
  """Writes `out` (.npz) and its `.json` config; returns the .npz path.

  Args:
    checkpoint: a training workdir, checkpoint directory or .npz
      (`loading.load_model`).
    out: output path; '.npz' is appended if missing.
    step: checkpoint step, -1 = newest.
  """
  if not out.endswith('.npz'):
    out += '.npz'
  config, _, params = loading.load_model(checkpoint, step=step)
  checkpointing.export_npz(params, out)
  checkpoint_digests.write_release_json(out, config.to_dict())
  return out


def main(argv):
  del argv  # cli.run rejects extra arguments
  cli.require_path('checkpoint', flags.FLAGS.checkpoint,
                   'training workdir, checkpoint directory or .npz')
  out_dir = os.path.dirname(os.path.abspath(flags.FLAGS.out))
  if os.path.exists(out_dir) and not os.path.isdir(out_dir):
    raise cli.UsageError(f'--out: {out_dir!r} is not a directory')
  path = export_checkpoint(flags.FLAGS.checkpoint, flags.FLAGS.out,
                           step=flags.FLAGS.step)
  print(f'wrote {path} ({os.path.getsize(path) / 2**20:.1f} MiB) and '
        f'{path[:-4]}.json')


if __name__ == '__main__':
  flags.DEFINE_string('checkpoint', None, 'training workdir, checkpoint '
                      'directory or .npz')
  flags.DEFINE_string('out', None, 'output .npz path')
  flags.DEFINE_integer('step', -1, 'checkpoint step (-1 = newest)')
  flags.mark_flags_as_required(['checkpoint', 'out'])
  cli.run(main)
