"""Tests for the real-photo video families, photo pools and their configs.

Every family's tracks are exact (colour kept along visible tracks once the
known lighting change is undone; occlusion exactly where a nearer sprite's
layer covers the point or it leaves the frame), on square and non-square
frames; the non-rigid inverse and the lighting inverse are exact; the
family 'rigid' is the original generator bit for bit (arrays written by it
before the families existed, tests/data/photo_rigid_golden.npz); photo
splits stay disjoint in both pools; configs and the tfds key follow the
family.
"""
import functools
import json
import os

import numpy as np
import pytest

pytest.importorskip('skimage')
pytest.importorskip('sklearn')

# pylint: disable=g-import-not-at-top,wrong-import-position
from configs import eval_tapvid
from configs import pretrain
from vgmae_jax.data import photo_builder
from vgmae_jax.data import photo_lighting
from vgmae_jax.data import photo_motion
from vgmae_jax.data import photo_sampling
from vgmae_jax.data import photo_scenes
from vgmae_jax.data import photo_sets
from vgmae_jax.data import photo_warps
from vgmae_jax.evals import checkpoint_info
from vgmae_jax.evals import loading

FAMILY_NAMES = ('rigid', 'fast', 'occluders', 'lighting', 'nonrigid',
                'blur_noise', 'hard')
SHAPES = ((80, 80), (56, 96))
GOLDEN = os.path.join(os.path.dirname(__file__), 'data',
                      'photo_rigid_golden.npz')
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@functools.lru_cache(maxsize=None)
def family_video(family, shape, seed=3, **extra):
  """A train video of `family` with hard edges; blur and noise off (they
  blend colours across sprite edges), lighting as the family's."""
  kwargs = {**photo_sets.family_kwargs(family), 'blur': 0., 'noise': 0.,
            **extra}
  return photo_scenes.generate_video(
      seed, split='train', resolution=shape, num_frames=8, num_points=192,
      edge='hard', return_aux=True, **kwargs)


def colour_errors(ex, undo=True):
  """Mean |colour - colour at the query| over visible track samples: along
  the track, and at the next frame's position instead (a wrong track).
  Samples touching a clipped (0 or 255) pixel are left out."""
  video = ex['video'].astype(np.float32) / 255.
  num_frames, height, width = video.shape[:3]
  px = ex['points'][..., 0] * width      # x = u / W
  py = ex['points'][..., 1] * height     # y = v / H
  light = ex['aux']['lighting'] if undo else None
  unclipped = np.repeat(((video > 1.5 / 255) & (video < 253.5 / 255)).all(
      -1, keepdims=True), 3, -1).astype(np.float32)

  def colour_at(t, rows, x, y):
    c = photo_sampling.bilinear(video[t], x, y)
    ok = photo_sampling.bilinear(unclipped[t], x, y)[..., 0] > 0.999
    return photo_lighting.undo_lighting(
        c, light, np.full(len(rows), t), x / width, y / width), ok

  tq = ex['aux']['query_frame']
  rows = np.arange(len(tq))
  ref, ref_ok = np.zeros((len(tq), 3)), np.zeros(len(tq), bool)
  for t in range(num_frames):  # each query at its own frame
    m = tq == t
    ref[m], ref_ok[m] = colour_at(t, rows[m], px[m, t], py[m, t])
  along, wrong = [], []
  for t in range(num_frames):
    vis = np.where(~ex['occluded'][:, t])[0]
    other = t + 1 if t + 1 < num_frames else t - 1
    c, ok = colour_at(t, vis, px[vis, t], py[vis, t])
    c2, ok2 = colour_at(t, vis, px[vis, other], py[vis, other])
    keep = ok & ok2 & ref_ok[vis]
    along.append(np.abs(c - ref[vis]).mean(-1)[keep])
    wrong.append(np.abs(c2 - ref[vis]).mean(-1)[keep])
  return np.concatenate(along), np.concatenate(wrong)


@pytest.mark.parametrize('shape', SHAPES)
@pytest.mark.parametrize('family', FAMILY_NAMES)
def test_colour_is_kept_along_visible_tracks(family, shape):
  """A wrong track map (material coords, the non-rigid inverse, the
  crossing paths, the aspect factor of y on non-square frames) or a wrong
  lighting inverse moves samples off their material point: errors near the
  wrong-track level (~0.08) instead of the interpolation level (~0.01)."""
  along, wrong = colour_errors(family_video(family, shape))
  assert len(along) > 600
  assert along.mean() < 0.03 and np.median(along) < 0.01, family
  assert wrong.mean() > 3 * along.mean()


def test_lighting_families_change_the_colours_and_undo_restores_them():
  """Without undoing the known lighting, colours along the tracks differ
  several times more: the lighting change is real and `undo_lighting` is
  what the colour test relies on."""
  for family in ('lighting', 'hard'):
    ex = family_video(family, (80, 80))
    raw, _ = colour_errors(ex, undo=False)
    along, _ = colour_errors(ex)
    assert raw.mean() > 3 * along.mean(), family


def occlusion_check(ex):
  """(exact match on interior samples, overall agreement) of the occlusion
  flags with 'outside the frame or another layer in front'."""
  layer, owner = ex['aux']['layer'], ex['aux']['owner']
  num_frames, height, width = layer.shape
  x = ex['points'][..., 0] * width
  y = ex['points'][..., 1] * height
  inside = (x >= 0) & (x < width) & (y >= 0) & (y < height)
  col = np.clip(np.floor(x).astype(int), 0, width - 1)
  row = np.clip(np.floor(y).astype(int), 0, height - 1)
  frames = np.arange(num_frames)[None]
  front = layer[frames, row, col]
  expected = ~inside | (front != owner[:, None])
  assert ex['occluded'][~inside].all()
  padded = np.pad(layer, ((0, 0), (1, 1), (1, 1)), mode='edge')
  same = np.ones_like(front, bool)
  for di in (0, 1, 2):
    for dj in (0, 1, 2):
      same &= padded[frames, row + di, col + dj] == front
  interior = inside & same
  np.testing.assert_array_equal(ex['occluded'][interior], expected[interior])
  return interior.mean(), (ex['occluded'] == expected).mean()


@pytest.mark.parametrize('shape', SHAPES)
@pytest.mark.parametrize('family', ('rigid', 'occluders', 'nonrigid',
                                    'hard'))
def test_occlusion_follows_depth_order(family, shape):
  """Occluded exactly where a nearer sprite covers the point (the rendered
  front layer) or it leaves the frame: a wrong depth order, a wrong shape
  test through the deformation or a wrong frame bound breaks the exact
  match away from layer boundaries."""
  ex = family_video(family, shape)
  interior, agreement = occlusion_check(ex)
  assert interior > 0.5 and agreement > 0.97
  assert 0.05 < ex['occluded'].mean() < 0.6


def test_rigid_is_the_original_generator():
  """The family 'rigid' (and the original fields, here brightness, blur,
  noise, soft edges and faster motion) gives the videos the generator gave
  before the families: any change to the scene's random draws or arithmetic
  changes most pixels. Tolerances admit only last-bit float differences of
  another CPU's libm (on the machine that wrote the file all are equal)."""
  golden = np.load(GOLDEN)
  base = dict(num_frames=5, num_points=24)
  cases = [('train', 0, dict(resolution=32)),
           ('train', 5, dict(resolution=32)),
           ('validation', 1, dict(resolution=32)),
           ('test', 2, dict(resolution=(24, 40))),
           ('train', 7, dict(resolution=32, brightness=0.3, blur=0.01,
                             noise=0.02, edge='soft', max_pan=0.05,
                             max_sprite_speed=0.06))]
  rigid = photo_sets.family_kwargs('rigid')
  for k, (split, index, kwargs) in enumerate(cases):
    ex = photo_scenes.generate_video(
        photo_scenes.split_seed(split, index), split=split,
        **{**rigid, **base, **kwargs})
    video = ex['video'].astype(int) - golden[f'{k}/video']
    assert np.abs(video).max() <= 1 and (video != 0).mean() < 1e-3, k
    np.testing.assert_allclose(ex['points'], golden[f'{k}/points'],
                               atol=1e-5)
    assert (ex['occluded'] != golden[f'{k}/occluded']).mean() < 1e-2, k


def test_photometric_families_do_not_move_points():
  """Lighting, blur and noise change pixels, never tracks (their random
  draws are separate), and the deformation leaves the sprites' paths as in
  'rigid': a shared generator would change the tracks."""
  kwargs = dict(resolution=32, num_frames=6, num_points=64, return_aux=True)
  rigid = photo_scenes.generate_video(11, **kwargs)
  for family in ('lighting', 'blur_noise', 'nonrigid'):
    ex = photo_scenes.generate_video(11, **kwargs,
                                     **photo_sets.family_kwargs(family))
    assert np.abs(ex['video'].astype(float) - rigid['video']).mean() > 0.5
    sprites = zip(ex['aux']['scene']['sprites'],
                  rigid['aux']['scene']['sprites'])
    for a, b in sprites:
      np.testing.assert_array_equal(a['pos'], b['pos'])
    if family != 'nonrigid':
      np.testing.assert_array_equal(ex['points'], rigid['points'])
      np.testing.assert_array_equal(ex['occluded'], rigid['occluded'])


def test_nonrigid_inverse_is_exact():
  """undeform(deform(m)) = m to < 1e-4 px at 256 x 256 for the strongest
  allowed deformation, which moves points by far more (a plain fixed-point
  stop or a sign error in the Newton step would leave ~1e-2)."""
  rng = np.random.default_rng(0)
  t = np.arange(24)[None]
  for _ in range(4):
    d = photo_warps.sample_deformation(rng, 24, photo_warps.MAX_NONRIGID)
    mx, my = rng.uniform(-2., 2., (2, 400, 24))
    lx, ly = photo_warps.deform(d, t, mx, my)
    assert np.hypot(lx - mx, ly - my).max() > 0.1
    bx, by = photo_warps.undeform(d, t, lx, ly)
    # Sprite scales are <= ~0.3 widths: 1 material unit <= 77 px at 256.
    assert np.hypot(bx - mx, by - my).max() * 0.3 * 256 < 1e-4
  ex = family_video('hard', (56, 96))
  height, width = ex['video'].shape[1:3]
  tq = ex['aux']['query_frame']
  rows = np.arange(len(tq))
  at_query = ex['points'][rows, tq] * [width, height]
  # Queries sit at pixel centres; their own track passes through them.
  np.testing.assert_allclose(at_query % 1, 0.5, atol=1e-4)
  with pytest.raises(ValueError, match='nonrigid: expected'):
    photo_scenes.generate_video(0, resolution=8, num_frames=2, num_points=1,
                                nonrigid=0.3)


def test_nonrigid_tracks_follow_the_deformation():
  """Sprite tracks of the strongest deformation keep their colour, and the
  same material points moved rigidly (deformation dropped) do not: a track
  map that ignored the deformation in either direction scores like the
  rigid one (the generic colour test is too coarse for 1-3 px warps)."""
  ex = photo_scenes.generate_video(
      4, resolution=128, num_frames=8, num_points=256, edge='hard',
      nonrigid=photo_warps.MAX_NONRIGID, num_sprites=(2, 3),
      foreground_fraction=1.0, return_aux=True)
  aux = ex['aux']
  owner, material, tq = aux['owner'], aux['material'], aux['query_frame']
  video = ex['video'].astype(np.float32) / 255.
  num_frames, height, width = video.shape[:3]
  true = ex['points'] * [width, height]
  rigid = np.zeros_like(true)
  t = np.arange(num_frames)[None]
  for j, sprite in enumerate(aux['scene']['sprites']):
    m = owner == j
    x, y = photo_warps.from_local({**sprite, 'deform': None}, t,
                                  material[m, :1], material[m, 1:])
    rigid[m, :, 0], rigid[m, :, 1] = x * width, y * width
  ref = np.stack([photo_sampling.bilinear(video[f], *true[i, f])
                  for i, f in enumerate(tq)])
  along, moved_rigidly = [], []
  for f in range(num_frames):
    sel = ((owner >= 0) & ~ex['occluded'][:, f]
           & (np.linalg.norm(rigid[:, f] - true[:, f], axis=-1) > 0.75))
    for xy, out in ((true, along), (rigid, moved_rigidly)):
      out.append(np.abs(photo_sampling.bilinear(
          video[f], xy[sel, f, 0], xy[sel, f, 1]) - ref[sel]).mean(-1))
  along, moved_rigidly = np.concatenate(along), np.concatenate(moved_rigidly)
  assert len(along) > 500
  assert along.mean() < 0.02 and moved_rigidly.mean() > 3 * along.mean()


def test_lighting_inverse_and_its_size():
  """`undo_lighting` inverts `apply_lighting` at every pixel, and the
  family's change is large (global gain varies > 1.25x over a video, a
  real light or shadow), not a no-op."""
  rng = np.random.default_rng(1)
  for seed in range(4):
    light = photo_lighting.sample_lighting(
        np.random.default_rng(seed), 24, 0.75, 0.4, 0.3)
    frames = rng.uniform(0., 1., (24, 12, 16, 3)).astype(np.float32)
    lit = photo_lighting.apply_lighting(frames, light)
    t, i, j = np.meshgrid(np.arange(24), np.arange(12), np.arange(16),
                          indexing='ij')
    back = photo_lighting.undo_lighting(lit, light, t, (j + 0.5) / 16,
                                        (i + 0.5) / 16)
    np.testing.assert_allclose(back, frames, atol=1e-5)
    gain = light['gain'].mean(-1)
    assert gain.max() / gain.min() > 1.25
    assert 0 < abs(light['light_amplitude']) <= 0.3
  assert photo_lighting.sample_lighting(rng, 4, 1., 0., 0.) is None


def step_px(family, num_videos=4):
  """Per-frame motion of visible tracks, px at 256 x 256."""
  steps = []
  for i in range(num_videos):
    ex = photo_scenes.generate_video(
        i, resolution=32, num_frames=12, num_points=64,
        **photo_sets.family_kwargs(family))
    d = np.linalg.norm(np.diff(ex['points'] * 256, axis=1), axis=-1)
    vis = ~ex['occluded'][:, 1:] & ~ex['occluded'][:, :-1]
    steps.append(d[vis])
  return np.concatenate(steps)


def test_fast_family_moves_up_to_about_10_px_per_frame():
  """'fast' moves every video at 5-10 px per frame at 256 x 256 (camera
  speed >= 5 px, sprites >= 5 px, plus rotation and zoom); a family that
  is not faster than 'rigid', or much faster than 10 px, fails."""
  fast, rigid = step_px('fast'), step_px('rigid')
  assert np.median(fast) > 5.0 and np.percentile(fast, 99) < 11.5
  assert np.median(fast) > np.median(rigid) + 1.0


def test_occluders_enter_and_leave():
  """'occluders' has 3-6 sprites, most of whose centres cross a frame edge,
  and sprites appear in or vanish from the frame during the video."""
  counts, crossing, comes_or_goes = [], [], 0
  for i in range(6):
    ex = photo_scenes.generate_video(
        i, resolution=32, num_frames=8, num_points=8, return_aux=True,
        **photo_sets.family_kwargs('occluders'))
    sprites = ex['aux']['scene']['sprites']
    counts.append(len(sprites))
    layer = ex['aux']['layer']
    for j, s in enumerate(sprites):
      ends = [0 <= s['pos'][t, 0] <= 1 and 0 <= s['pos'][t, 1] <= 1
              for t in (0, -1)]
      crossing.append(ends[0] != ends[1])
      comes_or_goes += (layer[0] == j).any() != (layer[-1] == j).any()
  assert min(counts) >= 3 and max(counts) <= 6
  assert np.mean(crossing) > 0.5 and comes_or_goes >= 3


def test_photo_pools_are_disjoint_by_split():
  """No photo is in two splits of either pool; the stereo pair shares a
  split; the validation and test photos are the same in both pools (the
  reported videos do not depend on the pool); 'all' adds photos."""
  for pool in photo_scenes.POOLS:
    photos = {s: set(photo_scenes.pool_photos(s, pool)['sprites'])
              for s in photo_scenes.SPLITS}
    for a in photos:
      for b in photos:
        if a < b:
          assert not photos[a] & photos[b], (pool, a, b)
  train = photo_scenes.pool_photos('train', 'all')
  assert {'motorcycle', 'motorcycle_right', 'clock'} <= set(
      train['backgrounds'])
  assert len(train['backgrounds']) > len(photo_scenes.PHOTO_SPLITS['train'])
  assert set(photo_scenes.LFW_FACES) < set(train['sprites'])
  for split in ('validation', 'test'):
    assert (photo_scenes.pool_photos(split, 'all')
            == photo_scenes.pool_photos(split, 'original'))
    for index in range(2):
      seed = photo_scenes.split_seed(split, index)
      a = photo_scenes.generate_video(seed, split=split, resolution=16,
                                      num_frames=2, num_points=4, pool='all')
      b = photo_scenes.generate_video(seed, split=split, resolution=16,
                                      num_frames=2, num_points=4)
      np.testing.assert_array_equal(a['video'], b['video'])
  with pytest.raises(ValueError, match='pool: expected'):
    photo_scenes.pool_photos('train', 'everything')


def test_all_pool_videos_use_only_train_photos_and_faces():
  """Train videos of pool 'all' draw backgrounds and sprites (faces
  included) from the train split only."""
  allowed = set(photo_scenes.pool_photos('train', 'all')['sprites'])
  backgrounds = set(photo_scenes.pool_photos('train', 'all')['backgrounds'])
  used = set()
  for i in range(40):
    scene = photo_scenes.generate_video(
        i, resolution=8, num_frames=2, num_points=1, num_sprites=(3, 3),
        pool='all', return_aux=True)['aux']['scene']
    assert scene['background'] in backgrounds
    used |= {s['photo'] for s in scene['sprites']}
  assert used <= allowed
  assert any(n.startswith('lfw_face/') for n in used)


def test_every_photo_loads_offline_and_is_cached():
  """Every photo of both pools reads as float32 RGB in [0, 1]; backgrounds
  are large enough to pan over, sprite-only sources small; a second load
  is the cached array."""
  names = set()
  for split in photo_scenes.SPLITS:
    pool = photo_scenes.pool_photos(split, 'all')
    names |= set(pool['sprites'])
    for name in pool['backgrounds']:
      assert min(photo_scenes.load_photo(name).shape[:2]) >= (
          photo_motion.SMALL_PHOTO)
  for name in sorted(names)[:40] + ['microaneurysms', 'lfw_face/99']:
    photo = photo_scenes.load_photo(name)
    assert photo.dtype == np.float32 and photo.shape[2] == 3
    assert 0. <= photo.min() and photo.max() <= 1. and photo.std() > 0.02
    assert photo_scenes.load_photo(name) is photo
  assert photo_scenes.load_photo('lfw_face/0').shape == (25, 25, 3)
  assert min(photo_scenes.load_photo('microaneurysms').shape[:2]) < (
      photo_motion.SMALL_PHOTO)
  with pytest.raises(ValueError, match='photo name: expected'):
    photo_scenes.load_photo('lfw_face/100')


def test_view_range_is_the_per_video_photo_scale():
  """min_view / max_view set the camera's view as a fraction of the photo
  (its per-video scale), and tracks stay exact over a wide range."""
  for view in (0.2, 0.5):
    scene = photo_scenes.generate_video(
        5, resolution=16, num_frames=2, num_points=1, min_view=view,
        max_view=view, return_aux=True)['aux']['scene']
    h, w = photo_scenes.load_photo(scene['background']).shape[:2]
    assert scene['camera']['view'] == pytest.approx(view * min(w, h))
  along, wrong = colour_errors(family_video(
      'rigid', (64, 64), pool='all', min_view=0.15, max_view=0.8))
  assert along.mean() < 0.03 and wrong.mean() > 3 * along.mean()


@pytest.mark.parametrize('kwargs, name', [
    (dict(min_pan=0.05), 'min_pan'), (dict(min_view=0.7), 'min_view'),
    (dict(enter_leave=1.5), 'enter_leave'), (dict(lighting=-1), 'lighting'),
    (dict(pool='everything'), 'pool')])
def test_bad_generator_arguments_name_themselves(kwargs, name):
  with pytest.raises(ValueError, match=f'^{name}: expected') as info:
    photo_scenes.generate_video(0, resolution=8, num_frames=2, num_points=1,
                                **kwargs)
  assert '\n' not in str(info.value)


def test_families_are_presets_that_fields_override():
  """A config's photo_family selects a preset; a photo_* field that is set
  replaces the preset's value; 'hard' is fast + occluders + lighting +
  nonrigid; an unknown family is one error line."""
  config = eval_tapvid.get_config('dataset=photos')
  rigid = photo_sets.generator_kwargs(config)
  assert rigid == {'resolution': 256, 'num_frames': 24, 'num_points': 256,
                   **photo_sets.family_kwargs('rigid')}
  with config.unlocked():
    config.photo_family = 'hard'
  hard = photo_sets.generator_kwargs(config)
  for family in ('fast', 'occluders', 'lighting', 'nonrigid'):
    for key, value in photo_sets.FAMILIES[family].items():
      if not (family == 'occluders' and key == 'min_sprite_speed'):
        assert hard[key] == value, (family, key)
  config.photo_lighting = 0.0
  config.photo_num_sprites = (2, 2)
  changed = photo_sets.generator_kwargs(config)
  assert changed['lighting'] == 0.0 and changed['num_sprites'] == (2, 2)
  assert changed['nonrigid'] == hard['nonrigid']
  data = pretrain.get_config('tiny,scene=photos').data
  data.photo_family = 'fast'
  assert photo_sets.generator_kwargs(data)['min_pan'] == 0.02
  data.photo_family = 'harder'
  with pytest.raises(ValueError, match='photo family: expected') as info:
    photo_sets.generator_kwargs(data)
  assert '\n' not in str(info.value)
  names = [v['video_name'] for v in photo_sets.photo_eval_videos(
      config, 'validation', num_videos=1, resolution=8, num_frames=2,
      num_points=1)]
  assert names == ['photos_validation_hard/0']


def test_configs_saved_before_the_families_read_as_rigid():
  """The shipped checkpoint's .json has no photo_family or later fields: it
  reads as the original videos (and its held-out videos are those).

  Catches: the upgrade reading a pre-family config as another family, or
  its stored ranges as other values."""
  with open(os.path.join(REPO, 'pretrained', 'tiny_photos_flow.json')) as f:
    stored = json.load(f)
  assert 'photo_family' not in stored['data']
  upgraded = loading.read_stored_config(stored)
  assert upgraded.data.photo_family == 'rigid'
  assert upgraded.data.photo_max_pan is None  # 0.03: the family's value
  fresh = pretrain.get_config('tiny,scene=photos').data
  assert (photo_sets.generator_kwargs(upgraded.data)
          == photo_sets.generator_kwargs(fresh))
  # A stored range that differs from the family's is kept.
  stored['data']['photo_max_pan'] = 0.05
  assert loading.read_stored_config(stored).data.photo_max_pan == 0.05
  video = checkpoint_info.held_out_video(upgraded, 0, num_frames=2,
                                         resolution=16, num_points=4)
  expected = photo_scenes.generate_video(
      photo_scenes.split_seed('validation', 0), split='validation',
      num_frames=2, resolution=16, num_points=4)
  np.testing.assert_array_equal(video['video'], expected['video'])


def test_tfds_key_follows_every_argument_and_keeps_old_names():
  """The builder's name is the one the original videos had before the
  families ('..._5cff3d1a'), and every family (every argument that changes
  the videos) gets its own."""
  def name(family, **fields):
    data = pretrain.get_config('tiny,scene=photos').data
    data.photo_family = family
    for key, value in fields.items():
      data[f'photo_{key}'] = value
    kwargs = photo_sets.generator_kwargs(data)
    sizes = {k: kwargs.pop(k) for k in photo_scenes.SIZE_FIELDS}
    return photo_builder.make_config(num_train=768, num_validation=16,
                                     num_test=0, **sizes, **kwargs)
  assert name('rigid').name == 'r64_f24_n768_v16_t0_p256_5cff3d1a'
  names = {name(f).name for f in FAMILY_NAMES}
  assert len(names) == len(FAMILY_NAMES)
  assert name('rigid', pool='all').name != name('rigid').name
  hard = name('hard')
  assert json.loads(hard.ranges_json)['num_sprites'] == [3, 6]
