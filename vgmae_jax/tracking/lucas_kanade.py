"""Classical pyramidal Lucas-Kanade point tracker (OpenCV), no learning.

A baseline beside the learned trackers in every evaluator table: it needs no
training, so it shows where a learned tracker stands against plain image
alignment on the same videos.

Method (`track_lucas_kanade`):
* Frames are converted to 8-bit grey and tracked frame to frame with
  `cv2.calcOpticalFlowPyrLK` (window `win_size`, `max_level` pyramid levels),
  forwards from each query frame to the last frame and backwards to frame 0.
* Forward-backward check: every step is tracked back again; a point whose
  round trip misses its start by more than `fb_threshold` pixels, whose LK
  status fails, or that lies outside the frame is marked occluded on the
  frame it reached.
* A point that fails a step does not stop: it moves by the median step of
  the `num_neighbors` nearest points that passed it (the queries plus a
  `grid_size` x `grid_size` helper grid tracked alongside), so a point
  hidden by an occluder follows its surroundings and can be picked up again
  when it reappears.
* Every query frame's points are tracked separately (a query is visible on
  its own frame by definition).

Coordinates: queries and tracks are raster pixels, (0, 0) the image corner
and pixel (row i, col j) centred at (j + 0.5, i + 0.5) (docs/conventions.md);
OpenCV centres pixels on integers, so points are shifted by 0.5 on the way
in and out.

OpenCV (`opencv-python-headless`, the `lk` extra) is imported lazily, so
nothing else in the package needs it.
"""
from typing import Any

import numpy as np

Array = Any
INSTALL_HINT = ("tracker 'lucas_kanade' needs OpenCV: pip install "
                "'vgmae_jax[lk]' (opencv-python-headless)")


def import_cv2():
  """Returns the `cv2` module, or raises ImportError with the install line."""
  try:
    import cv2  # pylint: disable=g-import-not-at-top
  except ImportError as e:
    raise ImportError(INSTALL_HINT) from e
  return cv2


def to_gray_uint8(video: Array) -> np.ndarray:
  """float [T, H, W, 3] in [0, 1] (or uint8) -> uint8 [T, H, W] luma."""
  video = np.asarray(video)
  if video.ndim != 4 or video.shape[-1] not in (1, 3):
    raise ValueError(f'video must have shape [T, H, W, 3], got {video.shape}')
  if video.dtype != np.uint8:
    video = np.clip(np.round(np.asarray(video, np.float32) * 255.0), 0, 255)
  video = np.asarray(video, np.float32)
  if video.shape[-1] == 3:
    gray = video @ np.array([0.299, 0.587, 0.114], np.float32)
  else:
    gray = video[..., 0]
  return np.ascontiguousarray(np.clip(np.round(gray), 0, 255), np.uint8)


def _median_fallback(start, step, ok, num_neighbors):
  """Steps [P, 2] with failed points moved like their passing neighbours."""
  if ok.all():
    return step
  if not ok.any():
    return np.zeros_like(step)
  good = np.nonzero(ok)[0]
  bad = np.nonzero(~ok)[0]
  dist = np.linalg.norm(start[bad, None, :] - start[None, good, :], axis=-1)
  k = min(num_neighbors, len(good))
  nearest = np.argpartition(dist, k - 1, axis=1)[:, :k]
  out = step.copy()
  out[bad] = np.median(step[good][nearest], axis=1)
  return out


def _track_direction(cv2, gray, points, frames, *, lk_params, fb_threshold,
                     num_neighbors):
  """Tracks cv2-pixel points [P, 2] through `frames` (the first is home).

  Returns positions [len(frames), P, 2] and occluded [len(frames), P].
  """
  height, width = gray.shape[1:]
  positions = [points.astype(np.float32)]
  occluded = [np.zeros(len(points), bool)]
  for a, b in zip(frames[:-1], frames[1:]):
    start = positions[-1]
    p0 = start.reshape(-1, 1, 2)
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(gray[a], gray[b], p0, None,
                                          **lk_params)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(gray[b], gray[a], p1, None,
                                            **lk_params)
    p1, back = p1.reshape(-1, 2), back.reshape(-1, 2)
    fb_error = np.linalg.norm(back - start, axis=-1)
    finite = np.isfinite(p1).all(-1) & np.isfinite(fb_error)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & finite
    ok &= fb_error <= fb_threshold
    step = _median_fallback(start, np.where(finite[:, None], p1 - start, 0.0),
                            ok, num_neighbors)
    new = (start + step).astype(np.float32)
    inside = ((new[:, 0] >= -0.5) & (new[:, 0] <= width - 0.5) &
              (new[:, 1] >= -0.5) & (new[:, 1] <= height - 0.5))
    positions.append(new)
    occluded.append(~(ok & inside))
  return np.stack(positions), np.stack(occluded)


def track_lucas_kanade(video: Array, query_points: Array, *,
                       win_size: int = 21, max_level: int = 3,
                       fb_threshold: float = 1.0, grid_size: int = 16,
                       num_neighbors: int = 8, max_iterations: int = 30,
                       epsilon: float = 0.01
                       ) -> tuple[np.ndarray, np.ndarray]:
  """Tracks query points with pyramidal LK and a forward-backward check.

  Args:
    video: [T, H, W, 3] float in [0, 1] (or uint8), T >= 1.
    query_points: [Q, 3] (t, y, x): integer query frame t in [0, T), (x, y)
      raster pixels of this video.
    win_size: LK search window side, pixels (odd, >= 3).
    max_level: pyramid levels above full resolution (0 = none); level L
      follows motions up to ~win_size * 2**L / 2 pixels.
    fb_threshold: forward-backward round-trip error (pixels) above which a
      step fails and the point is marked occluded on that frame.
    grid_size: helper points per side of the grid tracked alongside the
      queries (supplies the neighbours of failed points; 0 = none).
    num_neighbors: passing points whose median step a failed point takes.
    max_iterations, epsilon: LK termination criteria per pyramid level.

  Returns:
    tracks: [Q, T, 2] float32 (x, y) raster pixels.
    occluded: [Q, T] bool.

  Raises:
    ValueError: on malformed inputs. ImportError: OpenCV is missing (the
      message names the extra to install).
  """
  gray = to_gray_uint8(video)
  query_points = np.asarray(query_points, np.float32)
  if query_points.ndim != 2 or query_points.shape[1] != 3:
    raise ValueError(f'query_points must have shape [Q, 3] (t, y, x), got '
                     f'{query_points.shape}')
  if win_size < 3 or win_size % 2 == 0:
    raise ValueError(f'win_size must be an odd integer >= 3, got {win_size}')
  if max_level < 0 or num_neighbors < 1 or fb_threshold <= 0:
    raise ValueError(
        f'need max_level >= 0, num_neighbors >= 1 and fb_threshold > 0, got '
        f'{max_level}, {num_neighbors}, {fb_threshold}')
  num_frames, height, width = gray.shape
  frame_of = np.round(query_points[:, 0]).astype(int)
  if len(frame_of) and (frame_of.min() < 0 or frame_of.max() >= num_frames):
    raise ValueError(f'query_points t must lie in [0, {num_frames}), got '
                     f'[{frame_of.min()}, {frame_of.max()}]')
  tracks = np.zeros((len(query_points), num_frames, 2), np.float32)
  occluded = np.zeros((len(query_points), num_frames), bool)
  if not len(query_points):
    return tracks, occluded
  cv2 = import_cv2()
  lk_params = dict(
      winSize=(int(win_size), int(win_size)), maxLevel=int(max_level),
      criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT,
                int(max_iterations), float(epsilon)))
  if grid_size > 0:
    gx = (np.arange(grid_size) + 0.5) * width / grid_size - 0.5
    gy = (np.arange(grid_size) + 0.5) * height / grid_size - 0.5
    grid = np.stack(np.meshgrid(gx, gy), -1).reshape(-1, 2)
  else:
    grid = np.zeros((0, 2))
  for t0 in np.unique(frame_of):
    index = np.nonzero(frame_of == t0)[0]
    xy = query_points[index][:, [2, 1]] - 0.5  # raster -> OpenCV pixels
    points = np.concatenate([xy, grid]).astype(np.float32)
    for frames in (list(range(t0, num_frames)), list(range(t0, -1, -1))):
      pos, occ = _track_direction(
          cv2, gray, points, frames, lk_params=lk_params,
          fb_threshold=fb_threshold, num_neighbors=num_neighbors)
      tracks[index[:, None], np.array(frames)[None]] = np.swapaxes(
          pos[:, :len(index)], 0, 1) + 0.5
      occluded[index[:, None], np.array(frames)[None]] = np.swapaxes(
          occ[:, :len(index)], 0, 1)
  return tracks, occluded
