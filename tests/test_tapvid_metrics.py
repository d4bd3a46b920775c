"""TAP-Vid metrics on hand-made cases; every expected number derived by hand."""
import numpy as np
import pytest

from vgmae_jax import evals
from vgmae_jax.evals import tapvid_metrics

NAN = float('nan')


def _single(gt_occ, pred_occ, pred_offsets, t, mode, gt_xy=(100.0, 50.0)):
  """One video, one track: gt at a fixed point, pred = gt + per-frame offset.

  Args:
    gt_occ: list of T bools.
    pred_occ: list of T bools.
    pred_offsets: list of T (dx, dy) offsets of the prediction in pixels.
    t: query time.
    mode: query mode.
    gt_xy: ground-truth (x, y) on every frame.
  Returns:
    The metrics dict, values of shape [1].
  """
  num_frames = len(gt_occ)
  gt = np.tile(np.asarray(gt_xy, np.float32), (1, 1, num_frames, 1))
  pred = gt + np.asarray(pred_offsets, np.float32)[None, None]
  query = np.array([[[t, gt_xy[1], gt_xy[0]]]], np.float32)
  return evals.compute_tapvid_metrics(
      query, np.array([[gt_occ]]), gt, np.array([[pred_occ]]), pred, mode)


def _check(metrics, expected):
  for name, value in expected.items():
    np.testing.assert_allclose(metrics[name], value, rtol=0, atol=1e-12,
                               err_msg=name)


def _per_threshold(prefix, values):
  return {f'{prefix}_{d}': v for d, v in zip((1, 2, 4, 8, 16), values)}


@pytest.mark.parametrize('mode', ['first', 'strided'])
def test_perfect_tracks_score_one(mode):
  rng = np.random.default_rng(0)
  b, n, t = 2, 3, 6
  gt = rng.uniform(0, 256, (b, n, t, 2)).astype(np.float32)
  occ = rng.uniform(size=(b, n, t)) < 0.3
  occ[..., 1:3] = False  # every track has visible evaluated frames
  query = np.zeros((b, n, 3), np.float32)
  metrics = evals.compute_tapvid_metrics(query, occ, gt, occ, gt, mode)
  assert sorted(metrics) == sorted(tapvid_metrics.METRIC_NAMES)
  for name, value in metrics.items():
    assert value.shape == (b,), name
    np.testing.assert_array_equal(value, 1.0, err_msg=name)


def test_all_occluded_predicted_occluded():
  # OA 4/4; no visible gt: pts_within 0/0 and jaccard 0/(0+0) are NaN.
  m = _single([True] * 5, [True] * 5, [(0, 0)] * 5, 0, 'strided')
  _check(m, {'occlusion_accuracy': 1.0, 'average_jaccard': NAN,
             'average_pts_within_thresh': NAN,
             **_per_threshold('pts_within', [NAN] * 5),
             **_per_threshold('jaccard', [NAN] * 5)})


def test_all_occluded_predicted_visible():
  # 4 evaluated frames, all false positives: OA 0, jaccard 0/(0+4) = 0.
  m = _single([True] * 5, [False] * 5, [(0, 0)] * 5, 0, 'strided')
  _check(m, {'occlusion_accuracy': 0.0, 'average_jaccard': 0.0,
             'average_pts_within_thresh': NAN,
             **_per_threshold('jaccard', [0.0] * 5)})


def test_off_by_exactly_two_pixels_is_not_within_two():
  # Frames 1, 2 evaluated, both 2 px off: within 4, 8, 16 only (strict <).
  # d = 1, 2: TP 0, visible 2, FP 2 (visible but far) -> 0/4.
  m = _single([False] * 3, [False] * 3, [(2, 0)] * 3, 0, 'strided')
  _check(m, {**_per_threshold('pts_within', [0, 0, 1, 1, 1]),
             **_per_threshold('jaccard', [0, 0, 1, 1, 1]),
             'average_jaccard': 0.6, 'average_pts_within_thresh': 0.6,
             'occlusion_accuracy': 1.0})


def test_off_by_five_diagonal_and_exactly_sixteen():
  # Offset (3, 4) is 5 px: within 8 and 16 only ('first' from t=1: 2, 3).
  m = _single([False] * 4, [False] * 4, [(3, 4)] * 4, 1, 'first')
  _check(m, {**_per_threshold('pts_within', [0, 0, 0, 1, 1]),
             **_per_threshold('jaccard', [0, 0, 0, 1, 1]),
             'average_jaccard': 0.4})
  # Exactly 16 px is not within 16 (strict): nothing is within any d.
  m = _single([False] * 4, [False] * 4, [(0, 16)] * 4, 1, 'first')
  _check(m, {**_per_threshold('pts_within', [0] * 5),
             'average_pts_within_thresh': 0.0, 'average_jaccard': 0.0})


def test_query_on_last_frame_first_mode_is_nan():
  m = _single([False] * 4, [False] * 4, [(0, 0)] * 4, 3, 'first')
  for name, value in m.items():
    assert np.isnan(value).all(), name
  # 'strided' scores frames 0, 1, 2 instead.
  m = _single([False] * 4, [False] * 4, [(0, 0)] * 4, 3, 'strided')
  _check(m, {'average_jaccard': 1.0, 'occlusion_accuracy': 1.0})


def test_minus_one_wraps_to_last_frame():
  # Prediction is far (50 px) only on frame 3 = the wrapped query frame.
  offsets = [(0, 0)] * 3 + [(50, 0)]
  m = _single([False] * 4, [False] * 4, offsets, -1, 'strided')
  _check(m, {'average_jaccard': 1.0, 'average_pts_within_thresh': 1.0})
  m = _single([False] * 4, [False] * 4, offsets, -1, 'first')
  assert np.isnan(m['average_jaccard']).all()


def test_query_frame_out_of_range_raises():
  with pytest.raises(IndexError, match='outside'):
    _single([False] * 4, [False] * 4, [(0, 0)] * 4, 4, 'first')
  # 3.5 rounds to 4 (half to even), which is out of range too.
  with pytest.raises(IndexError):
    _single([False] * 4, [False] * 4, [(0, 0)] * 4, 3.5, 'strided')


def test_round_half_to_even():
  # 6 frames, prediction far only on frame 3, gt always visible.
  offsets = [(0, 0)] * 3 + [(50, 0)] + [(0, 0)] * 2
  vis = [False] * 6
  # t = 2.5 -> frame 2: 'first' scores frames 3, 4, 5 -> 2/3 within.
  # (half-up rounding would give frame 3, scoring 4, 5 -> 1.0.)
  m = _single(vis, vis, offsets, 2.5, 'first')
  _check(m, {'average_pts_within_thresh': 2 / 3,
             # TP 2, visible 3, FP 1 (frame 3 visible but far) -> 2/4.
             'average_jaccard': 0.5})
  # t = 3.5 -> frame 4: scores frame 5 only.
  m = _single(vis, vis, offsets, 3.5, 'first')
  _check(m, {'average_pts_within_thresh': 1.0, 'average_jaccard': 1.0})
  # t = 0.5 -> frame 0, 'strided' scores 1..5: 4/5 within; jaccard 4/(5+1).
  m = _single(vis, vis, offsets, 0.5, 'strided')
  _check(m, {'average_pts_within_thresh': 0.8, 'average_jaccard': 4 / 6})


def test_strided_vs_first():
  # Query at 2 of 5 frames; prediction far only on frame 0.
  offsets = [(40, 0)] + [(0, 0)] * 4
  vis = [False] * 5
  m = _single(vis, vis, offsets, 2, 'first')  # frames 3, 4
  _check(m, {'average_pts_within_thresh': 1.0, 'average_jaccard': 1.0})
  m = _single(vis, vis, offsets, 2, 'strided')  # frames 0, 1, 3, 4
  # within 3/4; TP 3, visible 4, FP 1 -> 3/5.
  _check(m, {'average_pts_within_thresh': 0.75, 'average_jaccard': 0.6,
             'occlusion_accuracy': 1.0})


def test_point_that_reappears():
  gt_occ = [False, False, True, True, False]
  # Predicted visible everywhere at the gt position. 'first' from t=0 scores
  # frames 1..4: OA matches frames 1, 4 -> 2/4; within 2/2; jaccard TP 2,
  # visible 2, FP 2 (frames 2, 3 gt occluded) -> 2/4.
  m = _single(gt_occ, [False] * 5, [(0, 0)] * 5, 0, 'first')
  _check(m, {'occlusion_accuracy': 0.5, 'average_pts_within_thresh': 1.0,
             'average_jaccard': 0.5})
  # Occlusion right, but re-detected 20 px off after reappearing: within 1/2
  # for every d; jaccard TP 1, visible 2, FP 1 (frame 4 far) -> 1/3.
  offsets = [(0, 0)] * 4 + [(20, 0)]
  m = _single(gt_occ, gt_occ, offsets, 0, 'first')
  _check(m, {'occlusion_accuracy': 1.0, 'average_pts_within_thresh': 0.5,
             'average_jaccard': 1 / 3})


def test_false_positive_counting_and_ignored_pred_occlusion():
  # strided from t=0 scores frames 1..4.
  # frame 1: visible, predicted visible and close        -> TP
  # frame 2: visible, predicted visible but 30 px off    -> miss and FP
  # frame 3: visible, predicted occluded but close       -> miss (within!)
  # frame 4: gt occluded, predicted visible              -> FP
  gt_occ = [False, False, False, False, True]
  pred_occ = [False, False, False, True, False]
  offsets = [(0, 0), (0, 0), (0, 30), (0, 0), (0, 0)]
  m = _single(gt_occ, pred_occ, offsets, 0, 'strided')
  # within: frames 1 and 3 of the 3 visible ones; jaccard 1 / (3 + 2).
  # OA: pred [F, F, T, F] vs gt [F, F, F, T] -> 2/4.
  _check(m, {**_per_threshold('pts_within', [2 / 3] * 5),
             **_per_threshold('jaccard', [0.2] * 5),
             'occlusion_accuracy': 0.5})


def test_ground_truth_occlusion_does_not_drop_frames():
  # 'first' at t=0 of 3 frames scores frames 1, 2 even though both are gt
  # occluded; the prediction says visible on frame 2 -> OA 1/2.
  m = _single([False, True, True], [False, True, False], [(0, 0)] * 3, 0,
              'first')
  _check(m, {'occlusion_accuracy': 0.5, 'average_jaccard': 0.0})


def test_out_of_frame_predictions_are_not_clipped():
  # gt at x=255.5 on the right edge; prediction at x=259 (3.5 px, outside the
  # 256-px frame): within 4 but not within 2.
  m = _single([False] * 2, [False] * 2, [(3.5, 0)] * 2, 0, 'first',
              gt_xy=(255.5, 10.0))
  _check(m, {**_per_threshold('pts_within', [0, 0, 1, 1, 1])})


def test_ratio_of_sums_and_trackwise():
  # One video, two tracks, 4 frames, queries at 0, 'first' (frames 1..3).
  # Track A: gt visible only on frame 1, predicted there exactly.
  # Track B: gt visible on 1..3, prediction 100 px off everywhere.
  gt = np.zeros((1, 2, 4, 2), np.float32) + 64
  pred = gt.copy()
  pred[0, 1] += 100
  gt_occ = np.array([[[False, False, True, True], [False] * 4]])
  pred_occ = gt_occ.copy()
  query = np.zeros((1, 2, 3), np.float32)
  m = evals.compute_tapvid_metrics(query, gt_occ, gt, pred_occ, pred, 'first')
  # Pooled: within 1 of 4 visible = 0.25 (a mean of per-track ratios would be
  # 0.5); jaccard TP 1 / (4 + FP 3) = 1/7.
  _check(m, {'average_pts_within_thresh': 0.25, 'average_jaccard': 1 / 7,
             'occlusion_accuracy': 1.0})
  tw = evals.compute_tapvid_metrics(query, gt_occ, gt, pred_occ, pred, 'first',
                                    get_trackwise_metrics=True)
  for name, value in tw.items():
    assert value.shape == (1, 2), name
  _check(tw, {'average_pts_within_thresh': [[1.0, 0.0]],
              'average_jaccard': [[1.0, 0.0]],
              'occlusion_accuracy': [[1.0, 1.0]]})


def test_batch_elements_are_separate_videos():
  gt = np.zeros((2, 1, 3, 2), np.float32)
  pred = gt.copy()
  pred[1] += 10  # video 1 is 10 px off: within 16 only
  occ = np.zeros((2, 1, 3), bool)
  query = np.zeros((2, 1, 3), np.float32)
  m = evals.compute_tapvid_metrics(query, occ, gt, occ, pred, 'strided')
  _check(m, {'average_pts_within_thresh': [1.0, 0.2],
             'average_jaccard': [1.0, 0.2]})
  tw = evals.compute_tapvid_metrics(query, occ, gt, occ, pred, 'strided',
                                    get_trackwise_metrics=True)
  assert tw['jaccard_8'].shape == (2, 1)


def test_integer_zero_one_occlusion_is_accepted():
  occ = np.zeros((1, 1, 3), np.int64)
  tracks = np.zeros((1, 1, 3, 2), np.float32)
  m = evals.compute_tapvid_metrics(np.zeros((1, 1, 3)), occ, tracks, occ,
                                   tracks, 'first')
  _check(m, {'average_jaccard': 1.0})


@pytest.mark.parametrize('bad, match', [
    ('query_points', 'query_points must have shape'),
    ('gt_tracks', 'gt_tracks must have shape'),
    ('pred_occluded', 'pred_occluded must have shape'),
    ('pred_tracks', r'pred_tracks must have shape .*\(1, 2, 3, 2\)'),
])
def test_shape_errors_name_the_argument(bad, match):
  args = dict(query_points=np.zeros((1, 2, 3)),
              gt_occluded=np.zeros((1, 2, 3), bool),
              gt_tracks=np.zeros((1, 2, 3, 2)),
              pred_occluded=np.zeros((1, 2, 3), bool),
              pred_tracks=np.zeros((1, 2, 3, 2)))
  args[bad] = args[bad][:, :1]
  with pytest.raises(ValueError, match=match):
    evals.compute_tapvid_metrics(query_mode='first', **args)


def test_bad_dtype_and_mode_raise():
  z = np.zeros((1, 1, 3), bool)
  t = np.zeros((1, 1, 3, 2))
  q = np.zeros((1, 1, 3))
  with pytest.raises(ValueError, match='pred_occluded must be a boolean'):
    evals.compute_tapvid_metrics(q, z, t, z.astype(np.float32) + 0.3, t,
                                 'first')
  with pytest.raises(ValueError, match='query_mode'):
    evals.compute_tapvid_metrics(q, z, t, z, t, 'q_first')
  with pytest.raises(ValueError, match='gt_occluded must have shape'):
    evals.compute_tapvid_metrics(q, z[0], t, z, t, 'first')


def test_average_over_videos_propagates_nan():
  a = {'average_jaccard': np.array([0.5]), 'occlusion_accuracy': np.array([1.])}
  b = {'average_jaccard': np.array([1.0, 0.0]),
       'occlusion_accuracy': np.array([0.5, 0.5])}
  means = tapvid_metrics.average_over_videos([a, b])
  assert means == {'average_jaccard': 0.5, 'occlusion_accuracy': 2 / 3}
  c = {'average_jaccard': np.array([NAN]), 'occlusion_accuracy': np.array([1.])}
  means = tapvid_metrics.average_over_videos([a, c])
  assert np.isnan(means['average_jaccard'])
  assert means['occlusion_accuracy'] == 1.0
  with pytest.raises(ValueError, match='at least one'):
    tapvid_metrics.average_over_videos([])
  with pytest.raises(ValueError, match='keys'):
    tapvid_metrics.average_over_videos([a, {'average_jaccard': 1.0}])


def test_format_metrics():
  text = tapvid_metrics.format_metrics(
      {'average_jaccard': np.array([0.5, 1.0]), 'occlusion_accuracy': 0.25},
      title='davis strided 256x256')
  lines = text.splitlines()
  assert lines[0] == 'davis strided 256x256'
  assert lines[1].startswith('occlusion_accuracy')
  assert lines[1].endswith('25.00')
  assert lines[2].startswith('average_jaccard') and lines[2].endswith('75.00')


def _loop_metrics(query, gt_occ, gt, pred_occ, pred, mode):
  """Plain-Python restatement of the TAP-Vid metrics, one video [n, T]."""
  num_frames = gt_occ.shape[1]
  out = {}
  pairs = []
  for n in range(gt_occ.shape[0]):
    q = int(np.round(query[n, 0])) % num_frames
    for t in range(num_frames):
      if (mode == 'strided' and t != q) or (mode == 'first' and t > q):
        pairs.append((n, t))
  agree = sum(gt_occ[n, t] == pred_occ[n, t] for n, t in pairs)
  out['occlusion_accuracy'] = agree / len(pairs)
  vis = [(n, t) for n, t in pairs if not gt_occ[n, t]]
  for d in (1, 2, 4, 8, 16):
    def close(n, t, d=d):
      return float(np.sum((pred[n, t] - gt[n, t]) ** 2)) < d * d
    tp = sum(close(n, t) and not pred_occ[n, t] for n, t in vis)
    fp = sum((gt_occ[n, t] or not close(n, t)) and not pred_occ[n, t]
             for n, t in pairs)
    out[f'pts_within_{d}'] = sum(close(n, t) for n, t in vis) / len(vis)
    out[f'jaccard_{d}'] = tp / (len(vis) + fp)
  return out


@pytest.mark.parametrize('mode', ['first', 'strided'])
def test_random_cases_match_a_plain_loop(mode):
  rng = np.random.default_rng(7)
  b, n, t = 3, 5, 9
  gt = rng.uniform(0, 256, (b, n, t, 2))
  pred = gt + rng.normal(0, 6, gt.shape) * (rng.uniform(size=gt.shape) < 0.8)
  gt_occ = rng.uniform(size=(b, n, t)) < 0.3
  pred_occ = rng.uniform(size=(b, n, t)) < 0.3
  query = np.zeros((b, n, 3))
  query[..., 0] = rng.integers(0, t - 2, (b, n))
  m = evals.compute_tapvid_metrics(query, gt_occ, gt, pred_occ, pred, mode)
  for i in range(b):
    expected = _loop_metrics(query[i], gt_occ[i], gt[i], pred_occ[i],
                             pred[i], mode)
    for name, value in expected.items():
      np.testing.assert_allclose(m[name][i], value, rtol=1e-12, err_msg=name)
