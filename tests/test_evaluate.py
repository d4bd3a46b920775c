"""Tests for the evaluation entry point, protocols and video tracking CLI.

A tiny Video-GMAE (32 x 32, 4 frames, 16 Gaussians, random init) stands in
for a trained model: the tests check plumbing, layouts and bookkeeping, not
tracking quality (that is `test_tracking.py` on constructed scenes).
"""
import csv
import functools
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from configs import eval_tapvid
from configs import pretrain
from vgmae_jax.data import synthetic
from vgmae_jax import evals
from vgmae_jax.evals import evaluator
from vgmae_jax.evals import post_training
from vgmae_jax.evals import protocols
from vgmae_jax.evals import result_files
from vgmae_jax import models
from vgmae_jax import tracker
from vgmae_jax.tools import track_video
from vgmae_jax.train import checkpointing
from vgmae_jax.viz import media_io

import tiny_configs

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@functools.lru_cache(maxsize=1)
def tiny_model():
  config = pretrain.get_config('tiny')
  config.unlock()
  config.model.image_size = 32
  config.model.patch_size = 8
  config.model.num_frames = 4
  config.model.num_gaussians = 16
  config.track_eval.showcase_checkpoint = ''  # tested on its own below
  config.lock()
  model = models.create_model(config.model_name, config.model)
  video = np.zeros((1, 4, 32, 32, 3), np.float32)
  key = jax.random.PRNGKey(0)
  params = jax.jit(lambda k: model.init({'params': k, 'masking': k}, video,
                                        train=False))(key)['params']
  return config, model, params


def static_example(num_frames=12, num_points=5, size=64):
  """A static video whose gt tracks never move; some occluded at frame 0."""
  rng = np.random.default_rng(0)
  xy = rng.uniform(4, size - 4, (num_points, 1, 2))
  occluded = np.zeros((num_points, num_frames), bool)
  occluded[0, :3] = True  # track 0 appears at frame 3
  return {
      'video': np.full((1, num_frames, size, size, 3), -0.2, np.float32),
      'query_points': np.concatenate(
          [np.zeros((num_points, 1)), xy[:, 0, ::-1]], -1)[None].astype(
              np.float32),
      'target_points': np.repeat(xy, num_frames, 1)[None].astype(np.float32),
      'occluded': occluded[None],
      'video_name': 'static',
  }


def test_zero_motion_tapvid_protocol_matches_direct_metrics():
  example = synthetic.generate_video(5, num_frames=8, resolution=64,
                                     num_points=20)
  evaluation = protocols.evaluate_examples(
      [example], protocols.make_trackers(['zero_motion']),
      protocol='tapvid', query_mode='first', resolution=64)
  converted = protocols.as_eval_example(example, 'first', 64)
  q = converted['query_points']
  tracks = np.repeat(q[:, :, None, ::-1][..., :2], 8, axis=2)
  direct = evals.compute_tapvid_metrics(
      q, converted['occluded'], converted['target_points'],
      np.zeros_like(converted['occluded']), tracks, 'first')
  row = evaluation['rows']['zero_motion'][0]
  for name, value in direct.items():
    np.testing.assert_allclose(row[name], value[0])
  assert evaluation['header'] == {
      'protocol': 'tapvid', 'query_mode': 'first', 'resolution': '64x64',
      'num_videos': 1, 'window': None, 'score_frames': None}


def test_paper_protocol_windows_and_scoring():
  example = static_example(num_frames=12)
  calls = []

  def zero_motion(video, queries):
    calls.append((video.shape[0], queries.copy()))
    return protocols.make_trackers(['zero_motion'])['zero_motion'](video,
                                                                   queries)

  evaluation = protocols.evaluate_examples(
      [example], {'zero_motion': zero_motion}, protocol='paper', window=4,
      score_frames=3)
  # Windows [0,4), [4,8), [8,12): track 0 is occluded at frame 0 only.
  assert [c[0] for c in calls] == [4, 4, 4]
  assert [len(c[1]) for c in calls] == [4, 5, 5]
  assert all((c[1][:, 0] == 0).all() for c in calls)
  row = evaluation['rows']['zero_motion'][0]
  assert row['num_queries'] == 14
  # Static gt and always-visible predictions: every point within 1 px, and
  # track 0's frames 1-2 of window 0 (occluded, not queried) are not scored.
  assert row['average_jaccard'] == 1.0 and row['occlusion_accuracy'] == 1.0
  assert evaluation['header']['query_mode'] == 'window_first'


@pytest.mark.slow
def test_run_zero_shot_eval_side_by_side(tmp_path):
  config, model, params = tiny_model()
  examples = [dict(synthetic.generate_video(i, num_frames=7, resolution=64,
                                            num_points=12),
                   video_name=f'v{i}') for i in range(2)]
  seen = []
  evaluation = protocols.run_zero_shot_eval(
      model, params, config.model, examples, query_mode='strided',
      resolution=64, flow_source='weights',
      on_video=lambda i, ex, res: seen.append((i, ex, res)))
  assert set(evaluation['means']) == {'zero_shot', 'zero_motion'}
  for name in ('zero_shot', 'zero_motion'):
    means = evaluation['means'][name]
    assert set(means) == set(evals.tapvid_metrics.METRIC_NAMES)
    assert 0.0 <= means['occlusion_accuracy'] <= 1.0
    rows = evaluation['rows'][name]
    assert [r['video_name'] for r in rows] == ['v0', 'v1']
  result = seen[0][2]['zero_shot']
  q = len(result['query_points'])
  assert result['pred_tracks'].shape == (q, 7, 2)
  assert np.isfinite(result['pred_tracks']).all()
  # Outputs: CSV + JSON + per-video npz re-scores to the same numbers.
  outdir = tmp_path / 'out'
  result_files.write_metrics(str(outdir), evaluation, {'dataset': 'synthetic'})
  path = tmp_path / 'pred.npz'
  result_files.save_predictions(str(path), result, evaluation['header'], 'v0')
  with np.load(path) as data:
    assert str(data['protocol']) == 'tapvid'
    assert str(data['resolution']) == '64x64'
    rescored = protocols.score({k: data[k] for k in data.files} | {
        'metric_mode': str(data['metric_mode'])})
  for key, value in rescored.items():
    np.testing.assert_allclose(value, evaluation['rows']['zero_shot'][0][key])
  summary = json.loads((outdir / 'metrics.json').read_text())
  assert summary['header']['protocol'] == 'tapvid'
  assert summary['header']['query_mode'] == 'strided'
  with open(outdir / 'metrics_zero_shot.csv') as f:
    rows = list(csv.DictReader(f))
  assert rows[0]['protocol'] == 'tapvid' and rows[0]['resolution'] == '64x64'
  assert 'zero_shot' in (outdir / 'summary.txt').read_text()


def export_tiny(tmp_path):
  config, _, params = tiny_model()
  path = str(tmp_path / 'tiny.npz')
  checkpointing.export_npz(params, path)
  with open(path[:-4] + '.json', 'w') as f:
    f.write(config.to_json_best_effort())
  return path


@pytest.mark.slow
def test_evaluate_cli_writes_named_outputs(tmp_path):
  checkpoint = export_tiny(tmp_path)
  config = eval_tapvid.get_config(
      'dataset=synthetic,protocol=tapvid,query_mode=first,runlocal')
  config.unlock()
  config.checkpoint = checkpoint
  config.num_videos = 1
  config.synthetic_num_frames = 6
  config.synthetic_num_points = 8
  config.resolution = 64
  config.flow_source = 'weights'
  config.lock()
  evaluation = evaluator.evaluate(config, str(tmp_path / 'eval'))
  outdir = tmp_path / 'eval' / 'synthetic_tapvid_first_64x64'
  assert evaluation['outdir'] == str(outdir)
  for name in ('metrics_zero_shot.csv', 'metrics_zero_motion.csv',
               'metrics.json', 'summary.txt',
               'predictions/zero_shot/0000.npz',
               'predictions/zero_motion/0000.npz',
               'overlays/0000_zero_shot.png', 'overlays/0000_zero_shot.mp4'):
    assert (outdir / name).is_file(), name
  header = json.loads((outdir / 'metrics.json').read_text())['header']
  assert header['model_resolution'] == 32 and header['model_window'] == 4
  assert header['dataset'] == 'synthetic'


def test_create_examples_synthetic_first_video():
  config = eval_tapvid.get_config('dataset=synthetic,runlocal')
  with config.unlocked():
    config.num_videos = 2
    config.synthetic_num_frames = 4
    config.synthetic_num_points = 6
    config.resolution = 32
  default = list(evaluator.create_examples(config))
  with config.unlocked():
    config.synthetic_first_video = 1
  later = list(evaluator.create_examples(config))
  assert len(later) == 2
  # Video 1 of the default set is the first of the offset set.
  np.testing.assert_array_equal(later[0]['video'], default[1]['video'])
  assert not np.array_equal(later[0]['video'], default[0]['video'])


def test_eval_config_builds_and_locks():
  for arg in (None, 'dataset=davis,protocol=paper',
              'dataset=kubric,query_mode=random,tracker=zero_motion'):
    config = eval_tapvid.get_config(arg)
    with pytest.raises(AttributeError):
      config.not_a_field = 1
  with pytest.raises(ValueError, match='unknown key'):
    eval_tapvid.get_config('datasett=davis')


def test_bad_protocol_and_tracker():
  with pytest.raises(ValueError, match='protocol'):
    protocols.evaluate_examples([], {}, protocol='nope')
  with pytest.raises(ValueError, match='tracker'):
    protocols.make_trackers(['readout_v9'])
  with pytest.raises(ValueError, match='needs a model'):
    protocols.make_trackers(['zero_shot'])


def test_grid_and_points_csv(tmp_path):
  q = tracker.grid_queries(2, 40, 80, frame=3)
  np.testing.assert_allclose(q, [[3, 10, 20], [3, 10, 60], [3, 30, 20],
                                 [3, 30, 60]])
  path = tmp_path / 'p.csv'
  path.write_text('x,y,t\n1.5,2.5,0\n3,4,7\n')
  np.testing.assert_allclose(track_video.read_points_csv(str(path)),
                             [[0, 2.5, 1.5], [7, 4, 3]])
  path.write_text('a,b\n1,2\n')
  with pytest.raises(ValueError, match='t, x, y'):
    track_video.read_points_csv(str(path))


@pytest.mark.slow
def test_track_video_end_to_end(tmp_path):
  config, model, params = tiny_model()
  frames = synthetic.generate_video(3, num_frames=9, resolution=(48, 64),
                                    num_points=0)['video']
  video = str(tmp_path / 'in.mp4')
  media_io.save_video(frames, video, fps=5)
  lazy = track_video.VideoFrames(video, 32, 32, keep=4)
  assert lazy.shape == (9, 32, 32, 3)
  np.testing.assert_array_equal(lazy[2:5][1], lazy[3:4][0])  # restart path
  point_tracker = tracker.make_tracker(config, model, params,
                                       flow_source='weights')
  result = track_video.track_file(
      video, np.array([[4, 20.0, 30.0], [0, 5.5, 7.5]]), point_tracker,
      str(tmp_path / 'out'), overlay='gif')
  assert result['tracks'].shape == (2, 9, 2)
  np.testing.assert_allclose(result['tracks'][0, 4], [30.0, 20.0], atol=1e-3)
  with np.load(tmp_path / 'out' / 'tracks.npz') as data:
    assert data['tracks'].shape == (2, 9, 2)
    np.testing.assert_allclose(data['points'], data['tracks'] / [64, 48])
    np.testing.assert_array_equal(data['video_size'], [48, 64])
  lines = (tmp_path / 'out' / 'tracks.csv').read_text().splitlines()
  assert lines[0] == 'query,frame,x,y,occluded' and len(lines) == 1 + 18
  assert (tmp_path / 'out' / 'overlay.gif').stat().st_size > 0


def test_track_video_imports_no_tensorflow():
  code = ('import sys; import vgmae_jax.tools.track_video; '
          'import vgmae_jax.evals.loading, vgmae_jax.evals.protocols; '
          "assert 'tensorflow' not in sys.modules, 'tensorflow imported'; "
          "print('ok')")
  out = subprocess.run([sys.executable, '-c', code], cwd=REPO,
                       capture_output=True, text=True, timeout=300,
                       env={**os.environ, 'JAX_PLATFORMS': 'cpu'})
  assert out.returncode == 0, out.stderr[-2000:]
  assert out.stdout.strip().endswith('ok')


@pytest.mark.slow
def test_track_video_cli_in_subprocess_without_tensorflow(tmp_path):
  checkpoint = export_tiny(tmp_path)
  frames = synthetic.generate_video(4, num_frames=6, resolution=40,
                                    num_points=0)['video']
  video = str(tmp_path / 'in.mp4')
  media_io.save_video(frames, video, fps=5)
  out = str(tmp_path / 'out')
  argv = ['track_video', f'--checkpoint={checkpoint}', f'--video={video}',
          '--grid=3', f'--out={out}', '--flow_source=weights']
  code = ('import sys; from absl import flags; '
          'from vgmae_jax.tools import track_video; '
          f'flags.FLAGS({argv!r}); track_video.main([sys.argv[0]]); '
          "assert 'tensorflow' not in sys.modules, 'tensorflow imported'; "
          "print('ok')")
  result = subprocess.run([sys.executable, '-c', code], cwd=REPO,
                          capture_output=True, text=True, timeout=600,
                          env={**os.environ, 'JAX_PLATFORMS': 'cpu'})
  assert result.returncode == 0, result.stderr[-3000:]
  assert result.stdout.strip().endswith('ok')
  # A synthetic-scene model tracks with the paper's blend unless told.
  assert "tracking with beta=0.3 (the checkpoint's default)" in result.stderr
  with np.load(os.path.join(out, 'tracks.npz')) as data:
    assert data['tracks'].shape == (9, 6, 2)
  assert os.path.getsize(os.path.join(out, 'overlay.mp4')) > 0


@pytest.mark.slow
def test_evaluate_after_training_hook(tmp_path):
  config, _, params = tiny_model()
  config = config.copy_and_resolve_references()
  with config.unlocked():
    config.data.synthetic_num_frames = 5
    config.track_eval.num_videos = 1
    config.track_eval.pretrained_checkpoint = ''
  out = post_training.evaluate_after_training(config, str(tmp_path), params)
  assert {k.split('/')[1] for k in out} == {'zero_shot', 'zero_motion'}
  assert (tmp_path / 'track_eval' / 'synthetic_tapvid_strided_256x256' /
          'metrics.json').is_file()


@pytest.mark.slow
def test_showcase_tracks_a_checkpoint_on_its_own_training_data(tmp_path,
                                                             capsys):
  # The demo pictures the shipped checkpoint: a checkpoint named by
  # track_eval.showcase_checkpoint is tracked on held-out videos like ITS
  # training data (here photo validation videos), with its own beta.
  config, _, params = tiny_model()
  photo = config.copy_and_resolve_references()
  with photo.unlocked():
    photo.data.dataset = 'photos'
  npz = str(tmp_path / 'photo_model.npz')
  checkpointing.export_npz(params, npz)
  with open(npz[:-4] + '.json', 'w') as f:
    json.dump(photo.to_dict(), f)
  with config.unlocked():
    config.track_eval.showcase_checkpoint = npz
    config.track_eval.showcase_videos = 1
  out = post_training.evaluate_showcase(config, str(tmp_path / 'w'))
  printed = capsys.readouterr().out
  assert f'showcase: {npz} on 1 held-out photos videos (beta 0, strided)' in (
      printed) and 'zero-shot AJ' in printed
  assert set(out) >= {'track_eval/showcase_zero_shot/average_jaccard',
                      'track_eval/showcase_zero_motion/average_jaccard'}
  outdir = (tmp_path / 'w' / 'track_eval' /
            'showcase_photos_tapvid_strided_256x256')
  with open(outdir / 'metrics.json') as f:
    header = json.load(f)['header']
  assert header['beta'] == 0.0 and header['checkpoint'] == npz
  assert header['trained_on'].startswith('real-photo videos')
  assert (outdir / 'overlays' / '000_zero_shot.png').is_file()
  with open(outdir / 'metrics.json') as f:
    per_video = json.load(f)['per_video']
  assert [r['video_name'] for r in per_video['zero_shot']] == [
      'photos_held_out/0']
  # Nothing named (the default outside the demo) or 0 videos: skipped.
  with config.unlocked():
    config.track_eval.showcase_checkpoint = ''
  assert post_training.evaluate_showcase(config, str(tmp_path / 'x')) is None
  assert not (tmp_path / 'x').exists()


@pytest.mark.slow
def test_evaluate_after_training_scores_a_pretrained_checkpoint_beside(
    tmp_path, monkeypatch):
  config, _, params = tiny_model()
  config = config.copy_and_resolve_references()
  # The "pretrained" model: another window (2 frames) and other weights.
  other = config.copy_and_resolve_references()
  with other.unlocked():
    other.model.num_frames = 2
  other_model = models.create_model(other.model_name, other.model)
  other_params = tiny_configs.init_params(
      other_model,
      {'params': jax.random.PRNGKey(5), 'masking': jax.random.PRNGKey(5)},
      np.zeros((1, 2, 32, 32, 3), np.float32), train=False)['params']
  npz = str(tmp_path / 'rel' / 'other.npz')
  checkpointing.export_npz(other_params, npz)
  with open(npz[:-4] + '.json', 'w') as f:
    json.dump(other.to_dict(), f)
  with config.unlocked():
    config.data.synthetic_num_frames = 5
    config.track_eval.num_videos = 1
    config.track_eval.pretrained_checkpoint = npz
  out = post_training.evaluate_after_training(config, str(tmp_path / 'w'),
                                              params)
  assert {k.split('/')[1] for k in out} == {'zero_shot', 'zero_motion',
                                            'zero_shot_pretrained'}
  outdir = tmp_path / 'w' / 'track_eval' / 'synthetic_tapvid_strided_256x256'
  with open(outdir / 'metrics.json') as f:
    header = json.load(f)['header']
  assert header['pretrained_checkpoint'] == npz
  assert header['pretrained_window'] == 2 and header['model_window'] == 4
  assert (outdir / 'metrics_zero_shot_pretrained.csv').is_file()
  assert (outdir / 'overlays' / '000_zero_shot_pretrained.png').is_file()
  assert 'zero_shot_pretrained' in (outdir / 'summary.txt').read_text()
  # Its predictions differ from the run's own model (another model ran).
  assert (out['track_eval/zero_shot_pretrained/average_pts_within_thresh'] !=
          out['track_eval/zero_shot/average_pts_within_thresh'])
  # A missing file is skipped with a warning, not an error.
  with config.unlocked():
    config.track_eval.pretrained_checkpoint = 'pretrained/does_not_exist.npz'
  assert post_training.resolve_pretrained(
      config.track_eval.pretrained_checkpoint) is None
  # Relative paths resolve from the repository root, from any directory.
  monkeypatch.chdir(tmp_path)
  assert (post_training.resolve_pretrained('setup.py')
          == os.path.join(REPO, 'setup.py'))


def test_trainer_and_evaluator_do_not_import_each_other():
  """train never imports evals (main passes its hook), model loading never
  imports the trainer; main and evaluate define no clashing absl flags."""
  import subprocess  # pylint: disable=g-import-not-at-top
  import sys  # pylint: disable=g-import-not-at-top
  checks = [
      ('import sys, vgmae_jax.evals.loading, vgmae_jax.evals.protocols;'
       "assert 'vgmae_jax.train.trainer' not in sys.modules"),
      ('import sys, vgmae_jax.train.trainer, vgmae_jax.train.run_status; '
       "assert not [m for m in sys.modules if m.startswith('vgmae_jax.evals')]"
       '; import vgmae_jax.main, vgmae_jax.evals.evaluator'),
  ]
  for code in checks:
    subprocess.run([sys.executable, '-c', code], check=True,
                   cwd=str(__import__('pathlib').Path(__file__).parents[1]))


def test_readout_tracker_needs_its_checkpoint(tmp_path):
  config = eval_tapvid.get_config('dataset=synthetic')
  config.trackers = 'zero_motion,readout'
  with pytest.raises(ValueError, match='readout_checkpoint'):
    evaluator.evaluate(config, str(tmp_path))


def test_tracker_names_one_parser_for_check_and_evaluate():
  config = eval_tapvid.get_config('dataset=synthetic')
  config.trackers = ' zero_motion, ,readout '
  assert evaluator.tracker_names(config) == ['zero_motion', 'readout']
  config.trackers = ' , '
  with pytest.raises(ValueError, match='--config.trackers: empty'):
    evaluator.check_config(config)


def test_predictor_flow_fit_moves_only_the_later_frames():
  _, model, params = tiny_model()
  clip = np.random.default_rng(0).random((4, 32, 32, 3)).astype(np.float32)
  plain = protocols.make_gaussian_predictor(model, params)(clip)
  fitted = protocols.make_gaussian_predictor(model, params, fit_steps=3)(clip)
  assert plain['colors'].shape == (4, 16, 3)
  np.testing.assert_array_equal(np.asarray(fitted['means'][0]),
                                np.asarray(plain['means'][0]))
  # 3 fit steps move later means by up to 0.15 (float32 rounding: ~1e-6).
  assert np.abs(np.asarray(fitted['means'][1:] - plain['means'][1:])).max() > (
      0.01)
  for key in ('scales', 'quats', 'opacities'):
    np.testing.assert_array_equal(np.asarray(fitted[key]),
                                  np.asarray(plain[key]))
  with pytest.raises(ValueError, match='fit_steps: expected >= 0, got -2'):
    protocols.make_gaussian_predictor(model, params, fit_steps=-2)
