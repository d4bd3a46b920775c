"""Tests for tools.readout_motion_probe and readout.predict.predict_window."""
import types

import jax
import numpy as np
import pytest

from configs import readout as readout_configs
from vgmae_jax.models import readout as readout_model
from vgmae_jax.readout import predict as readout_predict
from vgmae_jax.tools import readout_motion_probe

S, K, T = 32, 2, 7
MOTION = np.asarray([1.5, -0.5], np.float32)  # px / frame


def moving_example(num_points=10):
  rng = np.random.default_rng(0)
  start = rng.uniform(8, 24, (num_points, 1, 2)).astype(np.float32)
  points = start + MOTION * np.arange(T, dtype=np.float32)[None, :, None]
  occluded = np.zeros((num_points, T), bool)
  occluded[0, 3:] = True          # leaves: not queried where it is hidden
  return {'video': np.zeros((T, S, S, 3), np.uint8),
          'points': points / S, 'occluded': occluded}


def fake_model():
  return types.SimpleNamespace(config=types.SimpleNamespace(
      num_frames=K, image_size=S))


@pytest.mark.parametrize('follows', [1.0, 0.0, 0.5])
def test_probe_slope_of_a_readout_that_moves_a_fraction_of_the_motion(
    monkeypatch, follows):
  def predict_window(model, params, clip, queries):
    assert clip.shape == (K, S, S, 3) and clip.dtype == np.float32
    xy = np.asarray(queries)[:, [2, 1]]
    steps = np.arange(K, dtype=np.float32)[None, :, None]
    return xy[:, None] + follows * MOTION * steps, np.zeros((len(xy), K), bool)

  monkeypatch.setattr(readout_predict, 'predict_window', predict_window)
  fit = readout_motion_probe.probe(fake_model(), None, [moving_example()])
  # Windows start every K - 1 = 1 frame: 6 windows; point 0 is visible at
  # both ends of the first two only.
  assert fit['num_points'] == 9 * 6 + 2
  np.testing.assert_allclose(fit['slope'], follows, atol=1e-5)
  np.testing.assert_allclose(fit['zero_motion_rms_px'],
                             np.linalg.norm(MOTION), rtol=1e-5)
  np.testing.assert_allclose(fit['rms_error_px'],
                             (1 - follows) * np.linalg.norm(MOTION),
                             atol=1e-4)


def test_probe_rejects_videos_not_at_the_model_size():
  example = moving_example()
  example['video'] = np.zeros((T, 16, 16, 3), np.uint8)
  with pytest.raises(ValueError, match=r'must be 32x32 \(the model input\)'):
    readout_motion_probe.probe(fake_model(), None, [example])


def test_predict_window_runs_the_readout_on_one_window():
  """Catches predict_window disagreeing with the model itself (query
  normalisation, padding, pixel scale, occlusion sign) and bad input."""
  config = readout_configs.get_config('tiny,runlocal')
  with config.unlocked():
    config.model.image_size = S
    config.model.num_frames = K
  model = readout_predict.create_model(config)
  video = np.zeros((1, K, S, S, 3), np.float32)
  queries = np.zeros((1, 3, 3), np.float32)
  params = jax.jit(model.init)(jax.random.key(0), video, queries)['params']
  q = np.asarray([[0, 4.5, 8.5], [1, 20.0, 3.0], [0, 31.0, 31.0]], np.float32)
  # A textured clip, so the queries see different tokens.
  video = np.random.default_rng(1).uniform(0, 1, video.shape).astype(
      np.float32)
  tracks, occluded = readout_predict.predict_window(model, params, video[0], q)
  assert tracks.shape == (3, K, 2) and occluded.shape == (3, K)
  assert tracks.dtype == np.float32 and occluded.dtype == bool
  # The same numbers as the model applied directly to the unpadded queries:
  # catches a wrong query normalisation ((t, y, x) order, t / (k - 1), pixel
  # scale), padded queries leaking into real ones, or tracks not scaled back
  # to pixels.
  out = model.apply({'params': params}, video,
                    readout_model.normalize_queries(q[None], K, S, S))
  np.testing.assert_allclose(tracks, np.asarray(out['tracks'][0]) * S,
                             rtol=1e-5, atol=1e-4)
  np.testing.assert_array_equal(occluded,
                                np.asarray(out['occlusion_logit'][0]) > 0)
  assert np.ptp(tracks[:, 0, 0]) > 1e-3  # queries give different tracks
  swapped = q[:, [0, 2, 1]]  # (t, x, y): must change the answer
  moved, _ = readout_predict.predict_window(model, params, video[0], swapped)
  assert np.max(np.abs(moved - tracks)) > 1e-3
  with pytest.raises(ValueError, match=r'clip: expected \[2, 32, 32, 3\]'):
    readout_predict.predict_window(model, params, video[0, :1], q)
  with pytest.raises(ValueError, match=r'query_points: expected \[Q, 3\]'):
    readout_predict.predict_window(model, params, video[0], q[:, :2])
