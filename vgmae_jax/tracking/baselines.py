"""Baseline trackers evaluated under the same evaluator as the zero-shot one.

`track_zero_motion` is the floor any tracker must beat: every point stays at
its query position and is always visible. It needs no model, so it also runs
on any TAP-Vid example directly at the evaluation resolution.
"""
from typing import Any

import numpy as np

Array = Any


def track_zero_motion(query_points: Array,
                      num_frames: int) -> tuple[np.ndarray, np.ndarray]:
  """Zero-motion tracker.

  Args:
    query_points: [Q, 3] (t, y, x); (x, y) in raster pixels of any
      resolution (the output uses the same pixels).
    num_frames: T >= 1, the number of video frames.

  Returns:
    tracks: [Q, T, 2] float32 (x, y), the query position on every frame.
    occluded: [Q, T] bool, all False.

  Raises:
    ValueError: on a malformed `query_points` or `num_frames`.
  """
  query_points = np.asarray(query_points, np.float32)
  if query_points.ndim != 2 or query_points.shape[1] != 3:
    raise ValueError(f'query_points must have shape [Q, 3] (t, y, x), got '
                     f'{query_points.shape}')
  if int(num_frames) < 1:
    raise ValueError(f'num_frames must be >= 1, got {num_frames}')
  xy = query_points[:, [2, 1]]
  tracks = np.repeat(xy[:, None, :], int(num_frames), axis=1)
  occluded = np.zeros(tracks.shape[:2], bool)
  return tracks, occluded
