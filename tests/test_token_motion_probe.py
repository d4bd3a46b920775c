"""Tests for tools.token_motion_probe (ridge probe of motion in tokens)."""
import numpy as np
import pytest

from vgmae_jax.data import photo_sets
from vgmae_jax.tools import token_motion_probe

S, K, T, G, D = 32, 2, 5, 4, 8


def moving_example(motion, num_points=12, seed=0):
  rng = np.random.default_rng(seed)
  start = rng.uniform(6, 26, (num_points, 1, 2)).astype(np.float32)
  points = start + np.asarray(motion, np.float32) * np.arange(
      T, dtype=np.float32)[None, :, None]
  occluded = np.zeros((num_points, T), bool)
  occluded[0, 2:] = True          # hidden from frame 2: only window 0 has it
  return {'video': np.zeros((T, S, S, 3), np.uint8),
          'points': points / S, 'occluded': occluded}


def encoder_that_knows(motions, noise=0.0, seed=0):
  """A fake encode whose frame-1 tokens hold the video's motion in
  channels 0-1 (the rest noise); called once per example, in order."""
  rng = np.random.default_rng(seed)
  calls = iter(motions)

  def encode(clips):
    assert clips.shape[1:] == (K, S, S, 3) and clips.dtype == np.float32
    tokens = rng.normal(size=clips.shape[:2] + (G * G, D)).astype(np.float32)
    tokens *= noise
    tokens[:, 1, :, :2] += np.asarray(next(calls), np.float32)
    return tokens
  return encode


def samples(motions, noise=0.0, seed=0):
  examples = [moving_example(m, seed=i) for i, m in enumerate(motions)]
  return token_motion_probe.window_samples(
      encoder_that_knows(motions, noise, seed), examples, num_frames=K,
      size=S)


def test_window_samples_take_every_window_and_visible_points_only():
  x, y = samples([(1.0, -0.5)])
  # 4 windows (starts 0..3); point 0 is visible at both ends of window 0
  # only: 12 + 3 * 11 points.
  assert x.shape == (12 + 3 * 11, K * D) and y.shape == (len(x), 2)
  np.testing.assert_allclose(y, np.broadcast_to([1.0, -0.5], y.shape),
                             atol=1e-5)
  # Frame 1's features hold the tokens' motion channels (bilinear of a
  # constant grid is the constant).
  np.testing.assert_allclose(x[:, D:D + 2], y, atol=1e-5)
  with pytest.raises(ValueError, match=r'must be 32x32 \(the model input\)'):
    bad = moving_example((1, 0))
    bad['video'] = np.zeros((T, 16, 16, 3), np.uint8)
    token_motion_probe.window_samples(encoder_that_knows([(1, 0)]), [bad],
                                      num_frames=K, size=S)


def test_ridge_probe_reads_motion_that_is_in_the_tokens_and_not_noise():
  """Would catch: a probe scored on its own training points, a wrong sign or
  axis, the penalty on the intercept, or a slope against the wrong target."""
  rng = np.random.default_rng(1)
  train_motion = rng.uniform(-2, 2, (16, 2))
  test_motion = rng.uniform(-2, 2, (6, 2))
  train = samples(train_motion, noise=0.1, seed=2)
  test = samples(test_motion, noise=0.1, seed=3)
  result = token_motion_probe.ridge_probe(train, test, strengths=(1e-3,))
  fit = result['fits'][0]
  assert result['num_test'] == len(test[1])
  zero = float(np.sqrt(np.mean(np.sum(test[1]**2, -1))))
  np.testing.assert_allclose(result['zero_motion_rms_px'], zero, rtol=1e-6)
  assert abs(fit['slope'] - 1) < 0.02 and fit['rms_error_px'] < 0.1 * zero
  # Tokens without the motion: the held-out fit cannot beat zero motion by
  # much, and its slope is near 0.
  blind = lambda m, s: token_motion_probe.window_samples(
      encoder_that_knows(np.zeros_like(m), noise=1.0, seed=s),
      [moving_example(v, seed=i) for i, v in enumerate(m)], num_frames=K,
      size=S)
  result = token_motion_probe.ridge_probe(blind(train_motion, 4),
                                          blind(test_motion, 5),
                                          strengths=(1e2,))
  fit = result['fits'][0]
  assert abs(fit['slope']) < 0.2
  assert fit['rms_error_px'] > 0.8 * result['zero_motion_rms_px']


def test_random_encoder_on_photo_videos():
  """The real path: a random tiny encoder on generated photo videos."""
  config, encode = token_motion_probe.make_encoder(
      '', 'configs/pretrain.py:tiny')
  k, size = int(config.model.num_frames), int(config.model.image_size)
  data = token_motion_probe.photo_data(size, 'rigid')
  videos = list(photo_sets.photo_eval_videos(data, 'train', num_videos=1))
  assert videos[0]['video'].shape[1:3] == (size, size)
  x, y = token_motion_probe.window_samples(encode, videos, num_frames=k,
                                           size=size, max_points=8)
  assert x.shape[1] == k * 128 and len(x) == len(y) > 0  # tiny: D = 128
  assert np.isfinite(x).all()
