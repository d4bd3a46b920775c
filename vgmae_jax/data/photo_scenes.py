"""Real-photo videos with exact ground-truth point tracks (numpy).

A video is a virtual camera moving over a real photograph (smooth pan, zoom and
rotation), with 1-3 sprites cut from other photographs of the same split
moving over it with their own affine motion, painted back to front (sprite j
occludes the background and sprites i < j). Sprites enter and leave the frame.
Optional photometric changes (a smooth global brightness change, a blur and
pixel noise) leave the tracks unchanged.

Photos are the real photographs that ship inside scikit-image
(`skimage.data`) and scikit-learn (`load_sample_images`); nothing is
downloaded. They are divided into three disjoint splits (`PHOTO_SPLITS`):
no photo is in two splits, so validation and test videos show photos never
seen in training. Grey-scale photos are given a random colour tint per video.

Coordinates (as `data.synthetic`): scene geometry lives in width units,
X = u / W, Y = v / W, where (u, v) are raster coordinates (pixel (i, j) has its
centre at (u, v) = (j + 0.5, i + 0.5)). The scene does not depend on the
resolution: the same seed at 64x64 and at 256x256 gives the same video, sampled
more or less finely (photos are sampled through a mip pyramid, trilinear, so a
low resolution is antialiased). Output tracks follow TAP-Vid: x = u / W,
y = v / H, in [0, 1] for in-frame points.

Exact tracks: every pixel of a frame is an inverse warp of a material point,
a photo coordinate (background) or a sprite-local coordinate (sprite j), so a
query point's material coordinate is found by the inverse warp at its query
frame and moved to every other frame by the forward warps. A point is occluded
where it leaves the frame or a nearer sprite covers it (sprite alpha >= 0.5,
which is exactly the sprite's shape boundary).

Public entry points: `PHOTO_SPLITS`, `load_photo`, `split_seed`,
`generate_video`, `generate_split`.
"""
from __future__ import annotations

import functools
from typing import Any, Iterator, Sequence

import numpy as np

from vgmae_jax.data import photo_warps
from vgmae_jax.data import synthetic

# Disjoint photo splits. Names are `skimage.data` functions, except
# 'motorcycle' (the left image of skimage.data.stereo_motorcycle) and
# 'china' / 'flower' (scikit-learn's sample images). skimage's 'cat' is the
# same photo as 'chelsea' and is not used.
PHOTO_SPLITS: dict[str, tuple[str, ...]] = {
    'train': ('astronaut', 'coffee', 'hubble_deep_field',
              'immunohistochemistry', 'rocket', 'motorcycle', 'camera',
              'brick', 'grass', 'coins', 'moon', 'page', 'clock'),
    'validation': ('chelsea', 'china', 'text'),
    'test': ('flower', 'retina', 'gravel'),
}
SPLITS = ('train', 'validation', 'test')
_SPLIT_ALIASES = {'eval': 'validation'}
# Seeds of the splits are disjoint (as data.synthetic's): video i of a split
# has seed SPLIT_SEED_OFFSET[split] + i.
SPLIT_SEED_OFFSET = {'train': 0, 'validation': 1_000_000_000,
                     'test': 2_000_000_000}
_PYRAMID_LEVELS = 7
# Generator arguments that configs set as `photo_<name>` fields (data.photo_sets).
GENERATOR_FIELDS = ('resolution', 'num_frames', 'num_points', 'max_pan',
                    'max_zoom', 'max_rotation', 'max_sprite_speed',
                    'brightness', 'blur', 'noise')
_MISSING = ("the real-photo videos need scikit-image and scikit-learn: "
            "pip install 'vgmae_jax[photos]'")


def canonical_split(split: str) -> str:
  """'train' | 'validation' | 'test' ('eval' is an alias of 'validation')."""
  name = _SPLIT_ALIASES.get(split, split)
  if name not in SPLITS:
    raise ValueError(f"split: expected one of {SPLITS} (or 'eval'), got "
                     f'{split!r}')
  return name


def split_seed(split: str, index: int) -> int:
  """Generation seed of video `index` of `split`."""
  if int(index) < 0 or int(index) >= 1_000_000_000:
    raise ValueError(f'index: expected 0 <= index < 1e9, got {index}')
  return SPLIT_SEED_OFFSET[canonical_split(split)] + int(index)


@functools.lru_cache(maxsize=32)
def load_photo(name: str) -> np.ndarray:
  """Photo `name` as float32 [H, W, 3] in [0, 1] (grey replicated to RGB).

  Raises:
    ImportError: scikit-image / scikit-learn missing (one line naming the
      extra to install).
    ValueError: unknown name.
  """
  known = sorted(n for names in PHOTO_SPLITS.values() for n in names)
  if name not in known:
    raise ValueError(f'photo name: expected one of {known}, got {name!r}')
  try:
    if name in ('china', 'flower'):
      from sklearn import datasets  # pylint: disable=g-import-not-at-top
      bunch = datasets.load_sample_images()
      index = [f.endswith(f'{name}.jpg') for f in bunch.filenames].index(True)
      image = bunch.images[index]
    else:
      from skimage import data  # pylint: disable=g-import-not-at-top
      image = (data.stereo_motorcycle()[0] if name == 'motorcycle'
               else getattr(data, name)())
  except ImportError as e:
    raise ImportError(_MISSING) from e
  image = np.asarray(image, np.float32) / 255.
  if image.ndim == 2:
    image = np.repeat(image[..., None], 3, -1)
  image = image[..., :3]
  image.setflags(write=False)
  return image


def is_grey(photo: np.ndarray) -> bool:
  return bool(np.all(photo[..., 0] == photo[..., 1]) and
              np.all(photo[..., 1] == photo[..., 2]))


@functools.lru_cache(maxsize=64)
def _pyramid(name: str, tint: tuple[float, float, float] | None
             ) -> tuple[np.ndarray, ...]:
  """Mip pyramid of a (tinted) photo: level k is 2^k x coarser (box filter)."""
  level = load_photo(name)
  if tint is not None:
    level = level * np.asarray(tint, np.float32)
  levels = [level]
  for _ in range(_PYRAMID_LEVELS - 1):
    h, w = level.shape[0] // 2 * 2, level.shape[1] // 2 * 2
    if h < 2 or w < 2:
      break
    level = level[:h, :w].reshape(h // 2, 2, w // 2, 2, 3).mean((1, 3))
    levels.append(level)
  return tuple(levels)


def _bilinear(image: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
  """Samples image [h, w, 3] at raster coords (px, py) (clamped to edges)."""
  h, w = image.shape[:2]
  x = np.clip(np.asarray(px, np.float32) - 0.5, 0., w - 1.)
  y = np.clip(np.asarray(py, np.float32) - 0.5, 0., h - 1.)
  x0 = np.minimum(np.floor(x).astype(np.int32), w - 2 if w > 1 else 0)
  y0 = np.minimum(np.floor(y).astype(np.int32), h - 2 if h > 1 else 0)
  fx = (x - x0)[..., None]
  fy = (y - y0)[..., None]
  x1 = np.minimum(x0 + 1, w - 1)
  y1 = np.minimum(y0 + 1, h - 1)
  top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
  bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
  return top * (1 - fy) + bottom * fy


def _sample_photo(pyramid: Sequence[np.ndarray], px: np.ndarray,
                  py: np.ndarray, footprint: float) -> np.ndarray:
  """Trilinear mip sample at level-0 raster coords; footprint = photo pixels
  per output pixel (one scalar for the whole warp)."""
  lod = float(np.clip(np.log2(max(footprint, 1e-6)), 0.,
                      len(pyramid) - 1.))
  lo = int(np.floor(lod))
  hi = min(lo + 1, len(pyramid) - 1)
  frac = lod - lo

  def at(k):
    return _bilinear(pyramid[k], px / 2.**k, py / 2.**k)

  out = at(lo)
  if frac > 1e-6 and hi != lo:
    out = out * (1. - frac) + at(hi) * frac
  return out


# ------------------------------------------------------------------ scene
def _sample_camera(rng, num_frames, aspect, photo_shape, max_pan, max_zoom,
                   max_rotation):
  """Camera path keeping the whole view inside the photo in every frame."""
  hp, wp = photo_shape
  t = np.arange(num_frames, dtype=np.float64)
  corners = np.array([[-0.5, -0.5 * aspect], [0.5, -0.5 * aspect],
                      [-0.5, 0.5 * aspect], [0.5, 0.5 * aspect]])
  for attempt in range(64):
    damp = 0.9**attempt
    view = rng.uniform(0.3, 0.6) * min(wp, hp / aspect)
    speed = rng.uniform(0., max_pan) * damp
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
  raise RuntimeError('no camera path fits the photo')  # pragma: no cover


def _sample_sprite(rng, num_frames, aspect, photo_shape, max_speed,
                   max_rotation, max_zoom, edge):
  hp, wp = photo_shape
  t = np.arange(num_frames, dtype=np.float64)
  radius = rng.uniform(0.08, 0.22)
  mid = np.array([rng.uniform(0.15, 0.85), rng.uniform(0.15, 0.85) * aspect])
  speed = rng.uniform(0., max_speed)
  direction = rng.uniform(0., 2 * np.pi)
  vel = speed * np.array([np.cos(direction), np.sin(direction)])
  acc = rng.normal(0., 0.1 * max_speed / max(num_frames, 1), 2)
  tc = t - (num_frames - 1) / 2.
  pos = mid[None] + vel[None] * tc[:, None] + 0.5 * acc[None] * tc[:, None]**2
  crop_r = rng.uniform(0.12, 0.3) * min(hp, wp)
  margin = 1.6 * crop_r
  crop_c = np.array([rng.uniform(min(margin, wp / 2), max(wp - margin, wp / 2)),
                     rng.uniform(min(margin, hp / 2), max(hp - margin, hp / 2))])
  if edge == 'mixed':
    edge = 'soft' if rng.random() < 0.5 else 'hard'
  return {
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


def _sample_tint(rng, name):
  if not is_grey(load_photo(name)):
    return None
  colour = rng.uniform(0.3, 1.0, 3)
  strength = rng.uniform(0., 0.6)
  tint = (1. - strength) + strength * colour / colour.max()
  return tuple(float(c) for c in tint)


def _sample_scene(rng, split, num_frames, aspect, *, num_sprites, max_pan,
                  max_zoom, max_rotation, max_sprite_speed, edge):
  photos = PHOTO_SPLITS[split]
  background = photos[rng.integers(len(photos))]
  others = [p for p in photos if p != background] or [background]
  scene = {'background': background,
           'background_tint': _sample_tint(rng, background),
           'camera': _sample_camera(rng, num_frames, aspect,
                                    load_photo(background).shape[:2],
                                    max_pan, max_zoom, max_rotation),
           'sprites': []}
  for _ in range(int(rng.integers(num_sprites[0], num_sprites[1] + 1))):
    name = others[rng.integers(len(others))]
    sprite = _sample_sprite(rng, num_frames, aspect,
                            load_photo(name).shape[:2], max_sprite_speed,
                            3 * max_rotation, max_zoom, edge)
    sprite['photo'] = name
    sprite['tint'] = _sample_tint(rng, name)
    scene['sprites'].append(sprite)
  return scene


def _alpha(sprite, lx, ly, pixel_local):
  """Coverage in [0, 1]; exactly 0.5 on the shape boundary."""
  width = max(sprite['softness'], pixel_local)
  return np.clip(0.5 + photo_warps.shape_margin(sprite, lx, ly) / width, 0., 1.)


def _sprite_colour(sprite, lx, ly, footprint):
  rot = photo_warps.rot(np.asarray(sprite['crop_angle']))
  r = sprite['crop_radius']
  px = sprite['crop_centre'][0] + r * (rot[0, 0] * lx + rot[0, 1] * ly)
  py = sprite['crop_centre'][1] + r * (rot[1, 0] * lx + rot[1, 1] * ly)
  return _sample_photo(_pyramid(sprite['photo'], sprite['tint']), px, py,
                       footprint)


def _render(scene, height, width, num_frames):
  """float32 [T, H, W, 3] in [0, 1] and the visible layer int8 [T, H, W]."""
  aspect = height / width
  x = (np.arange(width) + 0.5) / width
  y = (np.arange(height) + 0.5) / width
  xx, yy = np.meshgrid(x, y)
  cam = scene['camera']
  bg_pyr = _pyramid(scene['background'], scene['background_tint'])
  frames = np.empty((num_frames, height, width, 3), np.float32)
  layer = np.full((num_frames, height, width), -1, np.int8)
  for t in range(num_frames):
    px, py = photo_warps.camera_to_photo(cam, t, xx, yy, aspect)
    footprint = cam['zoom'][t] * cam['view'] / width
    img = _sample_photo(bg_pyr, px, py, footprint)
    for j, sprite in enumerate(scene['sprites']):
      lx, ly = photo_warps.to_local(sprite, t, xx, yy)
      pixel_local = 1. / (width * sprite['scale'][t])
      alpha = _alpha(sprite, lx, ly, pixel_local)
      inside = alpha > 0.
      if not inside.any():
        continue
      colour = _sprite_colour(
          sprite, lx[inside], ly[inside],
          sprite['crop_radius'] * pixel_local)
      a = alpha[inside][:, None]
      img[inside] = img[inside] * (1. - a) + colour * a
      layer[t][alpha >= 0.5] = j
    frames[t] = img
  return frames, layer


def _photometric(rng, frames, width, brightness, blur, noise):
  """Smooth global gain, Gaussian blur (width units) and pixel noise."""
  t = frames.shape[0]
  if brightness > 0:
    amp = rng.uniform(0., brightness)
    phase = rng.uniform(0., 2 * np.pi)
    gain = np.exp(amp * np.sin(2 * np.pi * np.arange(t) / max(t, 1) * 0.5
                               + phase)).astype(np.float32)
    frames = frames * gain[:, None, None, None]
  if blur > 0:
    sigma = rng.uniform(0., blur) * width
    if sigma > 0.3:
      radius = int(np.ceil(3 * sigma))
      k = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma)**2)
      k = (k / k.sum()).astype(np.float32)
      for axis in (1, 2):
        pad = [(0, 0)] * 4
        pad[axis] = (radius, radius)
        padded = np.pad(frames, pad, mode='edge')
        frames = sum(k[i] * np.take(padded, np.arange(i, i + frames.shape[
            axis]), axis=axis) for i in range(k.size))
  if noise > 0:
    frames = frames + rng.normal(0., rng.uniform(0., noise),
                                 frames.shape).astype(np.float32)
  return np.clip(frames, 0., 1.)


# ----------------------------------------------------------------- tracks
def _sample_points(rng, scene, layer, num_points, foreground_fraction, width):
  """Query pixels (frame, row, col) and their owners, ~foreground_fraction
  on sprites (interior pixels only: alpha = 1 there)."""
  t, h, w = layer.shape
  tq = rng.integers(0, t, num_points)
  rows = rng.integers(0, h, num_points)
  cols = rng.integers(0, w, num_points)
  want_fg = rng.random(num_points) < foreground_fraction
  for i in range(num_points):
    if not want_fg[i]:
      continue
    for _ in range(8):  # retry a few pixels to land on a sprite
      if layer[tq[i], rows[i], cols[i]] >= 0:
        break
      tq[i] = rng.integers(0, t)
      rows[i], cols[i] = rng.integers(0, h), rng.integers(0, w)
  x = (cols + 0.5) / width
  y = (rows + 0.5) / width
  owner = layer[tq, rows, cols].astype(np.int64)
  return tq, x, y, owner


def generate_video(seed: int, *, split: str = 'train', num_frames: int = 24,
                   resolution: int | Sequence[int] = 64,
                   num_points: int = 256,
                   num_sprites: Sequence[int] = (1, 3),
                   max_pan: float = 0.03, max_zoom: float = 0.01,
                   max_rotation: float = 0.01,
                   max_sprite_speed: float = 0.04,
                   edge: str = 'mixed', brightness: float = 0.,
                   blur: float = 0., noise: float = 0.,
                   foreground_fraction: float = 0.5,
                   return_aux: bool = False) -> dict[str, Any]:
  """One real-photo video with ground-truth tracks (TAP-Vid layout).

  Deterministic in (seed, split, all keyword arguments); the scene does not
  depend on `resolution` or `num_points` (only its sampling does).

  Args:
    seed: non-negative int (see `split_seed`).
    split: 'train' | 'validation' | 'test' ('eval' = 'validation'): the
      photo pool (`PHOTO_SPLITS`).
    num_frames: T >= 1.
    resolution: H = W (int) or (H, W).
    num_points: N >= 0 tracks, each visible at its query frame (a random
      frame, at a pixel centre).
    num_sprites: inclusive (min, max) number of sprites.
    max_pan: maximum camera speed, view widths per frame (0.03 = 7.7 px per
      frame at 256x256).
    max_zoom: maximum |d log zoom / d frame| (camera and sprites).
    max_rotation: maximum camera angular speed, rad per frame (sprites: 3x).
    max_sprite_speed: maximum sprite speed, width units per frame (0.04 =
      10 px per frame at 256x256).
    edge: sprite edges 'hard' (antialiased), 'soft' (feathered) or 'mixed'.
    brightness: maximum amplitude of a smooth global log-gain change.
    blur: maximum Gaussian blur sigma, width units (0 = none).
    noise: maximum pixel noise std (0 = none).
    foreground_fraction: target fraction of tracks starting on sprites.
    return_aux: also return 'aux' ({'layer': int8 [T, H, W] visible layer
      (-1 background), 'owner': int [N], 'query_frame': int [N],
      'material': float [N, 2], 'scene': the scene parameters}).

  Returns:
    {'video': uint8 [T, H, W, 3], 'points': float32 [N, T, 2] (x, y) =
     (u / W, v / H), 'occluded': bool [N, T]} (+ 'aux').

  Raises:
    ValueError: on out-of-range arguments.
    ImportError: scikit-image / scikit-learn missing.
  """
  split = canonical_split(split)
  height, width = synthetic.check_video_args(
      seed, resolution, num_frames, num_points, num_sprites=num_sprites)
  if edge not in ('hard', 'soft', 'mixed'):
    raise ValueError(f"edge: expected 'hard', 'soft' or 'mixed', got {edge!r}")
  for name, value in (('max_pan', max_pan), ('max_zoom', max_zoom),
                      ('max_rotation', max_rotation),
                      ('max_sprite_speed', max_sprite_speed),
                      ('brightness', brightness), ('blur', blur),
                      ('noise', noise)):
    if not value >= 0:
      raise ValueError(f'{name}: expected >= 0, got {value!r}')
  aspect = height / width
  rng = np.random.default_rng([int(seed), 7])
  scene = _sample_scene(rng, split, num_frames, aspect,
                        num_sprites=tuple(num_sprites), max_pan=max_pan,
                        max_zoom=max_zoom, max_rotation=max_rotation,
                        max_sprite_speed=max_sprite_speed, edge=edge)
  frames, layer = _render(scene, height, width, num_frames)
  photo_rng = np.random.default_rng([int(seed), 8])
  frames = _photometric(photo_rng, frames, width, brightness, blur, noise)
  video = np.clip(np.round(frames * 255.), 0, 255).astype(np.uint8)
  point_rng = np.random.default_rng([int(seed), 9])
  tq, x, y, owner = _sample_points(point_rng, scene, layer, num_points,
                                   foreground_fraction, width)
  material = photo_warps.material_coords(scene, owner, tq, x, y, aspect)
  xy, occluded = photo_warps.track_material_points(scene, owner, material, num_frames,
                                       aspect)
  points = np.stack([xy[..., 0], xy[..., 1] / aspect], -1)
  occluded[np.arange(num_points), tq] = False   # visible where sampled
  out = {'video': video, 'points': points.astype(np.float32),
         'occluded': occluded}
  if return_aux:
    out['aux'] = {'layer': layer, 'owner': owner, 'query_frame': tq,
                  'material': material, 'scene': scene}
  return out


def generate_split(split: str, num_videos: int, *, start: int = 0,
                   **generate_kwargs) -> Iterator[dict[str, Any]]:
  """Videos start, ..., start + num_videos - 1 of `split`."""
  for i in range(start, start + num_videos):
    yield generate_video(split_seed(split, i), split=split, **generate_kwargs)
