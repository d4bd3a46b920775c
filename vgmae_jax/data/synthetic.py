"""Procedural synthetic videos with exact ground-truth point tracks (numpy).

A scene is a textured background plus 2-6 textured shapes (discs, ellipses,
rectangles, convex polygons) at distinct depths. Every shape has its own smooth
motion: position quadratic in time (velocity + acceleration), rotation angle
quadratic in time, and a slow exponential scale change. Shapes are painted back
to front (painter's order), so nearer shapes occlude farther ones. With
`camera_pan=True` the whole scene (background and shapes) shifts by a smooth
camera translation on top of the shapes' own motion.

Textures ('stripes', 'checkers', 'noise', 'gradient', in
`synthetic_textures`) are functions of object-local coordinates only, so a
material point keeps its colour in every frame. Ground-truth tracks are
obtained by moving sampled material points with the same rigid-plus-scale
transforms the renderer inverts, and are occluded when a nearer shape covers
them or they leave the frame.

Coordinates: scene geometry lives in "width units": X = u / W, Y = v / W where
(u, v) are raster coordinates (pixel (i, j) has its centre at
(u, v) = (j + 0.5, i + 0.5), as everywhere in vgmae_jax). The scene therefore
does not depend on the resolution: the same seed at 64x64 and at 256x256 gives
the same video, sampled more or less finely. Output tracks follow TAP-Vid:
x_norm = u / W, y_norm = v / H, both in [0, 1] for in-frame points.

Public entry point: `generate_video`. The tfds builder, `load_synthetic` and
`synthetic_tracks_iterator` live in `synthetic_builder` (which imports
TensorFlow; this module does not).
"""
from __future__ import annotations

from typing import Any, Iterator, Sequence

import numpy as np

from vgmae_jax.data import synthetic_textures as tex_lib

SHAPES = ('disc', 'ellipse', 'rectangle', 'polygon')
TEXTURES = tex_lib.TEXTURES
BACKGROUNDS = ('noise', 'gradient', 'checkers', 'stripes')
# Textures whose colour varies smoothly with position (used by tests that
# compare colours at sub-pixel track positions with a tolerance).
SMOOTH_TEXTURES = ('noise', 'gradient')

# Seeds of the two splits are disjoint: train video i has seed
# TRAIN_SEED_OFFSET + i, eval video i has seed EVAL_SEED_OFFSET + i.
TRAIN_SEED_OFFSET = 0
EVAL_SEED_OFFSET = 1_000_000_000


def split_seed(split: str, index: int) -> int:
  """Returns the generation seed of video `index` of split 'train' or 'eval'."""
  if split == 'train':
    return TRAIN_SEED_OFFSET + int(index)
  if split == 'eval':
    return EVAL_SEED_OFFSET + int(index)
  raise ValueError(f"split must be 'train' or 'eval', got {split!r}")


def generate_split(split: str, num_videos: int, *, start: int = 0,
                   **generate_kwargs) -> Iterator[dict[str, np.ndarray]]:
  """Yields `generate_video(split_seed(split, i), **generate_kwargs)` for
  i = start .. start + num_videos - 1 (videos of the 'train' / 'eval' split,
  generated on the fly; the tfds builder stores the same videos)."""
  for i in range(start, start + num_videos):
    yield generate_video(split_seed(split, i), **generate_kwargs)


# -------------------------------------------------------------------- shapes
def _inside(obj: dict[str, Any], lx: np.ndarray, ly: np.ndarray) -> np.ndarray:
  """Boolean coverage of shape `obj` at local coordinates (lx, ly)."""
  shape, b = obj['shape'], obj['aspect']
  if shape == 'disc':
    return lx * lx + ly * ly <= 1.0
  if shape == 'ellipse':
    return lx * lx + (ly / b) ** 2 <= 1.0
  if shape == 'rectangle':
    return (np.abs(lx) <= 1.0) & (np.abs(ly) <= b)
  if shape == 'polygon':
    v = obj['vertices']  # [K, 2], angular order => convex
    inside = np.ones(np.broadcast(lx, ly).shape, bool)
    for k in range(len(v)):
      (x0, y0), (x1, y1) = v[k], v[(k + 1) % len(v)]
      inside &= (x1 - x0) * (ly - y0) - (y1 - y0) * (lx - x0) >= 0
    return inside
  raise ValueError(f'shape must be one of {SHAPES}, got {shape!r}')


def _bounding_radius(obj: dict[str, Any]) -> float:
  if obj['shape'] == 'rectangle':
    return float(np.sqrt(1.0 + obj['aspect'] ** 2))
  return 1.0


def _to_local(obj, t, x, y):
  """Image coords (width units) at frame(s) `t` -> object-local (lx, ly)."""
  dx = x - obj['centre'][t, 0]
  dy = y - obj['centre'][t, 1]
  cos, sin, s = np.cos(obj['angle'][t]), np.sin(obj['angle'][t]), obj['size'][t]
  return (cos * dx + sin * dy) / s, (cos * dy - sin * dx) / s


def _from_local(obj, t, lx, ly):
  """Object-local (lx, ly) -> image coords (width units) at frame(s) `t`."""
  cos, sin, s = np.cos(obj['angle'][t]), np.sin(obj['angle'][t]), obj['size'][t]
  x = obj['centre'][t, 0] + s * (cos * lx - sin * ly)
  y = obj['centre'][t, 1] + s * (sin * lx + cos * ly)
  return x, y


# --------------------------------------------------------------------- scene
def _sample_scene(rng: np.random.Generator, num_frames: int, aspect: float, *,
                  camera_pan: bool, num_objects: Sequence[int],
                  max_speed: float, max_rotation: float, pan_speed: float,
                  shapes: Sequence[str], textures: Sequence[str],
                  backgrounds: Sequence[str],
                  texture_scale: float = 1.0) -> dict[str, Any]:
  """Samples all scene parameters; motions are tabulated per frame.

  Object centres are stored in image coordinates (camera pan already
  subtracted), so the renderer and the tracks never need the pan again except
  for the background, which is stored with `pan` [T, 2] (scene = image + pan).
  """
  t = np.arange(num_frames, dtype=np.float64)
  tm = t - (num_frames - 1) / 2
  pan = np.zeros((num_frames, 2))
  if camera_pan:
    direction = rng.uniform(0, 2 * np.pi)
    speed = pan_speed * rng.uniform(0.5, 1.0)
    vel = speed * np.array([np.cos(direction), np.sin(direction)])
    acc = rng.normal(0, 0.3 * pan_speed / num_frames, size=2)
    pan = t[:, None] * vel + 0.5 * t[:, None] ** 2 * acc
  bg_kind = backgrounds[rng.integers(len(backgrounds))]
  bg_scale = {'noise': 2.0, 'checkers': 3.0, 'stripes': 4.0,
              'gradient': 1.0}[bg_kind]
  background = tex_lib.sample_texture(rng, bg_kind, bg_scale * texture_scale,
                                      muted=True)
  if bg_kind == 'gradient':  # gradient over the whole frame
    background['colours'] = rng.uniform(0.15, 0.85, size=(2, 3)).astype(
        np.float32)
  objects = []
  n_obj = int(rng.integers(num_objects[0], num_objects[1] + 1))
  for _ in range(n_obj):
    shape = shapes[rng.integers(len(shapes))]
    obj = {'shape': shape, 'aspect': rng.uniform(0.45, 0.85)}
    if shape == 'rectangle':
      obj['aspect'] = rng.uniform(0.4, 1.0)
    if shape == 'polygon':
      k = int(rng.integers(3, 7))
      ang = (2 * np.pi * (np.arange(k) + rng.uniform(-0.3, 0.3, size=k)) / k)
      ang = np.sort(ang)
      obj['vertices'] = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    kind = textures[rng.integers(len(textures))]
    obj['texture'] = tex_lib.sample_texture(
        rng, kind, texture_scale * {'noise': 1.5, 'gradient': 1.0,
                                    'stripes': 2.5, 'checkers': 2.0}[kind])
    # Motion, parametrised around the middle frame.
    centre_mid = np.array([rng.uniform(0.12, 0.88),
                           rng.uniform(0.12, 0.88) * aspect])
    direction = rng.uniform(0, 2 * np.pi)
    speed = max_speed * rng.uniform(0.2, 1.0)
    vel = speed * np.array([np.cos(direction), np.sin(direction)])
    acc = rng.normal(0, 0.5 * max_speed / num_frames, size=2)
    centre = (centre_mid + tm[:, None] * vel + 0.5 * tm[:, None] ** 2 * acc)
    # The camera pan moves everything; centre_mid is where it is seen.
    centre = centre - (pan - pan[(num_frames - 1) // 2])
    omega = rng.uniform(-max_rotation, max_rotation)
    alpha = rng.normal(0, 0.3 * max_rotation / num_frames)
    obj['centre'] = centre
    obj['angle'] = rng.uniform(0, 2 * np.pi) + omega * tm + 0.5 * alpha * tm**2
    size = rng.uniform(0.07, 0.18)
    obj['size'] = size * np.exp(rng.uniform(-0.01, 0.01) * tm)
    objects.append(obj)
  return {'background': background, 'objects': objects, 'pan': pan,
          'num_frames': num_frames, 'aspect': aspect}


def _background_colour(scene, t, x, y):
  """Background colour at image coords (x, y) of frame(s) t: [..., 3]."""
  return _scene_background_colour(scene, x + scene['pan'][t, 0],
                                  y + scene['pan'][t, 1])


def _scene_background_colour(scene, sx, sy):
  """Background colour at scene coords (sx, sy) (width units): [..., 3]."""
  # Texture coordinates: 2 units per frame width, 0 at the frame centre.
  return tex_lib.texture_colour(scene['background'], 2 * sx - 1,
                                2 * sy - scene['aspect'])


def _render(scene: dict[str, Any], height: int,
            width: int) -> tuple[np.ndarray, np.ndarray]:
  """Paints the scene on the pixel-centre grid.

  Returns:
    rgb: float32 [T, H, W, 3] in [0, 1].
    layer: int8 [T, H, W], index of the visible object (-1 = background).
  """
  num_frames = scene['num_frames']
  xs = ((np.arange(width) + 0.5) / width).astype(np.float32)
  ys = ((np.arange(height) + 0.5) / width).astype(np.float32)
  rgb = np.empty((num_frames, height, width, 3), np.float32)
  if not np.any(scene['pan']):
    rgb[:] = _background_colour(scene, 0, xs[None, :], ys[:, None])
  else:
    for t in range(num_frames):
      rgb[t] = _background_colour(scene, t, xs[None, :], ys[:, None])
  layer = np.full((num_frames, height, width), -1, np.int8)
  for k, obj in enumerate(scene['objects']):
    rad = _bounding_radius(obj) * obj['size']
    for t in range(num_frames):
      cx, cy, r = obj['centre'][t, 0], obj['centre'][t, 1], rad[t]
      j0 = max(int(np.floor((cx - r) * width - 0.5)), 0)
      j1 = min(int(np.ceil((cx + r) * width - 0.5)) + 1, width)
      i0 = max(int(np.floor((cy - r) * width - 0.5)), 0)
      i1 = min(int(np.ceil((cy + r) * width - 0.5)) + 1, height)
      if j0 >= j1 or i0 >= i1:
        continue
      lx, ly = _to_local(obj, t, xs[None, j0:j1], ys[i0:i1, None])
      mask = _inside(obj, lx, ly)
      if not mask.any():
        continue
      colour = tex_lib.texture_colour(obj['texture'], lx, ly)
      view = rgb[t, i0:i1, j0:j1]
      view[mask] = colour[mask]
      layer[t, i0:i1, j0:j1][mask] = k
  return rgb, layer


def _render_at(scene: dict[str, Any], t: np.ndarray, x: np.ndarray,
               y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Paints the scene at arbitrary image points (width units) of frames `t`.

  The same painter's algorithm as `_render`, vectorised over points instead of
  pixels (tests use it to check tracks at sub-pixel positions).

  Returns:
    colour float32 [P, 3] and visible layer int [P] (-1 = background).
  """
  colour = _background_colour(scene, t, x, y).astype(np.float32)
  layer = np.full(np.shape(x), -1, np.int64)
  for k, obj in enumerate(scene['objects']):
    lx, ly = _to_local(obj, t, x, y)
    mask = _inside(obj, lx, ly)
    if mask.any():
      colour[mask] = tex_lib.texture_colour(obj['texture'], lx[mask], ly[mask])
      layer[mask] = k
  return colour, layer


def _colour_at(scene, owner, lx, ly):
  """Texture colour [N, 3] of material points (owner -1: background)."""
  out = np.empty(owner.shape + (3,), np.float32)
  bg = owner < 0
  if bg.any():  # background points carry scene coordinates.
    out[bg] = _scene_background_colour(scene, lx[bg], ly[bg])
  for k, obj in enumerate(scene['objects']):
    sel = owner == k
    if sel.any():
      out[sel] = tex_lib.texture_colour(obj['texture'], lx[sel], ly[sel])
  return out


def _sample_points(rng, scene, layer, num_points, foreground_fraction):
  """Samples material points at pixel centres of random query frames.

  Returns:
    owner: int [N] object index (-1 = background).
    local: float64 [N, 2], object-local coords (background: scene coords).
    query_frame: int [N].
  """
  num_frames, height, width = layer.shape
  n_cand = max(8 * num_points, 64)
  tq = rng.integers(num_frames, size=n_cand)
  ii = rng.integers(height, size=n_cand)
  jj = rng.integers(width, size=n_cand)
  lay = layer[tq, ii, jj].astype(np.int64)
  fg, bg = np.flatnonzero(lay >= 0), np.flatnonzero(lay < 0)
  n_fg = min(len(fg), int(round(foreground_fraction * num_points)))
  n_fg = max(n_fg, num_points - len(bg))
  chosen = np.concatenate([fg[:n_fg], bg[:num_points - n_fg]])
  chosen = np.sort(chosen)  # mix fg/bg in the candidates' random order
  tq, ii, jj, owner = tq[chosen], ii[chosen], jj[chosen], lay[chosen]
  x, y = (jj + 0.5) / width, (ii + 0.5) / width
  local = np.stack([x + scene['pan'][tq, 0], y + scene['pan'][tq, 1]], -1)
  for k, obj in enumerate(scene['objects']):
    sel = owner == k
    if sel.any():
      local[sel] = np.stack(_to_local(obj, tq[sel], x[sel], y[sel]), -1)
  return owner, local, tq


def _track_points(scene, owner, local, height, width):
  """Moves material points through all frames; returns (xy, occluded).

  Returns:
    xy: float64 [N, T, 2] image coordinates in width units.
    occluded: bool [N, T]: outside the frame or covered by a nearer object.
  """
  num_frames = scene['num_frames']
  t = np.arange(num_frames)
  # Background points: fixed in the scene, shifted by the camera pan.
  x = local[:, 0:1] - scene['pan'][None, :, 0]
  y = local[:, 1:2] - scene['pan'][None, :, 1]
  for k, obj in enumerate(scene['objects']):
    sel = owner == k
    if sel.any():
      x[sel], y[sel] = _from_local(obj, t[None, :], local[sel, 0:1],
                                   local[sel, 1:2])
  occluded = ~((x >= 0) & (x < 1) & (y >= 0) & (y < height / width))
  for k, obj in enumerate(scene['objects']):
    front = owner < k  # objects are painted in index order
    if front.any():
      lx, ly = _to_local(obj, t[None, :], x[front], y[front])
      occluded[front] |= _inside(obj, lx, ly)
  return np.stack([x, y], -1), occluded


def check_video_args(seed: int, resolution: int | Sequence[int],
                     num_frames: int, num_points: int,
                     **count_ranges: Sequence[int]) -> tuple[int, int]:
  """Checks the arguments every video generator shares; returns (H, W).

  Used by `generate_video` here and in `photo_scenes`.

  Args:
    seed: a non-negative int.
    resolution: H = W (int) or (H, W), positive.
    num_frames: T >= 1.
    num_points: N >= 0.
    **count_ranges: inclusive (min, max) ranges by name (num_objects=(2, 6)),
      with 0 <= min <= max.

  Raises:
    ValueError: naming the first argument out of range.
  """
  if isinstance(resolution, (int, np.integer)):
    height = width = int(resolution)
  else:
    height, width = (int(r) for r in resolution)
  if height < 1 or width < 1:
    raise ValueError(f'resolution: expected positive sizes, got {resolution!r}')
  if num_frames < 1 or num_points < 0:
    raise ValueError('num_frames must be >= 1 and num_points >= 0, got '
                     f'{num_frames} and {num_points}')
  for name, count in count_ranges.items():
    if not 0 <= count[0] <= count[1]:
      raise ValueError(f'{name}: expected (min, max), got {count!r}')
  if int(seed) < 0:
    raise ValueError(f'seed: expected a non-negative int, got {seed}')
  return height, width


def generate_video(seed: int, *, num_frames: int = 24,
                   resolution: int | Sequence[int] = 64,
                   num_points: int = 256, camera_pan: bool = False,
                   num_objects: Sequence[int] = (2, 6),
                   max_speed: float = 0.025, max_rotation: float = 0.06,
                   pan_speed: float = 0.015, foreground_fraction: float = 0.5,
                   shapes: Sequence[str] = SHAPES,
                   textures: Sequence[str] = TEXTURES,
                   backgrounds: Sequence[str] = BACKGROUNDS,
                   texture_scale: float = 1.0,
                   return_aux: bool = False) -> dict[str, np.ndarray]:
  """Generates one synthetic video with ground-truth tracks (TAP-Vid layout).

  Deterministic in (seed, all keyword arguments); the scene does not depend on
  `resolution` or `num_points` (only its sampling does).

  Args:
    seed: non-negative int; see `split_seed` for the train/eval seeds.
    num_frames: T >= 1.
    resolution: H = W (int) or (H, W).
    num_points: N, number of tracks; about `foreground_fraction` of them start
      on shapes, the rest on the background. Each is visible in the frame where
      it was sampled (a random frame, at a pixel centre).
    camera_pan: shift the whole scene by a smooth camera translation.
    num_objects: inclusive (min, max) number of shapes.
    max_speed: maximum shape speed, width units per frame (0.025 = 1.6 px per
      frame at 64x64).
    max_rotation: maximum angular speed, radians per frame.
    pan_speed: maximum camera pan speed, width units per frame.
    foreground_fraction: target fraction of tracks on shapes.
    shapes, textures, backgrounds: subsets of SHAPES, TEXTURES, BACKGROUNDS.
    texture_scale: > 0, multiplies every texture's spatial frequency (0.35
      gives ~3x coarser stripes, checkers and noise; 1 = the default scenes).
      The scene's random draws do not depend on it.
    return_aux: also return 'aux' (layer map and per-track data, for tests).

  Returns:
    {'video': uint8 [T, H, W, 3], 'points': float32 [N, T, 2] (x, y) with
     x = u / W, y = v / H (pixel centres at (j + 0.5) / W), in [0, 1] when in
     frame, 'occluded': bool [N, T]} and, with `return_aux`, 'aux': {'layer':
     int8 [T, H, W] visible object (-1 background), 'owner': int [N],
     'local': float [N, 2] material coords, 'query_frame': int [N],
     'colour': float32 [N, 3] texture colour of each track, 'texture': list
     of the texture kind per track, 'scene': the sampled scene parameters}.

  Raises:
    ValueError: on out-of-range arguments.
  """
  height, width = check_video_args(seed, resolution, num_frames, num_points,
                                   num_objects=num_objects)
  for name, chosen, allowed in (('shapes', shapes, SHAPES),
                                ('textures', textures, TEXTURES),
                                ('backgrounds', backgrounds, BACKGROUNDS)):
    if not chosen or not set(chosen) <= set(allowed):
      raise ValueError(f'{name} must be a non-empty subset of {allowed}, got '
                       f'{chosen!r}')
  if not texture_scale > 0:
    raise ValueError(f'texture_scale must be > 0, got {texture_scale!r}')
  rng = np.random.default_rng(int(seed))
  scene = _sample_scene(
      rng, num_frames, height / width, camera_pan=camera_pan,
      num_objects=num_objects, max_speed=max_speed, max_rotation=max_rotation,
      pan_speed=pan_speed, shapes=tuple(shapes), textures=tuple(textures),
      backgrounds=tuple(backgrounds), texture_scale=float(texture_scale))
  rgb, layer = _render(scene, height, width)
  video = np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)
  # The point sampler has its own stream so that num_points never changes the
  # scene.
  point_rng = np.random.default_rng([int(seed), 1])
  owner, local, tq = _sample_points(point_rng, scene, layer, num_points,
                                    foreground_fraction)
  xy, occluded = _track_points(scene, owner, local, height, width)
  points = np.stack([xy[..., 0], xy[..., 1] * (width / height)], -1)
  out = {'video': video, 'points': points.astype(np.float32),
         'occluded': occluded}
  if return_aux:
    textures_of = [scene['background']['kind'] if o < 0 else
                   scene['objects'][o]['texture']['kind'] for o in owner]
    out['aux'] = {'layer': layer, 'owner': owner, 'local': local,
                  'query_frame': tq, 'texture': textures_of,
                  'colour': _colour_at(scene, owner, local[:, 0],
                                       local[:, 1]),
                  'scene': scene}
  return out
