"""Where a pretraining workdir stands: finished runs, the post-training hook.

A workdir is *finished* when `final_metrics.json` holds the training keys
(`step` = config.total_steps and `wall_time_s`). `vgmae_jax.main` then says
so in one line and exits 0 instead of rewriting it; `--eval_only` reruns
only the post-training tracking evaluation (`run_post_training_eval`, the
trainer's hook; `evals.post_training.evaluate_only`) on the newest
checkpoint and merges its metrics into final_metrics.json.
A failing tracking evaluation raises `TrackEvalError` (after the training
outputs are written), so the job exits non-zero with a line saying how to
rerun only the evaluation.
"""
import json
import os
from typing import Any, Callable, Mapping

from absl import logging
import jax
import ml_collections

from vgmae_jax import cli

FINAL = 'final_metrics.json'
_OUTPUTS = ('final_metrics.json', 'metrics.jsonl', 'checkpoints',
            'track_eval', 'training_curve.png', 'reconstruction.png',
            'tensorboard')


class TrackEvalError(cli.ReportedError):
  """The post-training tracking evaluation failed (training is saved)."""


def read_final(workdir: str) -> dict[str, Any] | None:
  """final_metrics.json as a dict, or None if absent or unreadable."""
  path = os.path.join(workdir, FINAL)
  try:
    with open(path) as f:
      return json.load(f)
  except (OSError, ValueError):
    return None


def is_finished(config: ml_collections.ConfigDict, workdir: str) -> bool:
  """True if the training run in `workdir` reached config.total_steps."""
  final = read_final(workdir)
  return bool(final) and 'wall_time_s' in final and int(
      final.get('step', -1)) >= int(config.total_steps)


def finished_line(workdir: str) -> str:
  """The one line printed for a finished workdir."""
  final = read_final(workdir) or {}
  line = (f"{workdir} is finished (step {final.get('step')}); nothing "
          f'rewritten. Results: {os.path.join(workdir, FINAL)}. Pass '
          '--eval_only to rerun the tracking evaluation, or use a new '
          '--workdir.')
  if 'track_eval/error' in final:
    line += f" Its tracking evaluation failed: {final['track_eval/error']}."
  return line


def outputs_line(workdir: str) -> str:
  """'outputs in DIR: a, b, c' for the outputs that exist."""
  present = [name + ('/' if os.path.isdir(os.path.join(workdir, name))
                     else '')
             for name in _OUTPUTS
             if os.path.exists(os.path.join(workdir, name))]
  return f"outputs in {os.path.abspath(workdir)}: {', '.join(present)}"


def eval_failed_message(error: BaseException, workdir: str,
                        step: int) -> str:
  """The one line for a failed post-training tracking evaluation."""
  return (f'zero-shot tracking evaluation failed ({type(error).__name__}: '
          f'{error}); training is complete and its checkpoint (step {step} '
          f"in {os.path.join(workdir, 'checkpoints')}) is intact; rerun only "
          'the evaluation with the same command plus --eval_only.')


AfterTrainingFn = Callable[[ml_collections.ConfigDict, str, Any],
                           Mapping[str, Any] | None]


def run_post_training_eval(config: ml_collections.ConfigDict, workdir: str,
                           state: Any,
                           after_training: AfterTrainingFn | None = None
                           ) -> dict[str, Any] | None:
  """Optional zero-shot tracking eval after pretraining (the hook).

  If `config.track_eval.enabled` and `after_training` is given, calls
  `after_training(config, workdir, params)` (`python -m vgmae_jax.main`
  passes `evals.post_training.evaluate_after_training`; the trainer never
  imports the evaluator).

  Returns:
    The dict it returns (merged into final_metrics.json), or None.

  Raises:
    TrackEvalError: the eval failed (the caller writes the
      training results first, then lets the job fail).
  """
  if not config.track_eval.enabled:
    logging.info('Zero-shot tracking eval disabled (track_eval.enabled).')
    return None
  if after_training is None:
    logging.info('Skipping zero-shot tracking eval: no after_training '
                 'callback was passed.')
    return None
  try:
    result = after_training(config, workdir, state.params)
    return None if result is None else dict(result)
  except Exception as e:  # pylint: disable=broad-except
    logging.exception('Zero-shot tracking eval failed.')
    raise TrackEvalError(eval_failed_message(
        e, workdir, int(jax.device_get(state.step)))) from e


