"""Tests for the classical Lucas-Kanade tracker and its evaluator plumbing.

Videos are an analytic smooth texture translated by a known sub-pixel
velocity, so the true track of every point is exact: x_t = x_0 + v t.
"""
import sys

import numpy as np
import pytest
import tiny_configs

from vgmae_jax.evals import post_training
from vgmae_jax.evals import protocols
from vgmae_jax.tracking import lucas_kanade

pytest.importorskip('cv2')


def texture(x, y):
  """Smooth grey texture in ~[0.05, 0.95] at raster coordinates (x, y)."""
  return (0.5 + 0.2 * np.sin(0.31 * x + 0.17 * y)
          + 0.15 * np.sin(0.07 * x - 0.23 * y + 1.0)
          + 0.1 * np.cos(0.45 * y + 0.05 * x))


def translating_video(velocity, num_frames=10, size=64):
  """float32 [T, S, S, 3]: frame t shows texture(x - v_x t, y - v_y t)."""
  cols, rows = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5)
  frames = []
  for t in range(num_frames):
    g = texture(cols - velocity[0] * t, rows - velocity[1] * t)
    frames.append(np.stack([g, 0.8 * g, 1.0 - g], -1))
  return np.clip(np.stack(frames), 0.0, 1.0).astype(np.float32)


def true_tracks(queries, velocity, num_frames):
  """[Q, T, 2] (x, y) of translating points queried at (t, y, x)."""
  times = np.arange(num_frames)[None, :, None] - queries[:, 0, None, None]
  return queries[:, None, [2, 1]] + times * np.asarray(velocity)


def test_pure_translation_within_half_a_pixel_both_directions():
  velocity = (1.7, -0.9)
  video = translating_video(velocity)
  # Queries on the first, a middle and the last frame (forwards, both
  # directions, backwards only), all staying inside the frame.
  queries = np.array([[0, 40.3, 20.1], [5, 30.0, 30.0], [9, 25.5, 40.2]],
                     np.float32)
  tracks, occluded = lucas_kanade.track_lucas_kanade(video, queries)
  assert tracks.shape == (3, 10, 2) and tracks.dtype == np.float32
  error = np.linalg.norm(tracks - true_tracks(queries, velocity, 10), axis=-1)
  assert error.max() < 0.5
  assert error.mean() < 0.1  # catches a half-pixel convention slip
  assert not occluded.any()
  # Each query sits exactly at its own position on its own frame.
  np.testing.assert_allclose(tracks[[0, 1, 2], [0, 5, 9]],
                             queries[:, [2, 1]], atol=1e-5)


def test_points_leaving_the_frame_are_occluded():
  velocity = (3.0, 0.0)
  video = translating_video(velocity, num_frames=10)
  queries = np.array([[0, 32.0, 48.0], [0, 32.0, 8.0]], np.float32)
  _, occluded = lucas_kanade.track_lucas_kanade(video, queries)
  # x = 48 + 3t leaves the 64-px frame after t = 5; x = 8 + 3t never does.
  assert occluded[0, 7:].all()
  assert not occluded[1].any()


def test_forward_backward_check_flags_an_occluder():
  velocity = (1.0, 0.5)
  video = translating_video(velocity, num_frames=8, size=96)
  video[4:, 30:70, 30:70] = 0.5  # a flat grey square covers frames 4..7
  queries = np.array([[0, 48.0, 48.0], [0, 10.0, 10.0]], np.float32)
  tracks, occluded = lucas_kanade.track_lucas_kanade(
      video, queries, grid_size=8, win_size=11, max_level=2)
  assert occluded[0, 4]  # the textured point vanished under flat grey
  assert not occluded[1].any()
  error = np.linalg.norm(tracks[1] - true_tracks(queries, velocity, 8)[1],
                         axis=-1)
  assert error.max() < 0.5


def test_bad_inputs_name_the_argument():
  video = translating_video((1.0, 0.0), num_frames=3, size=16)
  with pytest.raises(ValueError, match='query_points'):
    lucas_kanade.track_lucas_kanade(video, np.zeros((2, 2)))
  with pytest.raises(ValueError, match=r'query_points t must lie in \[0, 3\)'):
    lucas_kanade.track_lucas_kanade(video, np.array([[3.0, 1.0, 1.0]]))
  with pytest.raises(ValueError, match='video'):
    lucas_kanade.track_lucas_kanade(video[0], np.zeros((1, 3)))
  with pytest.raises(ValueError, match='win_size'):
    lucas_kanade.track_lucas_kanade(video, np.zeros((1, 3)), win_size=4)


def test_missing_opencv_gives_one_line_naming_the_extra(monkeypatch):
  monkeypatch.setitem(sys.modules, 'cv2', None)  # import cv2 -> ImportError
  with pytest.raises(ImportError) as info:
    protocols.make_trackers(['lucas_kanade'])
  message = str(info.value)
  assert '\n' not in message and "vgmae_jax[lk]" in message
  assert 'opencv-python-headless' in message


def test_evaluator_scores_lk_beside_zero_motion():
  velocity = (1.5, 1.0)
  video = translating_video(velocity, num_frames=8, size=64)
  queries = np.array([[0, 20.0, 20.0], [0, 30.0, 12.0], [0, 12.0, 30.0]],
                     np.float32)
  points = true_tracks(queries, velocity, 8) / 64.0
  example = {'video': np.round(video * 255).astype(np.uint8),
             'points': points.astype(np.float32),
             'occluded': np.zeros(points.shape[:2], bool)}
  trackers = protocols.make_trackers(['zero_motion', 'lucas_kanade'],
                                     lk_settings={'win_size': 15})
  evaluation = protocols.evaluate_examples(
      [example], trackers, protocol='tapvid', query_mode='first',
      resolution=64)
  means = evaluation['means']
  assert list(means) == ['zero_motion', 'lucas_kanade']
  assert means['lucas_kanade']['average_jaccard'] > 0.95
  assert means['zero_motion']['average_jaccard'] < 0.6


def test_trainer_hook_runs_the_configured_tracker_list(tmp_path):
  config = tiny_configs.tiny_config()
  with config.unlocked():
    config.data.synthetic_num_frames = 4
    config.track_eval.num_videos = 1
    config.track_eval.trackers = 'zero_motion,lucas_kanade'
  out = post_training.evaluate_after_training(config, str(tmp_path),
                                              params=None)
  assert {k.split('/')[1] for k in out} == {'zero_motion', 'lucas_kanade'}
  summary = (tmp_path / 'track_eval' / 'synthetic_tapvid_strided_256x256' /
             'summary.txt').read_text()
  assert 'lucas_kanade' in summary and 'zero_motion' in summary


def point_symmetric_texture(dx, dy):
  """Grey texture with value(c + d) = value(c - d) about its centre c."""
  return (0.5 + 0.2 * np.cos(0.31 * dx + 0.17 * dy)
          + 0.15 * np.cos(0.07 * dx - 0.23 * dy)
          + 0.1 * np.cos(0.45 * dy + 0.05 * dx))


@pytest.mark.parametrize('zoom, angle', [(0.05, 0.0), (0.0, 0.05)])
def test_zoom_and_rotation_keep_their_centre(zoom, angle):
  """A point-symmetric texture zoomed (5 % per frame) or rotated (0.05 rad
  per frame) about the image centre c over 6 frames.

  By symmetry the true track of c is c, and the LK errors of the 25
  queries on a grid symmetric about c cancel in their mean, so a correct
  tracker keeps both within 0.001 px (measured). A pure translation cannot
  show the pixel-centre convention; here the flow's gradient turns a 0.5 px
  slip into an error.

  Would catch: dropping both 0.5 shifts between raster and OpenCV pixels
  (measured: the centre off by 0.35 px under the zoom, 0.08 under the
  rotation; the mean off by 0.16 / 0.12); a shift applied on one side only
  (0.5 px everywhere).
  """
  size, frames, c = 64, 6, 32.0
  cols, rows = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5)
  video = []
  for t in range(frames):
    scale, a = (1 + zoom)**t, angle * t
    x, y = (cols - c) / scale, (rows - c) / scale
    g = point_symmetric_texture(np.cos(a) * x + np.sin(a) * y,
                                -np.sin(a) * x + np.cos(a) * y)
    video.append(np.stack([g, 0.8 * g, 1.0 - g], -1))
  video = np.clip(np.stack(video), 0.0, 1.0).astype(np.float32)
  offsets = np.array([-8., -4., 0., 4., 8.])
  gx, gy = np.meshgrid(offsets + c, offsets + c)
  queries = np.stack([np.zeros(25), gy.ravel(), gx.ravel()],
                     -1).astype(np.float32)
  tracks, occluded = lucas_kanade.track_lucas_kanade(video, queries)
  scale = (1 + zoom)**np.arange(frames)
  a = angle * np.arange(frames)
  d = queries[:, None, [2, 1]] - c
  truth = c + scale[None, :, None] * np.stack(
      [np.cos(a) * d[..., 0] - np.sin(a) * d[..., 1],
       np.sin(a) * d[..., 0] + np.cos(a) * d[..., 1]], -1)
  error = tracks - truth
  assert not occluded.any()
  centre = int(np.flatnonzero((gx.ravel() == c) & (gy.ravel() == c))[0])
  assert np.abs(error[centre]).max() < 0.02, error[centre]
  assert np.abs(error.mean(axis=0)).max() < 0.02, error.mean(axis=0)
