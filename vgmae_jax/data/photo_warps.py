"""The warps of a real-photo scene and exact tracks through them (numpy).

A scene (`photo_scenes`) is a camera over a photo plus sprites. Coordinates:
width units (x, y) = (u / W, v / W) in the image; photo pixels (level-0
raster coordinates) on the background photo; sprite-local coordinates (the
unit-radius shape frame) on each sprite. Every function is vectorised over
frames `t` (an int or an int array broadcasting with the points).
"""
from typing import Any

import numpy as np


def rot(angle: np.ndarray) -> np.ndarray:
  """[..., 2, 2] rotation matrices."""
  c, s = np.cos(angle), np.sin(angle)
  return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def camera_to_photo(cam, t, x, y, aspect):
  """Width-unit image coords (x, y) at frame t -> photo px (level 0)."""
  r = rot(cam['theta'][t])
  dx, dy = x - 0.5, y - 0.5 * aspect
  s = cam['zoom'][t] * cam['view']
  px = cam['centre'][t, 0] + s * (r[..., 0, 0] * dx + r[..., 0, 1] * dy)
  py = cam['centre'][t, 1] + s * (r[..., 1, 0] * dx + r[..., 1, 1] * dy)
  return px, py


def photo_to_camera(cam, t, px, py, aspect):
  """Inverse of `_camera_to_photo`; t may be an array broadcasting with px."""
  r = rot(cam['theta'][t])
  s = cam['zoom'][t] * cam['view']
  ex = (px - cam['centre'][t, 0]) / s
  ey = (py - cam['centre'][t, 1]) / s
  # R^T e
  dx = r[..., 0, 0] * ex + r[..., 1, 0] * ey
  dy = r[..., 0, 1] * ex + r[..., 1, 1] * ey
  return dx + 0.5, dy + 0.5 * aspect


def to_local(sprite, t, x, y):
  r = rot(sprite['angle'][t])
  ex = (x - sprite['pos'][t, 0]) / sprite['scale'][t]
  ey = (y - sprite['pos'][t, 1]) / sprite['scale'][t]
  return (r[..., 0, 0] * ex + r[..., 1, 0] * ey,
          r[..., 0, 1] * ex + r[..., 1, 1] * ey)


def from_local(sprite, t, lx, ly):
  r = rot(sprite['angle'][t])
  s = sprite['scale'][t]
  return (sprite['pos'][t, 0] + s * (r[..., 0, 0] * lx + r[..., 0, 1] * ly),
          sprite['pos'][t, 1] + s * (r[..., 1, 0] * lx + r[..., 1, 1] * ly))


def shape_margin(sprite, lx, ly):
  """Signed distance-like margin R(angle) - rho (> 0 inside the shape)."""
  sx = np.asarray(lx / sprite['stretch'], np.float32)
  sy = np.asarray(ly * sprite['stretch'], np.float32)
  rho = np.hypot(sx, sy)
  ang = np.arctan2(sy, sx)
  boundary = 1.
  for k in range(3):
    boundary = boundary + np.float32(sprite['harmonics'][k]) * np.cos(
        (k + 2) * ang + np.float32(sprite['phases'][k]))
  return boundary - rho


def material_coords(scene, owner, tq, x, y, aspect):
  """Material coordinates [N, 2] of points (x, y) at frames tq owned by
  `owner` (-1: photo px of the background; j: sprite-j local coords)."""
  out = np.zeros((len(owner), 2))
  bg = owner < 0
  if bg.any():
    out[bg, 0], out[bg, 1] = camera_to_photo(scene['camera'], tq[bg], x[bg],
                                              y[bg], aspect)
  for j, sprite in enumerate(scene['sprites']):
    m = owner == j
    if m.any():
      out[m, 0], out[m, 1] = to_local(sprite, tq[m], x[m], y[m])
  return out


def track_material_points(scene, owner, material, num_frames, aspect):
  """Positions [N, T, 2] (width units) and occlusion [N, T] of material
  points (see `material_coords`) in every frame."""
  n = len(owner)
  t = np.arange(num_frames)[None, :]
  xy = np.zeros((n, num_frames, 2))
  bg = owner < 0
  if bg.any():
    xy[bg, :, 0], xy[bg, :, 1] = photo_to_camera(
        scene['camera'], t, material[bg, :1], material[bg, 1:], aspect)
  for j, sprite in enumerate(scene['sprites']):
    m = owner == j
    if m.any():
      xy[m, :, 0], xy[m, :, 1] = from_local(
          sprite, t, material[m, :1], material[m, 1:])
  occluded = ((xy[..., 0] < 0) | (xy[..., 0] > 1) | (xy[..., 1] < 0)
              | (xy[..., 1] > aspect))
  for j, sprite in enumerate(scene['sprites']):
    lx, ly = to_local(sprite, t, xy[..., 0], xy[..., 1])
    covers = shape_margin(sprite, lx, ly) >= 0.
    occluded |= covers & (owner[:, None] < j)
  return xy, occluded
