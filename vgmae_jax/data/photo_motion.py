"""Motion of the camera and the sprites of a real-photo video (numpy).

Sampled for `photo_scenes`; every path is a smooth function of the frame
index (constant velocity plus a small acceleration, constant rotation and
zoom rates) and is kept as per-frame arrays [T, ...].

* `sample_camera`: a view of the photo (its size, the per-video scale, a
  fraction of the photo in [min_view, max_view]; its position, the crop)
  moving with speed in [min_pan, max_pan] view widths per frame, rotating
  and zooming, kept wholly inside the photo in every frame (retried with
  damped motion until it fits).
* `sample_sprite`: a sprite's path in width units, its shape and the disc
  of another photo it is cut from; with probability `enter_leave` its
  centre crosses a frame edge during the video (`crossing_path`).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from vgmae_jax.data import photo_warps

# Photos whose shorter side is below this (px) are cut whole into sprites.
SMALL_PHOTO = 128


def sample_camera(rng: np.random.Generator, num_frames: int, aspect: float,
                  photo_shape: tuple[int, int], *, min_pan: float,
                  max_pan: float, max_zoom: float, max_rotation: float,
                  min_view: float, max_view: float) -> dict[str, Any]:
  """Camera path keeping the whole view inside the photo in every frame.

  Args:
    rng: the scene generator.
    num_frames: T.
    aspect: H / W of the frames.
    photo_shape: (h, w) of the photo, px.
    min_pan, max_pan: speed range, view widths per frame (retries damp the
      speed, never below min_pan).
    max_zoom: maximum |d log zoom / d frame|.
    max_rotation: maximum angular speed, rad per frame.
    min_view, max_view: range of the view width as a fraction of
      min(w, h / aspect).

  Returns:
    {'centre': float [T, 2] photo px, 'theta': float [T] rad, 'zoom': float
     [T], 'view': float (photo px per view width at zoom 1)}.

  Raises:
    RuntimeError: no path fits in 64 tries.
  """
  hp, wp = photo_shape
  t = np.arange(num_frames, dtype=np.float64)
  corners = np.array([[-0.5, -0.5 * aspect], [0.5, -0.5 * aspect],
                      [-0.5, 0.5 * aspect], [0.5, 0.5 * aspect]])
  for attempt in range(64):
    damp = 0.9**attempt
    view = rng.uniform(min_view, max_view) * min(wp, hp / aspect)
    speed = max(rng.uniform(min_pan, max_pan) * damp, min_pan)
    direction = rng.uniform(0., 2 * np.pi)
    vel = speed * view * np.array([np.cos(direction), np.sin(direction)])
    acc = rng.normal(0., 0.15 * max_pan * damp / max(num_frames, 1),
                     2) * view
    omega = rng.uniform(-max_rotation, max_rotation) * damp
    theta0 = rng.uniform(-0.3, 0.3)
    zoom_rate = rng.uniform(-max_zoom, max_zoom) * damp
    zoom = np.exp(zoom_rate * (t - (num_frames - 1) / 2.))
    offset = vel[None] * t[:, None] + 0.5 * acc[None] * t[:, None]**2
    offset -= offset.mean(0, keepdims=True)
    theta = theta0 + omega * (t - (num_frames - 1) / 2.)
    # Extent of the view (in photo px) relative to its centre, every frame.
    rel = np.einsum('tij,cj->tci', photo_warps.rot(theta), corners) * (
        zoom * view)[:, None, None]
    lo = -(rel.min(1) + offset).min(0)       # centre must be >= lo
    hi = np.array([wp, hp]) - (rel.max(1) + offset).max(0)
    if np.all(hi > lo):
      centre0 = rng.uniform(lo, hi)
      return {'centre': centre0[None] + offset, 'theta': theta,
              'zoom': zoom, 'view': view}
  raise RuntimeError('no camera path fits the photo: lower min_pan, '
                     'max_view or num_frames')


def crossing_path(rng: np.random.Generator, sprite: dict[str, Any],
                  mid: np.ndarray, vel: np.ndarray, acc: np.ndarray,
                  num_frames: int, aspect: float) -> None:
  """Moves the sprite's path so its centre crosses a frame edge (entering
  or leaving, equally likely) at a random frame in the middle 60 %."""
  entering = rng.random() < 0.5
  t_cross = rng.uniform(0.2, 0.8) * (num_frames - 1)
  speed = np.hypot(*vel)
  d = vel / speed if speed > 0 else np.array([1., 0.])
  with np.errstate(divide='ignore', invalid='ignore'):
    lo = (np.zeros(2) - mid) / d
    hi = (np.array([1., aspect]) - mid) / d
  lo, hi = np.where(np.isnan(lo), -np.inf, lo), np.where(np.isnan(hi),
                                                         np.inf, hi)
  # The line mid + l d is inside the frame for l_in <= l <= l_out.
  l_in = np.max(np.minimum(lo, hi))
  l_out = np.min(np.maximum(lo, hi))
  edge = mid + (l_in if entering else l_out) * d
  tc = np.arange(num_frames, dtype=np.float64) - t_cross
  sprite['pos'] = (edge[None] + vel[None] * tc[:, None]
                   + 0.5 * acc[None] * tc[:, None]**2)


def sample_sprite(rng: np.random.Generator, num_frames: int, aspect: float,
                  photo_shape: tuple[int, int], *, min_speed: float,
                  max_speed: float, max_rotation: float, max_zoom: float,
                  edge: str, enter_leave: float) -> dict[str, Any]:
  """A sprite's path and shape, and the disc of its photo it shows.

  Args:
    rng: the scene generator.
    num_frames, aspect: as `sample_camera`.
    photo_shape: (h, w) of the sprite's source photo, px; one with a side
      below SMALL_PHOTO is cut (nearly) whole.
    min_speed, max_speed: speed range, width units per frame.
    max_rotation: maximum angular speed, rad per frame.
    max_zoom: maximum |d log scale / d frame|.
    edge: 'hard', 'soft' or 'mixed' (one of the two, equally likely).
    enter_leave: probability that the centre crosses a frame edge.

  Returns:
    {'pos': float [T, 2] width units, 'angle': float [T], 'scale': float
     [T] (width units per material unit), 'stretch', 'harmonics' [3],
     'phases' [3], 'softness' (the shape, `photo_warps.shape_margin`),
     'crop_centre' [2] px, 'crop_radius' px, 'crop_angle'}.
  """
  hp, wp = photo_shape
  t = np.arange(num_frames, dtype=np.float64)
  radius = rng.uniform(0.08, 0.22)
  mid = np.array([rng.uniform(0.15, 0.85), rng.uniform(0.15, 0.85) * aspect])
  speed = rng.uniform(min_speed, max_speed)
  direction = rng.uniform(0., 2 * np.pi)
  vel = speed * np.array([np.cos(direction), np.sin(direction)])
  acc = rng.normal(0., 0.1 * max_speed / max(num_frames, 1), 2)
  tc = t - (num_frames - 1) / 2.
  pos = mid[None] + vel[None] * tc[:, None] + 0.5 * acc[None] * tc[:, None]**2
  small = min(hp, wp) < SMALL_PHOTO   # cut whole
  crop_r = rng.uniform(*((0.3, 0.45) if small else (0.12, 0.3))) * min(hp, wp)
  margin = 1.6 * crop_r
  crop_c = np.array(
      [rng.uniform(min(margin, wp / 2), max(wp - margin, wp / 2)),
       rng.uniform(min(margin, hp / 2), max(hp - margin, hp / 2))])
  if edge == 'mixed':
    edge = 'soft' if rng.random() < 0.5 else 'hard'
  sprite = {
      'pos': pos,                                                  # [T, 2]
      'angle': rng.uniform(-np.pi, np.pi) + rng.uniform(
          -max_rotation, max_rotation) * tc,                       # [T]
      'scale': radius * np.exp(rng.uniform(-max_zoom, max_zoom) * tc),
      'stretch': float(np.exp(rng.uniform(-0.3, 0.3))),
      'harmonics': rng.uniform(-0.12, 0.12, 3),
      'phases': rng.uniform(0., 2 * np.pi, 3),
      'softness': float(rng.uniform(0.08, 0.3)) if edge == 'soft' else 0.,
      'crop_centre': crop_c, 'crop_radius': crop_r,
      'crop_angle': rng.uniform(-np.pi, np.pi),
  }
  if enter_leave > 0 and rng.random() < enter_leave:
    crossing_path(rng, sprite, mid, vel, acc, num_frames, aspect)
  return sprite


