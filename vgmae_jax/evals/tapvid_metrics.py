# Copyright 2026 The vgmae_jax Authors.
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""TAP-Vid 2-D point-tracking metrics, with the reference semantics.

Re-implemented from the metric definition (TAP-Vid paper, section 3), matching
the TAP-Vid reference evaluation (tapnet `compute_tapvid_metrics`) that every
published number comes from. Conventions, stated once:

* `query_points` [b, n, 3] are (t, y, x). Only t is used: the query frame is
  `np.round(t)` (halves round to even: 2.5 -> 2), negative indices wrap
  numpy-style (-1 is the last frame) and an index >= T raises.
* Tracks [b, n, T, 2] are (x, y) raster pixels of a 256x256 frame ((0, 0) is
  the top-left corner of the top-left pixel); nothing is clipped.
* Occlusion [b, n, T] is bool, True = occluded.
* 'strided' evaluates every frame but the query frame; 'first' only frames
  strictly after the query frame. Ground-truth occlusion does not change
  which frames are evaluated.
* Within-d is strict: squared distance < d**2. Thresholds d = 1, 2, 4, 8, 16.
* Every metric is a ratio of counts pooled over all evaluated (point, frame)
  pairs of one video (or of one track with `get_trackwise_metrics=True`).
  Division by zero is not guarded: 0/0 is NaN, exactly as in the reference.
  In particular zero query points (n = 0) give NaN for every metric (no
  error, no warning: the library contract); the command-line tools reject an
  empty query list before they get here.
"""

from typing import Dict, Mapping, Optional, Sequence

import numpy as np

THRESHOLDS = (1, 2, 4, 8, 16)
QUERY_MODES = ('first', 'strided')
METRIC_NAMES = (
    ('occlusion_accuracy',)
    + tuple(f'pts_within_{d}' for d in THRESHOLDS)
    + tuple(f'jaccard_{d}' for d in THRESHOLDS)
    + ('average_jaccard', 'average_pts_within_thresh'))


class QueryFrameError(IndexError, ValueError):
  """A rounded query frame is outside [-T, T) (an IndexError, as in tapnet)."""


def _as_bool(name: str, x: np.ndarray) -> np.ndarray:
  """Returns `x` as bool; accepts bool or integer arrays holding only 0/1."""
  if x.dtype == np.bool_:
    return x
  if np.issubdtype(x.dtype, np.integer) and np.all((x == 0) | (x == 1)):
    return x.astype(bool)
  raise ValueError(
      f'{name} must be a boolean array (True = occluded), got dtype '
      f'{x.dtype}.')


def _check_shapes(query_points, gt_occluded, gt_tracks, pred_occluded,
                  pred_tracks) -> None:
  """Raises ValueError naming the argument whose shape is inconsistent."""
  if gt_occluded.ndim != 3:
    raise ValueError(
        f'gt_occluded must have shape [b, n, t], got shape '
        f'{gt_occluded.shape}.')
  b, n, t = gt_occluded.shape
  expected = {
      'query_points': (query_points, (b, n, 3), '[b, n, 3] as (t, y, x)'),
      'gt_tracks': (gt_tracks, (b, n, t, 2), '[b, n, t, 2] as (x, y)'),
      'pred_occluded': (pred_occluded, (b, n, t), '[b, n, t]'),
      'pred_tracks': (pred_tracks, (b, n, t, 2), '[b, n, t, 2] as (x, y)'),
  }
  for name, (array, shape, layout) in expected.items():
    if array.shape != shape:
      raise ValueError(
          f'{name} must have shape {layout} = {shape} (b, n, t taken from '
          f'gt_occluded {gt_occluded.shape}), got shape {array.shape}.')


def evaluation_frames(query_points: np.ndarray, num_frames: int,
                      query_mode: str) -> np.ndarray:
  """Which (point, frame) pairs are scored.

  Args:
    query_points: [b, n, 3] float, (t, y, x); only t is read.
    num_frames: T, the number of frames of the tracks.
    query_mode: 'first' (frames strictly after the query frame) or 'strided'
      (every frame except the query frame).

  Returns:
    bool [b, n, T], True where the pair is evaluated.

  Raises:
    ValueError: unknown `query_mode`.
    QueryFrameError: (an IndexError) a rounded t is >= T or < -T.
  """
  eye = np.eye(num_frames, dtype=np.int32)
  if query_mode == 'first':
    # Row q is 1 on frames q+1 .. T-1.
    table = np.cumsum(eye, axis=1) - eye
  elif query_mode == 'strided':
    table = 1 - eye
  else:
    raise ValueError(
        f"query_mode must be one of {QUERY_MODES}, got {query_mode!r}.")
  query_frame = np.round(query_points[..., 0]).astype(np.int32)
  bad = (query_frame >= num_frames) | (query_frame < -num_frames)
  if np.any(bad):
    raise QueryFrameError(
        f'query_points[..., 0] rounds to frame indices outside [-{num_frames}, '
        f'{num_frames}) for a video of {num_frames} frames, e.g. '
        f't = {query_points[..., 0][bad][0]!r}.')
  return table[query_frame] > 0


def compute_tapvid_metrics(
    query_points: np.ndarray,
    gt_occluded: np.ndarray,
    gt_tracks: np.ndarray,
    pred_occluded: np.ndarray,
    pred_tracks: np.ndarray,
    query_mode: str,
    get_trackwise_metrics: bool = False,
) -> Dict[str, np.ndarray]:
  """Computes the TAP-Vid metrics for a batch of videos.

  Args:
    query_points: float [b, n, 3], (t, y, x) with t a frame index (only t is
      used).
    gt_occluded: bool [b, n, T], True where the ground truth is occluded.
    gt_tracks: float [b, n, T, 2], ground-truth (x, y) raster pixels of a
      256x256 frame.
    pred_occluded: bool [b, n, T], True where the prediction says occluded.
    pred_tracks: float [b, n, T, 2], predicted (x, y), same pixels.
    query_mode: 'first' or 'strided' (see module docstring).
    get_trackwise_metrics: if True, pool counts per track instead of per video.

  Returns:
    Dict with keys `METRIC_NAMES` ('occlusion_accuracy', 'pts_within_{d}',
    'jaccard_{d}' for d in 1, 2, 4, 8, 16, 'average_jaccard',
    'average_pts_within_thresh'), each float64 [b] (or [b, n] trackwise),
    fractions in [0, 1] or NaN where a count ratio is 0/0.

  Raises:
    ValueError: on inconsistent shapes, non-boolean occlusion or an unknown
      query mode.
    QueryFrameError: (IndexError) a query frame index is >= T.
  """
  query_points = np.asarray(query_points)
  gt_tracks = np.asarray(gt_tracks)
  pred_tracks = np.asarray(pred_tracks)
  gt_occluded = _as_bool('gt_occluded', np.asarray(gt_occluded))
  pred_occluded = _as_bool('pred_occluded', np.asarray(pred_occluded))
  _check_shapes(query_points, gt_occluded, gt_tracks, pred_occluded,
                pred_tracks)
  if query_mode not in QUERY_MODES:
    raise ValueError(
        f"query_mode must be one of {QUERY_MODES}, got {query_mode!r}.")

  axes = (2,) if get_trackwise_metrics else (1, 2)
  evaluated = evaluation_frames(query_points, gt_occluded.shape[2], query_mode)
  visible = ~gt_occluded
  pred_visible = ~pred_occluded
  sq_dist = np.sum(np.square(pred_tracks - gt_tracks), axis=-1)

  metrics = {}
  with np.errstate(divide='ignore', invalid='ignore'):
    metrics['occlusion_accuracy'] = (
        np.sum((pred_occluded == gt_occluded) & evaluated, axis=axes)
        / np.sum(evaluated, axis=axes))
    num_visible = np.sum(visible & evaluated, axis=axes)
    for d in THRESHOLDS:
      close = sq_dist < np.square(d)
      correct = close & visible
      metrics[f'pts_within_{d}'] = (
          np.sum(correct & evaluated, axis=axes) / num_visible)
      true_pos = np.sum(correct & pred_visible & evaluated, axis=axes)
      # A visible prediction is a false positive if the gt is occluded or the
      # point is too far; a far visible point is thus also a miss (it is in
      # num_visible but not in true_pos).
      false_pos = np.sum(((~visible) | (~close)) & pred_visible & evaluated,
                         axis=axes)
      metrics[f'jaccard_{d}'] = true_pos / (num_visible + false_pos)
  metrics['average_jaccard'] = np.mean(
      np.stack([metrics[f'jaccard_{d}'] for d in THRESHOLDS]), axis=0)
  metrics['average_pts_within_thresh'] = np.mean(
      np.stack([metrics[f'pts_within_{d}'] for d in THRESHOLDS]), axis=0)
  return {name: metrics[name] for name in METRIC_NAMES}


def average_over_videos(
    per_video: Sequence[Mapping[str, np.ndarray]]) -> Dict[str, float]:
  """Dataset means: the sum of per-video values divided by the video count.

  As in the reference evaluation loop, NaN values are not skipped: one NaN
  video makes that metric's dataset mean NaN.

  Args:
    per_video: outputs of `compute_tapvid_metrics` (one per batch, each value
      [b] per video; b may differ between entries) or dicts of scalars.

  Returns:
    Dict metric name -> float mean over all videos (fraction, not percent).

  Raises:
    ValueError: if `per_video` is empty, the dicts have different keys, or a
      value is not a scalar / 1-D per-video array.
  """
  if not per_video:
    raise ValueError('per_video must hold at least one metrics dict, got none.')
  keys = list(per_video[0].keys())
  sums = {k: 0.0 for k in keys}
  count = None
  for i, metrics in enumerate(per_video):
    if set(metrics.keys()) != set(keys):
      raise ValueError(
          f'per_video[{i}] has keys {sorted(metrics)}, expected '
          f'{sorted(keys)}.')
    n = None
    for k in keys:
      v = np.asarray(metrics[k], dtype=np.float64)
      if v.ndim > 1:
        raise ValueError(
            f'per_video[{i}][{k!r}] must be a scalar or [b] per-video array, '
            f'got shape {v.shape} (average trackwise metrics per video first).')
      v = v.reshape(-1)
      if n is not None and v.size != n:
        raise ValueError(f'per_video[{i}] values have different lengths.')
      n = v.size
      sums[k] = sums[k] + np.sum(v)
    count = n if count is None else count + n
  return {k: float(sums[k] / count) for k in keys}


def format_metrics(metrics: Mapping[str, np.ndarray],
                   title: Optional[str] = None,
                   scale: float = 100.0) -> str:
  """Formats metrics as an aligned text table (values x `scale`, i.e. %).

  Args:
    metrics: name -> scalar or array; arrays are shown as their mean, NaN
      propagating (so a per-video [b] array prints the dataset mean).
    title: optional first line, e.g. 'davis strided 256x256'.
    scale: multiplier for display; 100 gives the percentages papers report.

  Returns:
    A multi-line string, one 'name  value' row per metric.
  """
  names = [n for n in METRIC_NAMES if n in metrics]
  names += [n for n in metrics if n not in names]
  width = max(len(n) for n in names) if names else 0
  lines = [title] if title else []
  for name in names:
    value = float(np.mean(np.asarray(metrics[name], dtype=np.float64)))
    lines.append(f'{name:<{width}}  {value * scale:8.2f}')
  return '\n'.join(lines)


def print_metrics(metrics: Mapping[str, np.ndarray],
                  title: Optional[str] = None,
                  scale: float = 100.0) -> None:
  """Prints `format_metrics(metrics, title, scale)`."""
  print(format_metrics(metrics, title=title, scale=scale))
