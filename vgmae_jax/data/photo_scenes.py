"""Real-photo videos with exact ground-truth point tracks (numpy).

A video is a virtual camera moving over a real photograph (smooth pan, zoom
and rotation; the view's size, a fraction of the photo, is the photo's
per-video scale and its position the crop; `photo_motion`), with sprites
cut from other photographs of the same split moving over it with their own
similarity motion and optionally a smooth deformation (`photo_warps`),
painted back to front (sprite j occludes the background and sprites
i < j). Sprites enter and leave the frame (optionally most of them,
`enter_leave`). Photometric changes (a smooth change of contrast, gain and
colour balance with a moving light or shadow, `photo_lighting`; a global
brightness change, a blur and pixel noise) leave the tracks unchanged.
The generator's defaults are the original videos (family 'rigid'); the
named families are `photo_sets.FAMILIES`.

Photos are the real photographs that ship inside scikit-image
(`skimage.data`), scikit-learn (`load_sample_images`) and matplotlib
(its sample data); nothing is downloaded, each is read once and cached.
They are divided into three disjoint splits, in two pools (`pool_photos`):
'original' (`PHOTO_SPLITS`) and 'all' (+ `EXTRA_PHOTOS` and the sprite-only
`SPRITE_ONLY`, all in train): no photo is in two splits, so validation and
test videos show photos never seen in training, and they are the same in
both pools. Pool 'original' has a fourth split, 'extra' (`EXTRA_SPLIT`),
the photos only pool 'all' trains on. Grey photos get a random tint.

Coordinates (as `data.synthetic`): scene geometry lives in width units,
X = u / W, Y = v / W, where (u, v) are raster coordinates (pixel (i, j) has
its centre at (u, v) = (j + 0.5, i + 0.5)). At a given aspect H / W the
scene does not depend on the resolution: the same seed at 64x64 and at
256x256 gives the same video, sampled more or less finely (photos are
sampled through a mip pyramid, trilinear, so a low resolution is
antialiased). Output tracks follow TAP-Vid: x = u / W, y = v / H (= Y / the
aspect), in [0, 1] for in-frame points.

Exact tracks: every pixel of a frame is an inverse warp of a material point,
a photo coordinate (background) or a sprite-material coordinate (sprite j),
so a query point's material coordinate is found by the inverse warp at its
query frame (through the deformation's exact inverse) and moved to every
other frame by the forward warps. A point is occluded where it leaves the
frame or a nearer sprite covers it (sprite alpha >= 0.5, which is exactly
the sprite's shape boundary in material coordinates).

Random streams: the scene, the deformations, the lighting, the other
photometric changes and the query points have their own generators seeded
by (seed, k), so switching lighting, blur, noise or the deformation on
leaves the other draws as they are.
"""
from __future__ import annotations

import functools
from typing import Any, Iterator, Sequence

import numpy as np

from vgmae_jax.data import photo_lighting
from vgmae_jax.data import photo_motion
from vgmae_jax.data import photo_sampling
from vgmae_jax.data import photo_warps
from vgmae_jax.data import synthetic

# Disjoint photo splits: pool 'original'. Names are `skimage.data` functions,
# but 'motorcycle' (stereo_motorcycle's left image) and 'china' / 'flower'
# (scikit-learn's); 'cat' (= 'chelsea') is not used; 'clock' is the file
# clock_motion.png (a motion-blurred clock).
PHOTO_SPLITS: dict[str, tuple[str, ...]] = {
    'train': ('astronaut', 'coffee', 'hubble_deep_field',
              'immunohistochemistry', 'rocket', 'motorcycle', 'camera',
              'brick', 'grass', 'coins', 'moon', 'page', 'clock'),
    'validation': ('chelsea', 'china', 'text'),
    'test': ('flower', 'retina', 'gravel'),
}
# skimage.data.lfw_subset's 100 faces (25 x 25 grey; not its 100 patches).
LFW_FACES = tuple(f'lfw_face/{i}' for i in range(100))
# Pool 'all' adds every other photograph the packages ship, all to train:
# 'motorcycle_right' (the stereo pair's right image), 'cell' (skimage,
# phase-contrast microscopy), 'grace_hopper' (matplotlib's portrait); as
# sprites only (too small), 'microaneurysms' (skimage, 102 x 102) and the
# faces. Not photographs, left out: skimage's logo, horse, phantom, color,
# chessboards, the GIF; matplotlib's logo2, Minduka, s1045, elevation maps.
EXTRA_PHOTOS: dict[str, tuple[str, ...]] = {
    'train': ('motorcycle_right', 'cell', 'grace_hopper'),
    'validation': (), 'test': ()}
# Sprite-only sources per split (a tuple: one source, one name drawn).
SPRITE_ONLY: dict[str, tuple[Any, ...]] = {
    'train': ('microaneurysms', LFW_FACES), 'validation': (), 'test': ()}
POOLS = ('original', 'all')
SPLITS = ('train', 'validation', 'test')
# Held out for pool 'original' only: the new photos of pool 'all' (not the
# stereo partner of a training photo), a second split for model selection.
EXTRA_SPLIT = 'extra'
EXTRA_SPLIT_PHOTOS = ('cell', 'grace_hopper')
# Disjoint seeds (as data.synthetic's): video i's is SPLIT_SEED_OFFSET + i.
SPLIT_SEED_OFFSET = {'train': 0, 'validation': 1_000_000_000,
                     'test': 2_000_000_000, EXTRA_SPLIT: 3_000_000_000}
# Generator arguments that configs set as `photo_<name>` fields
# (data.photo_sets): the sizes, the first ranges, and those added with the
# families (configs saved before them lack these).
SIZE_FIELDS = ('resolution', 'num_frames', 'num_points')
FIRST_RANGE_FIELDS = ('max_pan', 'max_zoom', 'max_rotation',
                      'max_sprite_speed', 'brightness', 'blur', 'noise')
ADDED_FIELDS = ('min_pan', 'min_sprite_speed', 'num_sprites', 'enter_leave',
                'lighting', 'local_light', 'nonrigid', 'pool', 'min_view',
                'max_view')
GENERATOR_FIELDS = SIZE_FIELDS + FIRST_RANGE_FIELDS + ADDED_FIELDS

_MISSING = ("the real-photo videos need scikit-image and scikit-learn: "
            "pip install 'vgmae_jax[photos]'")


def check_split(split: str) -> str:
  """`split` if it is one of SPLITS or EXTRA_SPLIT ('extra').

  Raises:
    ValueError: any other name.
  """
  if split not in SPLITS + (EXTRA_SPLIT,):
    raise ValueError(f'split: expected one of {SPLITS + (EXTRA_SPLIT,)}, '
                     f'got {split!r}')
  return split


def split_seed(split: str, index: int) -> int:
  """Generation seed of video `index` of `split`."""
  if int(index) < 0 or int(index) >= 1_000_000_000:
    raise ValueError(f'index: expected 0 <= index < 1e9, got {index}')
  return SPLIT_SEED_OFFSET[check_split(split)] + int(index)


def pool_photos(split: str, pool: str = 'original'
                ) -> dict[str, tuple[str, ...]]:
  """The photos of `split` in `pool`: {'backgrounds', 'sprites'} names.

  Sprites are cut from the backgrounds (never the video's own background
  when there is another) and from the sprite-only sources.

  Raises ValueError on an unknown split or pool, or 'extra' in pool 'all'.
  """
  split = check_split(split)
  if pool not in POOLS:
    raise ValueError(f'pool: expected one of {POOLS}, got {pool!r}')
  if split == EXTRA_SPLIT:
    if pool != 'original':
      raise ValueError(f"split {EXTRA_SPLIT!r}: expected pool 'original' "
                       f'(pool {pool!r} trains on its photos), got {pool!r}')
    return {'backgrounds': EXTRA_SPLIT_PHOTOS, 'sprites': EXTRA_SPLIT_PHOTOS}
  backgrounds = PHOTO_SPLITS[split]
  extra = ()
  if pool == 'all':
    backgrounds = backgrounds + EXTRA_PHOTOS[split]
    extra = tuple(n for source in SPRITE_ONLY[split] for n in (
        source if isinstance(source, tuple) else (source,)))
  return {'backgrounds': backgrounds, 'sprites': backgrounds + extra}


def _known_photos() -> list[str]:
  return sorted({n for split in SPLITS for pool in POOLS
                 for n in pool_photos(split, pool)['sprites']})


@functools.lru_cache(maxsize=None)
def _lfw_subset() -> np.ndarray:
  from skimage import data  # pylint: disable=g-import-not-at-top
  return np.asarray(data.lfw_subset())


def _read_photo(name: str) -> np.ndarray:
  """The photo's array as shipped (uint8, or float in [0, 1] for faces)."""
  if name in ('china', 'flower'):
    from sklearn import datasets  # pylint: disable=g-import-not-at-top
    bunch = datasets.load_sample_images()
    index = [f.endswith(f'{name}.jpg') for f in bunch.filenames].index(True)
    return bunch.images[index]
  if name == 'grace_hopper':
    from matplotlib import cbook  # pylint: disable=g-import-not-at-top
    from matplotlib import image  # pylint: disable=g-import-not-at-top
    with cbook.get_sample_data('grace_hopper.jpg') as f:
      return image.imread(f, format='jpg')
  if name.startswith('lfw_face/'):
    return _lfw_subset()[int(name.split('/')[1])]
  from skimage import data  # pylint: disable=g-import-not-at-top
  if name in ('motorcycle', 'motorcycle_right'):
    return data.stereo_motorcycle()[0 if name == 'motorcycle' else 1]
  return getattr(data, name)()


@functools.lru_cache(maxsize=None)
def load_photo(name: str) -> np.ndarray:
  """Photo `name` as float32 [H, W, 3] in [0, 1] (grey replicated to RGB).

  Read once from the installed packages (no download) and cached.

  Raises:
    ImportError: scikit-image / scikit-learn missing (one line naming the
      extra to install).
    ValueError: unknown name.
  """
  known = _known_photos()
  if name not in known:
    raise ValueError(f'photo name: expected one of {known}, got {name!r}')
  try:
    image = _read_photo(name)
  except ImportError as e:
    raise ImportError(_MISSING) from e
  if np.issubdtype(np.asarray(image).dtype, np.floating):
    image = np.asarray(image, np.float32)
  else:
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
  """Mip pyramid of a (tinted) photo (`photo_sampling.build_pyramid`)."""
  level = load_photo(name)
  if tint is not None:
    level = level * np.asarray(tint, np.float32)
  return photo_sampling.build_pyramid(level)


# ------------------------------------------------------------------ scene
def _sample_tint(rng, name):
  if not is_grey(load_photo(name)):
    return None
  colour = rng.uniform(0.3, 1.0, 3)
  strength = rng.uniform(0., 0.6)
  tint = (1. - strength) + strength * colour / colour.max()
  return tuple(float(c) for c in tint)


def _sample_scene(rng, deform_rng, split, num_frames, aspect, *, pool,
                  num_sprites, min_pan, max_pan, max_zoom, max_rotation,
                  min_view, max_view, min_sprite_speed, max_sprite_speed,
                  edge, enter_leave, nonrigid):
  photos = pool_photos(split, pool)['backgrounds']
  background = photos[rng.integers(len(photos))]
  others = [p for p in photos if p != background] or [background]
  if pool == 'all':
    others += list(SPRITE_ONLY[split])
  scene = {'background': background,
           'background_tint': _sample_tint(rng, background),
           'camera': photo_motion.sample_camera(
               rng, num_frames, aspect, load_photo(background).shape[:2],
               min_pan=min_pan, max_pan=max_pan, max_zoom=max_zoom,
               max_rotation=max_rotation, min_view=min_view,
               max_view=max_view),
           'sprites': []}
  for _ in range(int(rng.integers(num_sprites[0], num_sprites[1] + 1))):
    name = others[rng.integers(len(others))]
    if isinstance(name, tuple):
      name = name[rng.integers(len(name))]
    sprite = photo_motion.sample_sprite(
        rng, num_frames, aspect, load_photo(name).shape[:2],
        min_speed=min_sprite_speed, max_speed=max_sprite_speed,
        max_rotation=3 * max_rotation, max_zoom=max_zoom, edge=edge,
        enter_leave=enter_leave)
    sprite['photo'] = name
    sprite['tint'] = _sample_tint(rng, name)
    sprite['deform'] = photo_warps.sample_deformation(deform_rng, num_frames,
                                                      nonrigid)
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
  return photo_sampling.sample_trilinear(
      _pyramid(sprite['photo'], sprite['tint']), px, py, footprint)


def _sprite_alpha(sprite, t, xx, yy, pixel_local):
  """(alpha [H, W], material x, material y) of a sprite at frame t; the
  material coords are those of the pixels with alpha > 0 (row-major)."""
  if sprite['deform'] is None:
    lx, ly = photo_warps.to_local(sprite, t, xx, yy)
    alpha = _alpha(sprite, lx, ly, pixel_local)
    inside = alpha > 0.
    return alpha, lx[inside], ly[inside]
  # Deformed: invert D_t only where the sprite can reach (local_bound).
  lx, ly = photo_warps.affine_to_local(sprite, t, xx, yy)
  near = np.hypot(lx, ly) < photo_warps.local_bound(
      sprite, max(sprite['softness'], pixel_local))
  mx, my = photo_warps.undeform(sprite['deform'], t, lx[near], ly[near])
  alpha = np.zeros(xx.shape, np.float32)
  alpha[near] = _alpha(sprite, mx, my, pixel_local)
  keep = alpha[near] > 0.
  return alpha, mx[keep], my[keep]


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
    img = photo_sampling.sample_trilinear(bg_pyr, px, py, footprint)
    for j, sprite in enumerate(scene['sprites']):
      pixel_local = 1. / (width * sprite['scale'][t])
      alpha, mx, my = _sprite_alpha(sprite, t, xx, yy, pixel_local)
      inside = alpha > 0.
      if not inside.any():
        continue
      colour = _sprite_colour(sprite, mx, my,
                              sprite['crop_radius'] * pixel_local)
      a = alpha[inside][:, None]
      img[inside] = img[inside] * (1. - a) + colour * a
      layer[t][alpha >= 0.5] = j
    frames[t] = img
  return frames, layer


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


def _check_ranges(**values):
  """One line naming the first argument out of its range."""
  limits = {'enter_leave': (0., 1.), 'lighting': (0., 1.),
            'local_light': (0., 0.9),
            'nonrigid': (0., photo_warps.MAX_NONRIGID),
            'min_view': (0.05, 0.8), 'max_view': (0.05, 0.8)}
  for name, value in values.items():
    lo, hi = limits.get(name, (0., np.inf))
    if not lo <= value <= hi:
      raise ValueError(f'{name}: expected {lo} <= {name} <= {hi}, got '
                       f'{value!r}')
  for lo, hi in (('min_pan', 'max_pan'),
                 ('min_sprite_speed', 'max_sprite_speed'),
                 ('min_view', 'max_view')):
    if values[lo] > values[hi]:
      raise ValueError(f'{lo}: expected <= {hi} = {values[hi]!r}, got '
                       f'{values[lo]!r}')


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
                   min_pan: float = 0., min_sprite_speed: float = 0.,
                   enter_leave: float = 0., lighting: float = 0.,
                   local_light: float = 0., nonrigid: float = 0.,
                   pool: str = 'original', min_view: float = 0.3,
                   max_view: float = 0.6,
                   return_aux: bool = False) -> dict[str, Any]:
  """One real-photo video with ground-truth tracks (TAP-Vid layout).

  Deterministic in (seed, split, all keyword arguments); the scene does not
  depend on `resolution` or `num_points` (only its sampling does). The
  defaults are the family 'rigid' (`photo_sets.FAMILIES` holds the others).

  Args:
    seed: non-negative int (see `split_seed`).
    split: 'train' | 'validation' | 'test' | 'extra' (pool 'original'
      only): the split's photos (`pool_photos`).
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
    min_pan: minimum camera speed, view widths per frame (<= max_pan).
    min_sprite_speed: minimum sprite speed, width units per frame.
    enter_leave: probability that a sprite's centre crosses a frame edge
      (entering or leaving) during the video, in [0, 1].
    lighting: amplitude of a smooth change of log gain (contrast 0.6x,
      colour balance 0.3x) over time, in [0, 1] (`photo_lighting`).
    local_light: maximum amplitude of a moving local light or shadow, in
      [0, 0.9].
    nonrigid: strength of each sprite's smooth deformation over time
      (sprite radii), in [0, photo_warps.MAX_NONRIGID].
    pool: photo pool 'original' (PHOTO_SPLITS) or 'all' (+ EXTRA_PHOTOS
      and SPRITE_ONLY; the same validation and test photos).
    min_view, max_view: the camera's view width is uniform in [min_view,
      max_view] x the photo's extent (its shorter side at aspect 1): the
      per-video scale of the photo; its position, the crop, is uniform
      among those that keep the whole path inside the photo.
    return_aux: also return 'aux' ({'layer': int8 [T, H, W] visible layer
      (-1 background), 'owner': int [N], 'query_frame': int [N],
      'material': float [N, 2], 'scene': the scene parameters,
      'lighting': `photo_lighting.sample_lighting`'s dict or None}).

  Returns:
    {'video': uint8 [T, H, W, 3], 'points': float32 [N, T, 2] (x, y) =
     (u / W, v / H), 'occluded': bool [N, T]} (+ 'aux').

  Raises:
    ValueError: on out-of-range arguments.
    ImportError: scikit-image / scikit-learn missing.
  """
  split = check_split(split)
  height, width = synthetic.check_video_args(
      seed, resolution, num_frames, num_points, num_sprites=num_sprites)
  if edge not in ('hard', 'soft', 'mixed'):
    raise ValueError(f"edge: expected 'hard', 'soft' or 'mixed', got {edge!r}")
  pool_photos(split, pool)  # checks the pool
  _check_ranges(max_pan=max_pan, max_zoom=max_zoom, max_rotation=max_rotation,
                max_sprite_speed=max_sprite_speed, brightness=brightness,
                blur=blur, noise=noise, min_pan=min_pan,
                min_sprite_speed=min_sprite_speed, enter_leave=enter_leave,
                lighting=lighting, local_light=local_light,
                nonrigid=nonrigid, min_view=min_view, max_view=max_view)
  aspect = height / width
  rng = np.random.default_rng([int(seed), 7])
  scene = _sample_scene(
      rng, np.random.default_rng([int(seed), 11]), split, num_frames, aspect,
      pool=pool, num_sprites=tuple(num_sprites), min_pan=min_pan,
      max_pan=max_pan, max_zoom=max_zoom, max_rotation=max_rotation,
      min_view=min_view, max_view=max_view,
      min_sprite_speed=min_sprite_speed, max_sprite_speed=max_sprite_speed,
      edge=edge, enter_leave=enter_leave, nonrigid=nonrigid)
  frames, layer = _render(scene, height, width, num_frames)
  light = photo_lighting.sample_lighting(
      np.random.default_rng([int(seed), 10]), num_frames, aspect, lighting,
      local_light)
  frames = photo_lighting.apply_lighting(frames, light)
  photo_rng = np.random.default_rng([int(seed), 8])
  frames = photo_lighting.photometric(photo_rng, frames, width, brightness,
                                      blur, noise)
  video = np.clip(np.round(frames * 255.), 0, 255).astype(np.uint8)
  point_rng = np.random.default_rng([int(seed), 9])
  tq, x, y, owner = _sample_points(point_rng, scene, layer, num_points,
                                   foreground_fraction, width)
  material = photo_warps.material_coords(scene, owner, tq, x, y, aspect)
  xy, occluded = photo_warps.track_material_points(scene, owner, material,
                                                   num_frames, aspect)
  points = np.stack([xy[..., 0], xy[..., 1] / aspect], -1)
  occluded[np.arange(num_points), tq] = False   # visible where sampled
  out = {'video': video, 'points': points.astype(np.float32),
         'occluded': occluded}
  if return_aux:
    out['aux'] = {'layer': layer, 'owner': owner, 'query_frame': tq,
                  'material': material, 'scene': scene, 'lighting': light}
  return out


def generate_split(split: str, num_videos: int, *, start: int = 0,
                   **generate_kwargs) -> Iterator[dict[str, Any]]:
  """Videos start, ..., start + num_videos - 1 of `split`."""
  for i in range(start, start + num_videos):
    yield generate_video(split_seed(split, i), split=split, **generate_kwargs)
