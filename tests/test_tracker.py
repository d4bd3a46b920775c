"""vgmae_jax.load_tracker: tracking from Python in one call.

Models: an untrained tiny model written here (its Gaussians start static,
`priors.zero_init_delta`, so with beta = 0 every point stays where it was queried:
the coordinate mapping is visible exactly), and the shipped checkpoint for
the comparison with `python -m vgmae_jax.tools.track_video`.
"""
import functools
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vgmae_jax
from configs import pretrain
from vgmae_jax import models
from vgmae_jax import tracker
from vgmae_jax.data import synthetic
from vgmae_jax.evals import checkpoint_info
from vgmae_jax.evals import loading
from vgmae_jax.evals import protocols
from vgmae_jax.tools import track_video
from vgmae_jax.train import checkpointing
from vgmae_jax.viz import media_io

import tiny_configs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope='module')
def untrained(tmp_path_factory):
  """An untrained 16x16, 2-frame tiny model as .npz + .json."""
  config = tiny_configs.tiny_config()
  model = models.create_model(config.model_name, config.model)
  key = jax.random.PRNGKey(0)
  params = tiny_configs.init_params(
      model, {'params': key, 'masking': key},
      np.zeros((1, 2, 16, 16, 3), np.float32), train=False)['params']
  path = str(tmp_path_factory.mktemp('tracker') / 'untrained.npz')
  checkpointing.export_npz(params, path)
  with open(path[:-4] + '.json', 'w') as f:
    f.write(config.to_json_best_effort())
  return path


def _dummy_tracker():
  """A Tracker whose model is never reached (input checks only)."""
  config = pretrain.get_config('tiny')
  return tracker.Tracker(checkpoint='none', config=config, model=None,
                         params=None, predictor=None, beta=0.0,
                         beta_is_default=False, tracker_options={})


def test_tracker_is_the_evaluators_zero_shot_tracker(untrained):
  """Catches a tracker that resizes, scales or chains differently from the
  evaluated one (`protocols.make_trackers`, the TAP-Vid numbers): the same
  tracks on a non-square uint8 video, and the same for its float32 and JAX
  forms; grid queries on cell centres in (t, y, x)."""
  model_tracker = vgmae_jax.load_tracker(untrained, beta=0.0,
                                         flow_source='weights')
  video = np.random.default_rng(0).integers(0, 256, (5, 30, 50, 3), np.uint8)
  queries = np.asarray([[0, 3.0, 45.0], [4, 27.5, 2.0], [2, 15.0, 25.0]])
  tracks, occluded = model_tracker(video, queries)
  assert tracks.shape == (3, 5, 2) and occluded.shape == (3, 5)
  assert tracks.dtype == np.float32 and occluded.dtype == bool
  config, model, params = loading.load_model(untrained)
  evaluated = protocols.make_trackers(
      ['zero_shot'], predictor=protocols.make_gaussian_predictor(model,
                                                                 params),
      model_config=config.model, beta=0.0, flow_source='weights')
  want, want_occluded = evaluated['zero_shot'](
      video.astype(np.float32) / 255.0, queries)
  np.testing.assert_array_equal(tracks, want)
  np.testing.assert_array_equal(occluded, want_occluded)
  np.testing.assert_allclose(tracks[0, 0], [45.0, 3.0], atol=0.5)
  as_float = video.astype(np.float32) / 255.0
  for same in (as_float, jnp.asarray(as_float)):
    again, again_occluded = model_tracker(same, queries)
    np.testing.assert_array_equal(again, tracks)
    np.testing.assert_array_equal(again_occluded, occluded)
  np.testing.assert_allclose(
      tracker.grid_queries(2, 30, 50, frame=1),
      [[1, 7.5, 12.5], [1, 7.5, 37.5], [1, 22.5, 12.5], [1, 22.5, 37.5]])
  grid_tracks, _ = model_tracker(video, grid=2, grid_frame=1)
  np.testing.assert_array_equal(
      grid_tracks, model_tracker(video, tracker.grid_queries(2, 30, 50, 1))[0])


def test_options_reach_the_predictor_and_the_tracker(monkeypatch):
  """Catches options dropped or sent to the wrong function: fit_steps must
  reach make_gaussian_predictor, top_k / tau_vis make_trackers."""
  config = pretrain.get_config('tiny')
  monkeypatch.setattr(loading, 'load_model',
                      lambda checkpoint, **kw: (config, 'model', 'params'))
  seen = {}

  @functools.wraps(protocols.make_gaussian_predictor)  # its signature
  def fake_predictor(model, params, **kwargs):
    seen.update(kwargs)
    return 'predictor'

  monkeypatch.setattr(protocols, 'make_gaussian_predictor', fake_predictor)
  loaded = tracker.load_tracker('x.npz', fit_steps=7, fit_lr=0.5, top_k=3,
                                tau_vis=0.25)
  assert seen == {'fit_steps': 7, 'fit_lr': 0.5}
  assert loaded.tracker_options == {'top_k': 3, 'tau_vis': 0.25}
  assert loaded.predictor == 'predictor'
  # The photo-trained default blend is 0 (checkpoint_info.default_beta).
  config.data.dataset = 'photos'
  assert tracker.load_tracker('x.npz').beta == 0.0
  assert tracker.load_tracker('x.npz').beta_is_default
  assert tracker.load_tracker('x.npz', beta=0.3).beta == 0.3
  with pytest.raises(TypeError, match=r"unknown tracker option\(s\) "
                     r"\['topk'\]; valid: .*'fit_steps'.*'top_k'"):
    tracker.load_tracker('x.npz', topk=3)
  with pytest.raises(ValueError, match=r'beta: expected a blend in \[0, 1\]'):
    tracker.load_tracker('x.npz', beta=1.5)


@pytest.mark.parametrize('video, kwargs, message', [
    (np.zeros((4, 8, 8), np.uint8), dict(grid=2),
     r'video: expected shape \[T, H, W, 3\] .*got \(4, 8, 8\)'),
    (np.zeros((4, 8, 8, 3), np.int32), dict(grid=2),
     'video: expected uint8 in \\[0, 255\\] or float in \\[0, 1\\], got '
     'dtype int32'),
    (np.full((4, 8, 8, 3), 200.0, np.float32), dict(grid=2),
     r'video: a float video must lie in \[0, 1\], got values in \[200, 200\]'),
    (np.zeros((4, 8, 8, 3), np.uint8), {},
     r'pass query_points \[Q, 3\] \(t, y, x\) or grid=N, exactly one'),
    (np.zeros((4, 8, 8, 3), np.uint8),
     dict(query_points=[[0, 1, 1]], grid=2), 'exactly one'),
    (np.zeros((4, 8, 8, 3), np.uint8), dict(query_points=[[0, 1, 9]]),
     r'query_points: 1 of 1 queries lie outside the 8x8 video'),
    (np.zeros((4, 8, 8, 3), np.uint8), dict(query_points=np.zeros((2, 2))),
     r'query_points: expected shape \[Q, 3\] \(t, y, x\), got \(2, 2\)'),
    (np.zeros((4, 8, 8, 3), np.uint8), dict(grid=2, grid_frame=4),
     'grid_frame: 4 of 4 queries lie outside'),
])
def test_bad_input_is_one_clear_error(video, kwargs, message):
  """Each bad argument is named with what was expected and given."""
  with pytest.raises(ValueError, match=message):
    _dummy_tracker()(video, **kwargs)


def test_describe_input_says_how_frames_map():
  line = _dummy_tracker().describe_input(360, 640)
  assert "frames 640x360 -> the model's 64x64 input" in line
  assert 'squeezed: aspect 1.78 -> 1, not kept' in line
  assert 'x * 10, y * 5.625' in line and '\n' not in line
  assert 'aspect kept' in _dummy_tracker().describe_input(64, 64)


def test_import_vgmae_jax_stays_light():
  """Catches an eager import of the tracker (JAX, Flax, the model) in
  vgmae_jax/__init__.py: load_tracker is imported on first call."""
  code = ('import sys, vgmae_jax; assert callable(vgmae_jax.load_tracker); '
          "print(sorted(m for m in ('jax', 'flax', 'vgmae_jax.tracker') "
          'if m in sys.modules))')
  out = subprocess.run([sys.executable, '-c', code], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
  assert out.returncode == 0, out.stderr[-2000:]
  assert out.stdout.strip() == '[]'


@pytest.mark.slow
def test_same_tracks_as_track_video_and_a_quiet_run(tmp_path):
  """The CLI on a file and load_tracker() on the decoded frames give the
  same tracks (the shipped checkpoint, its default blend); the CLI's stderr
  is its own lines only: no backend probe, no reader warnings."""
  frames = synthetic.generate_video(3, num_frames=5, resolution=(40, 72),
                                    num_points=0)['video']
  video = str(tmp_path / 'in.mp4')
  media_io.save_video(frames, video, fps=5)
  out = str(tmp_path / 'out')
  env = {k: v for k, v in os.environ.items()
         if k not in ('JAX_PLATFORMS', 'TF_CPP_MIN_LOG_LEVEL')}
  env['XLA_FLAGS'] = tiny_configs.one_device_xla_flags()
  proc = subprocess.run(
      [sys.executable, '-m', 'vgmae_jax.tools.track_video', f'--video={video}',
       '--grid=3', f'--out={out}', '--overlay=none'], cwd=ROOT, env=env,
      capture_output=True, text=True, timeout=600)
  assert proc.returncode == 0, proc.stderr[-3000:]
  lines = [l for l in proc.stderr.splitlines() if l.strip()]
  assert len(lines) == 2, proc.stderr
  assert lines[0].startswith('model ') and 'beta=0' in lines[0]
  with open(checkpoint_info.shipped_checkpoint()[:-len('.npz')] + '.json') as f:
    size = json.load(f)['model']['image_size']
  assert lines[1].startswith(
      f"frames 72x40 -> the model's {size}x{size} input"), lines[1]
  decoded = track_video.VideoFrames(video)
  decoded = decoded[0:len(decoded)]
  assert decoded.shape == (5, 40, 72, 3)
  # The CLI's defaults (the fit protocols.FAST_FIT, match_lighting on)
  # passed to load_tracker. With match_lighting the streamed and the
  # in-memory paths agree to float32 rounding (measured 1.4e-4 px), not
  # bit for bit as without it.
  tracks, occluded = vgmae_jax.load_tracker(**protocols.FAST_FIT,
                                            match_lighting=True)(
                                                decoded, grid=3)
  unmatched, _ = vgmae_jax.load_tracker(**protocols.FAST_FIT)(decoded,
                                                               grid=3)
  with np.load(os.path.join(out, 'tracks.npz')) as data:
    np.testing.assert_allclose(data['tracks'], tracks, atol=2e-3)
    np.testing.assert_array_equal(data['occluded'], occluded)
    # ... and the CLI did match the lighting: off is much further away.
    gap = np.abs(unmatched - data['tracks']).max()
    assert gap > 10 * np.abs(tracks - data['tracks']).max(), gap
  assert np.abs(np.diff(tracks, axis=1)).max() > 1e-3  # it does move
