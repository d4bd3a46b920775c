"""The warps of a real-photo scene and exact tracks through them (numpy).

A scene (`photo_scenes`) is a camera over a photo plus sprites. Coordinates:
width units (x, y) = (u / W, v / W) in the image; photo pixels (level-0
raster coordinates) on the background photo; sprite-material coordinates
(the unit-radius shape frame, where the sprite's texture and shape are
defined) on each sprite. Every function is vectorised over frames `t` (an
int or an int array broadcasting with the points).

A sprite maps material coordinates m to the image by a smooth deformation
D_t (identity for rigid sprites, `sample_deformation`) followed by its
similarity transform A_t (position, rotation, scale): x = A_t(D_t(m)). The
deformation is an affine strain plus low-frequency sinusoidal waves,

    D_t(m) = (I + E_t) m + w_t(m),
    w_t(m) = sum_k a_k(t) u_k sin(v_k . m + phi_k(t)),

with the traceless symmetric strain E_t = [[e0, e1], [e1, -e0]] (|e0|, |e1|
<= s / 2, so |E_t| <= s / sqrt(2)) and two waves (|a_k(t)| <= s / 2, unit
u_k, |v_k| in [pi / 2, pi] rad per material unit: a wavelength of 1-2
sprite diameters), for a strength s <= `MAX_NONRIGID`. Then
|(I + E_t)^-1 grad w_t| <= pi s / (1 - s / sqrt(2)) < 1, so D_t is a
diffeomorphism, and its inverse (`undeform`) is computed by fixed-point
steps (a contraction) followed by Newton steps, to a residual below 1e-12
material units (~1e-10 px at 256 x 256).
"""
from typing import Any

import numpy as np

MAX_NONRIGID = 0.2     # contraction of the inverse iteration <= 0.73
_NUM_WAVES = 2
_FIXED_POINT_STEPS = 6
_MAX_NEWTON_STEPS = 12
_TOLERANCE = 1e-12     # material units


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


def affine_to_local(sprite, t, x, y):
  """Image width units -> A_t^-1 (x, y): the deformed local frame."""
  r = rot(sprite['angle'][t])
  ex = (x - sprite['pos'][t, 0]) / sprite['scale'][t]
  ey = (y - sprite['pos'][t, 1]) / sprite['scale'][t]
  return (r[..., 0, 0] * ex + r[..., 1, 0] * ey,
          r[..., 0, 1] * ex + r[..., 1, 1] * ey)


def to_local(sprite, t, x, y):
  """Image width units -> sprite-material coords D_t^-1(A_t^-1 (x, y))."""
  lx, ly = affine_to_local(sprite, t, x, y)
  if sprite['deform'] is None:
    return lx, ly
  return undeform(sprite['deform'], t, lx, ly)


def from_local(sprite, t, lx, ly):
  """Sprite-material coords -> image width units A_t(D_t(m))."""
  if sprite['deform'] is not None:
    lx, ly = deform(sprite['deform'], t, lx, ly)
  r = rot(sprite['angle'][t])
  s = sprite['scale'][t]
  return (sprite['pos'][t, 0] + s * (r[..., 0, 0] * lx + r[..., 0, 1] * ly),
          sprite['pos'][t, 1] + s * (r[..., 1, 0] * lx + r[..., 1, 1] * ly))


# ------------------------------------------------------------ deformation
def _wave(rng, t, num_frames, amplitude):
  """amplitude * U(0.5, 1) * sin(2 pi f t / T + phase), f in [0.25, 1]."""
  amp = amplitude * rng.uniform(0.5, 1.0)
  freq = rng.uniform(0.25, 1.0)
  return amp * np.sin(2 * np.pi * freq * t / max(num_frames, 1)
                      + rng.uniform(0., 2 * np.pi))


def sample_deformation(rng: np.random.Generator, num_frames: int,
                       strength: float) -> dict[str, Any] | None:
  """A sprite's smooth time-varying deformation D_t (module docstring).

  Args:
    rng: the video's deformation generator.
    num_frames: T.
    strength: s in [0, MAX_NONRIGID]: the largest displacement of the waves
      (material units, i.e. sprite radii) and sqrt(2) x the largest strain.

  Returns:
    None for strength 0, else {'strength': s, 'strain': float [T, 2]
    (E_t = [[e0, e1], [e1, -e0]]), 'amplitude': float [T, K], 'direction':
    float [K, 2] (unit), 'wave': float [K, 2] (rad per material unit),
    'phase': float [T, K]}.
  """
  if strength <= 0:
    return None
  if strength > MAX_NONRIGID:
    raise ValueError(f'nonrigid: expected <= {MAX_NONRIGID} (invertible '
                     f'warps), got {strength!r}')
  t = np.arange(num_frames, dtype=np.float64)
  strain = np.stack([_wave(rng, t, num_frames, strength / 2)
                     for _ in range(2)], -1)
  amplitude = np.stack([_wave(rng, t, num_frames, strength / _NUM_WAVES)
                        for _ in range(_NUM_WAVES)], -1)
  angle = rng.uniform(0., 2 * np.pi, _NUM_WAVES)
  direction = np.stack([np.cos(angle), np.sin(angle)], -1)
  wave_angle = rng.uniform(0., 2 * np.pi, _NUM_WAVES)
  wave = rng.uniform(0.5 * np.pi, np.pi, _NUM_WAVES)[:, None] * np.stack(
      [np.cos(wave_angle), np.sin(wave_angle)], -1)
  phase = (rng.uniform(0., 2 * np.pi, _NUM_WAVES)[None]
           + rng.uniform(-0.2, 0.2, _NUM_WAVES)[None] * t[:, None])
  return {'strength': float(strength), 'strain': strain,
          'amplitude': amplitude, 'direction': direction, 'wave': wave,
          'phase': phase}


def _strained(deformation, t, mx, my):
  e0, e1 = deformation['strain'][t, 0], deformation['strain'][t, 1]
  return mx + e0 * mx + e1 * my, my + e1 * mx - e0 * my


def deform(deformation, t, mx, my):
  """D_t(m): material coords -> the deformed local frame (same shapes)."""
  lx, ly = _strained(deformation, t, mx, my)
  for k in range(deformation['wave'].shape[0]):
    wx, wy = deformation['wave'][k]
    s = deformation['amplitude'][t, k] * np.sin(
        wx * mx + wy * my + deformation['phase'][t, k])
    lx = lx + s * deformation['direction'][k, 0]
    ly = ly + s * deformation['direction'][k, 1]
  return lx, ly


def _jacobian(deformation, t, mx, my):
  """dD_t / dm as its four entries (j00, j01, j10, j11)."""
  e0, e1 = deformation['strain'][t, 0], deformation['strain'][t, 1]
  j00, j01, j10, j11 = 1. + e0, e1 + 0. * mx, e1 + 0. * mx, 1. - e0
  for k in range(deformation['wave'].shape[0]):
    wx, wy = deformation['wave'][k]
    c = deformation['amplitude'][t, k] * np.cos(
        wx * mx + wy * my + deformation['phase'][t, k])
    ux, uy = deformation['direction'][k]
    j00, j01 = j00 + c * ux * wx, j01 + c * ux * wy
    j10, j11 = j10 + c * uy * wx, j11 + c * uy * wy
  return j00, j01, j10, j11


def undeform(deformation, t, lx, ly):
  """D_t^-1: the deformed local frame -> material coords (same shapes).

  Fixed-point steps m <- (I + E_t)^-1 (l - waves(m)) (a contraction, see the
  module docstring) bring m close, then Newton steps converge to a residual
  |D_t(m) - l| below 1e-12.

  Raises:
    RuntimeError: not converged (cannot happen for strength <=
      MAX_NONRIGID; a guard against a broken deformation).
  """
  lx = np.asarray(lx, np.float64)
  ly = np.asarray(ly, np.float64)
  e0, e1 = deformation['strain'][t, 0], deformation['strain'][t, 1]
  det = 1. - e0 * e0 - e1 * e1   # det(I + E_t)

  def solve_strain(bx, by):  # (I + E_t)^-1 b
    return ((1. - e0) * bx - e1 * by) / det, ((1. + e0) * by - e1 * bx) / det

  mx, my = solve_strain(lx, ly)
  for _ in range(_FIXED_POINT_STEPS):
    dx, dy = deform(deformation, t, mx, my)
    sx, sy = _strained(deformation, t, mx, my)
    mx, my = solve_strain(lx - (dx - sx), ly - (dy - sy))
  for _ in range(_MAX_NEWTON_STEPS):
    dx, dy = deform(deformation, t, mx, my)
    rx, ry = dx - lx, dy - ly
    if np.size(rx) == 0 or max(np.abs(rx).max(), np.abs(ry).max()) < _TOLERANCE:
      return mx, my
    j00, j01, j10, j11 = _jacobian(deformation, t, mx, my)
    jdet = j00 * j11 - j01 * j10
    mx = mx - (j11 * rx - j01 * ry) / jdet
    my = my - (j00 * ry - j10 * rx) / jdet
  dx, dy = deform(deformation, t, mx, my)
  residual = max(np.abs(dx - lx).max(), np.abs(dy - ly).max())
  if residual >= _TOLERANCE:
    raise RuntimeError(f'undeform: not converged (residual {residual:.3g})')
  return mx, my


def local_bound(sprite, width_local):
  """A radius in the deformed local frame outside which the sprite's alpha
  is 0 (its shape and feather, mapped through D_t); width_local is the
  alpha ramp width in material units (`photo_scenes`)."""
  stretch = max(sprite['stretch'], 1. / sprite['stretch'])
  radius = (1. + np.abs(sprite['harmonics']).sum() + 0.5 * width_local
            + 1e-3) * stretch
  if sprite['deform'] is None:
    return radius
  s = sprite['deform']['strength']
  return radius * (1. + s / np.sqrt(2.)) + s + 1e-3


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
