"""A failing tracking eval fails the job; a finished workdir is not rewritten."""
import json
import os

import pytest

from vgmae_jax.evals import post_training
from vgmae_jax.train import checkpointing
from vgmae_jax.train import run_status
from vgmae_jax.train import trainer

import tiny_configs
from test_train import fake_pipeline  # pylint: disable=unused-import


@pytest.mark.slow
def test_failed_eval_fails_finished_run_untouched_eval_only(
    tmp_path, fake_pipeline, monkeypatch):
  config = tiny_configs.tiny_config(total_steps=2, checkpoint_every=2)
  with config.unlocked():
    config.track_eval.enabled = True
  workdir = str(tmp_path)

  def broken(config, workdir, params):
    raise ValueError('no videos')

  with pytest.raises(run_status.TrackEvalError, match=(
      r'^zero-shot tracking evaluation failed \(ValueError: no videos\); '
      r'training is complete and its checkpoint \(step 2 in .*checkpoints\) '
      r'is intact; rerun only the evaluation with the same command plus '
      r'--eval_only\.$')):
    trainer.train_and_evaluate(config, workdir, after_training=broken)
  final_path = os.path.join(workdir, 'final_metrics.json')
  final = json.load(open(final_path))
  assert final['step'] == 2 and 'wall_time_s' in final
  assert final['track_eval/error'] == 'ValueError: no videos'
  with checkpointing.Checkpointer(os.path.join(workdir, 'checkpoints'),
                                  read_only=True) as ckpt:
    assert ckpt.all_steps() == [2]
  # A rerun of the finished workdir rewrites nothing.
  assert run_status.is_finished(config, workdir)
  assert 'is finished (step 2)' in run_status.finished_line(workdir)
  before = open(final_path).read()
  mtime = os.path.getmtime(final_path)
  state = trainer.train_and_evaluate(config, workdir)
  assert int(state.step) == 2
  assert open(final_path).read() == before
  assert os.path.getmtime(final_path) == mtime
  # --eval_only: reruns only the evaluation and merges its metrics.
  seen = []

  def working(config, workdir, params):
    seen.append(params)
    return {'track_eval/zero_shot/average_jaccard': 0.5}

  post_training.evaluate_only(config, workdir, after_training=working)
  final = json.load(open(final_path))
  assert len(seen) == 1 and 'track_eval/error' not in final
  assert final['track_eval/zero_shot/average_jaccard'] == 0.5
  assert final['wall_time_s'] == json.loads(before)['wall_time_s']
  line = run_status.outputs_line(workdir)
  assert line.startswith('outputs in ') and 'final_metrics.json' in line
