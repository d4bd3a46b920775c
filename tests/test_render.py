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

"""Tests for vgmae_jax.render against the numpy loop reference."""

import jax
import jax.numpy as jnp
import jax.test_util
import numpy as np
import pytest

from vgmae_jax import render
from vgmae_jax.render import dense
from vgmae_jax.render import tiles
import render_reference

HEIGHT, WIDTH = 16, 24
# Small tiles and chunks so that 16x24 images exercise several tiles,
# padding, several chunks and (with capacity) several passes.
TILED = dict(tile_size=8, chunk_size=4, group_size=4)
OVERFLOW = dict(tile_size=8, chunk_size=2, capacity=2, group_size=2)
# A pair buffer of 5 slots: every scene takes many pair windows.
WINDOWS = dict(tile_size=8, chunk_size=4, group_size=4, pair_capacity=5)


def _camera(height=HEIGHT, width=WIDTH):
  return render.default_camera(height, width)


def _ref_camera(cam):
  return {k: np.asarray(getattr(cam, k), np.float64) for k in (
      'fx', 'fy', 'cx', 'cy', 'rotation', 'translation')} | {
          'height': cam.height, 'width': cam.width}


def _scene(kind, seed=0, n=10, channels=3, dtype=np.float32):
  """Random scenes (world space; the camera sits at z = -8)."""
  rng = np.random.default_rng(seed)
  means = np.stack([rng.uniform(-7, 7, n), rng.uniform(-5, 5, n),
                    rng.uniform(-4, 5, n)], -1)
  scales = rng.uniform(0.2, 1.5, (n, 3))
  quats = rng.normal(size=(n, 4))
  opacities = rng.uniform(0.1, 1.0, n)
  if kind == 'clipped':  # Behind the camera, near plane, far off screen.
    means[0] = [0.0, 0.0, -9.0]
    means[1] = [0.5, 0.0, -7.995]
    means[2] = [40.0, 0.0, 0.0]
    means[3] = [0.0, -30.0, -6.0]
    scales[2:4] = 3.0
  elif kind == 'opaque':  # Stacks that hit the T < 1e-4 stop.
    means[:, :2] = rng.uniform(-1.5, 1.5, (n, 2))
    means[:, 2] = np.linspace(-3, 4, n)
    scales[:] = rng.uniform(1.5, 3.0, (n, 3))
    opacities[:] = rng.uniform(0.93, 1.0, n)
  elif kind == 'tiny':  # Sub-pixel Gaussians.
    scales[:] = rng.uniform(0.001, 0.05, (n, 3))
    opacities[:] = rng.uniform(0.5, 1.0, n)
  features = rng.uniform(0, 1, (n, channels))
  background = rng.uniform(0, 1, channels)
  arrays = (means, scales, quats, opacities, features, background)
  return tuple(np.asarray(a, dtype) for a in arrays)


SCENES = ['random', 'clipped', 'opaque', 'tiny']


@pytest.fixture(scope='module')
def references():
  cache = {}

  def get(kind):
    if kind not in cache:
      means, scales, quats, opacities, features, background = _scene(kind)
      cam = _ref_camera(_camera())
      cache[kind] = render_reference.render(
          means, scales, quats, opacities, features, cam, background) + (
              render_reference.weight_maps(means, scales, quats, opacities,
                                           cam),)
    return cache[kind]

  return get


@pytest.mark.parametrize('kind', SCENES)
@pytest.mark.parametrize('opts', [dict(method='dense'), TILED,
                                  OVERFLOW, WINDOWS, dict()])
def test_render_matches_reference(kind, opts, references):
  means, scales, quats, opacities, features, background = _scene(kind)
  out = render.render(means, scales, quats, opacities, features, _camera(),
                      background, **opts)
  image, alpha, depth, _ = references(kind)
  assert out['image'].shape == (HEIGHT, WIDTH, 3)
  np.testing.assert_allclose(out['image'], image, atol=1e-5)
  np.testing.assert_allclose(out['alpha'], alpha, atol=1e-5)
  np.testing.assert_allclose(out['depth'], depth, atol=1e-5, rtol=1e-5)


def test_scenes_cover_the_edge_cases(references):
  _, alpha, _, _ = references('opaque')
  assert alpha.max() > 1 - 1e-3  # Deep stacks: the T stop is reached.
  _, alpha, _, _ = references('clipped')
  assert 0 < alpha.max() < 1
  means, scales, quats, opacities, _, _ = _scene('clipped')
  _, depth = render.project_points(means, _camera())
  assert depth[0] < 0 and 0 < depth[1] < 0.01  # Behind, in front of near.
  means, scales, quats, opacities, _, _ = _scene('tiny')
  proj = render.project_gaussians(*(jnp.asarray(x) for x in (
      means, scales, quats, opacities)), _camera())
  assert np.all(proj['cov2d'][:, 0] < 0.5)  # Under one pixel.


def test_overflow_capacity_passes_match():
  means, scales, quats, opacities, features, background = _scene('random')
  cam = _camera()
  cfg = tiles.make_config(HEIGHT, WIDTH, len(means), 8, 2, 2)
  proj = render.project_gaussians(*(jnp.asarray(x) for x in (
      means, scales, quats, opacities)), cam)
  counts = tiles.tile_overlap(proj['mean2d'], proj['conic'], proj['opacity'],
                              cfg).sum(1)
  assert counts.max() > 2 * cfg.capacity  # At least three passes.
  full = render.render(means, scales, quats, opacities, features, cam,
                       background, **TILED)
  small = render.render(means, scales, quats, opacities, features, cam,
                        background, **OVERFLOW)
  np.testing.assert_allclose(small['image'], full['image'], atol=1e-6)


def test_pair_windows_cover_every_pair():
  """A tiny pair buffer gives many windows with the same image (a window
  dropping or repeating pairs, or compositing out of depth order, would
  change it); the tile rectangles hold every pair the exact test keeps."""
  means, scales, quats, opacities, features, background = _scene('opaque')
  cam = _camera()
  stats = tiles.tile_statistics(means, scales, quats, opacities, cam,
                                tile_size=8, pair_capacity=5)
  assert int(stats['num_windows']) >= 4
  assert int(stats['generated_pairs']) >= int(stats['listed_pairs']) > 5
  one = render.render(means, scales, quats, opacities, features, cam,
                      background, **TILED)
  many = render.render(means, scales, quats, opacities, features, cam,
                       background, **WINDOWS)
  np.testing.assert_allclose(many['image'], one['image'], atol=1e-6)
  np.testing.assert_allclose(many['depth'], one['depth'], atol=1e-5)


def test_tile_ranges_hold_every_overlapping_pair():
  """Stage 1 (screen-space tile rectangles) never drops a pair that the
  exact ellipse-vs-tile test keeps: thin, rotated, huge, off-screen and
  sub-pixel Gaussians (a rectangle built from the wrong axis or without
  the opacity bound would lose pairs here)."""
  rng = np.random.default_rng(5)
  n = 400
  cfg = tiles.make_config(40, 56, n, tile_size=4)
  mean2d = rng.uniform(-30, 90, (n, 2))
  angle = rng.uniform(0, np.pi, n)
  major = np.exp(rng.uniform(np.log(0.3), np.log(3e3), n))
  minor = np.full(n, 0.3) + rng.uniform(0, 2, n)
  cos, sin = np.cos(angle), np.sin(angle)
  cov = np.stack([major * cos**2 + minor * sin**2, (major - minor) * cos * sin,
                  major * sin**2 + minor * cos**2], -1)
  det = cov[:, 0] * cov[:, 2] - cov[:, 1]**2
  conic = np.stack([cov[:, 2] / det, -cov[:, 1] / det, cov[:, 0] / det], -1)
  opacity = rng.uniform(0, 1, n)
  mean2d, conic, opacity = (jnp.asarray(x, jnp.float32) for x in (
      mean2d, conic, opacity))
  overlap = np.asarray(tiles.tile_overlap(mean2d, conic, opacity, cfg))
  bound, live = tiles.cull_bound(opacity)
  ranges = np.asarray(tiles.tile_ranges(mean2d, conic, bound, live, cfg))
  tile = np.arange(cfg.padded_tiles)[:, None]
  tx, ty = tile % cfg.tiles_x, tile // cfg.tiles_x
  in_box = ((tx >= ranges[None, :, 0]) & (tx <= ranges[None, :, 1]) &
            (ty >= ranges[None, :, 2]) & (ty <= ranges[None, :, 3]))
  assert np.all(in_box | ~overlap)
  assert overlap.sum() > 1000 and in_box.mean() < 0.3  # And it culls.


def test_culling_is_conservative():
  """Every pair culled by the tile test has alpha < 1/255 at all pixels."""
  means, scales, quats, opacities, _, _ = _scene('random', seed=3, n=30)
  cam = _camera()
  proj = render.project_gaussians(*(jnp.asarray(x) for x in (
      means, scales, quats, opacities)), cam)
  cfg = tiles.make_config(HEIGHT, WIDTH, 30, tile_size=5)
  overlap = np.asarray(jax.jit(tiles.tile_overlap, static_argnums=3)(
      proj['mean2d'], proj['conic'], proj['opacity'], cfg))
  pixels, inside = tiles.tile_pixels(cfg, jnp.float32)
  alpha = np.asarray(jax.jit(dense.gaussian_alpha)(
      pixels, proj['mean2d'][None], proj['conic'][None],
      proj['opacity'][None]))  # [T, P, N].
  reaches = (alpha * np.asarray(inside)[..., None]).max(axis=1) > 0
  assert np.all(overlap | ~reaches)
  assert overlap.mean() < 0.9  # And it does cull.


@pytest.mark.parametrize('kind', ['random', 'opaque'])
def test_contribution_weights_match_reference(kind, references):
  means, scales, quats, opacities, features, background = _scene(kind)
  cam = _camera()
  rng = np.random.default_rng(1)
  points = np.concatenate([
      rng.uniform(0, [WIDTH, HEIGHT], (12, 2)),
      [[0.0, 0.0], [WIDTH, HEIGHT], [-3.0, 5.2], [7.5, 3.5]]
  ]).astype(np.float32)
  maps = references(kind)[3]
  expected = render_reference.bilinear(maps, points)
  weights = render.contribution_weights(means, scales, quats, opacities, cam,
                                        points)
  assert weights.shape == (len(points), len(means))
  np.testing.assert_allclose(weights, expected, atol=1e-5)
  in_render_order = render.contribution_weights(
      means, scales, quats, opacities, features, cam, background, points)
  np.testing.assert_allclose(in_render_order, weights, atol=0)
  keyword = render.contribution_weights(means, scales, quats, opacities, cam,
                                        points=points)
  np.testing.assert_allclose(keyword, weights, atol=0)


def test_weights_sum_to_alpha_at_pixel_centres():
  means, scales, quats, opacities, features, background = _scene('random')
  cam = _camera()
  out = render.render(means, scales, quats, opacities, features, cam,
                      background)
  points = np.array([[3.5, 2.5], [10.5, 7.5], [20.5, 12.5]], np.float32)
  weights = render.contribution_weights(means, scales, quats, opacities, cam,
                                        points)
  rows, cols = (points[:, 1] - 0.5).astype(int), (points[:, 0] - 0.5).astype(
      int)
  np.testing.assert_allclose(weights.sum(1), out['alpha'][rows, cols],
                             atol=1e-5)


def _loss_fn(method, cam, channels, opts):
  rng = np.random.default_rng(7)
  img_w = rng.normal(size=(HEIGHT, WIDTH, channels))
  alpha_w = rng.normal(size=(HEIGHT, WIDTH))
  depth_w = rng.normal(size=(HEIGHT, WIDTH)) * 0.1

  def loss(means, scales, quats, opacities, features, background):
    out = render.render(means, scales, quats, opacities, features, cam,
                        background, method=method, **opts)
    return (jnp.sum(out['image'] * img_w) + jnp.sum(out['alpha'] * alpha_w)
            + jnp.sum(out['depth'] * depth_w))

  return loss


@pytest.mark.parametrize('kind,channels,opts', [
    ('random', 3, TILED), ('opaque', 2, OVERFLOW),
    ('clipped', 3, dict()), ('opaque', 3, WINDOWS)])
def test_gradients_match_dense_autodiff(kind, channels, opts):
  args = [jnp.asarray(a) for a in _scene(kind, channels=channels)]
  cam = _camera()
  argnums = tuple(range(6))
  grads = jax.jit(jax.grad(_loss_fn('tiled', cam, channels, opts),
                           argnums))(*args)
  expected = jax.jit(jax.grad(_loss_fn('dense', cam, channels, {}),
                              argnums))(*args)
  for name, g, e in zip(['means', 'scales', 'quats', 'opacities', 'features',
                         'background'], grads, expected):
    scale = float(jnp.max(jnp.abs(e))) + 1e-6
    np.testing.assert_allclose(g / scale, e / scale, atol=2e-5,
                               err_msg=name)


@pytest.mark.parametrize('kind', ['random', 'opaque'])
def test_gradients_finite_differences_float64(kind):
  with jax.enable_x64(True):
    args = [jnp.asarray(a, jnp.float64) for a in _scene(kind, n=5,
                                                        dtype=np.float64)]
    loss = jax.jit(_loss_fn('tiled', _camera(), 3, TILED))
    jax.test_util.check_grads(loss, args, order=1, modes=('rev',), eps=1e-6,
                              atol=1e-5, rtol=1e-5)
    out = render.render(*args[:5], _camera(), args[5], **TILED)
    assert out['image'].dtype == jnp.float64


def test_vmap_over_frames_and_cameras():
  frames = [_scene('random', seed=s) for s in range(3)]
  stacked = [np.stack(x) for x in zip(*frames)]
  cam = _camera()
  fn = jax.jit(jax.vmap(
      lambda m, s, q, o, f, b: render.render(m, s, q, o, f, cam, b,
                                             **TILED)['image']))
  batched = fn(*stacked)
  for t, frame in enumerate(frames):
    single = render.render(*frame[:5], cam, frame[5], **TILED)['image']
    np.testing.assert_allclose(batched[t], single, atol=1e-6)
  cams = [render.default_camera(HEIGHT, WIDTH, fov_deg=f, tz=z)
          for f, z in ((90.0, 8.0), (70.0, 9.0), (100.0, 7.5))]
  cam_batch = jax.tree.map(lambda *x: jnp.stack(x), *cams)
  fn = jax.vmap(lambda m, s, q, o, f, c, b: render.render(
      m, s, q, o, f, c, b, **TILED)['image'])
  batched = fn(*stacked[:5], cam_batch, stacked[5])
  for t, frame in enumerate(frames):
    single = render.render(*frame[:5], cams[t], frame[5], **TILED)['image']
    np.testing.assert_allclose(batched[t], single, atol=1e-6)
  loop_batched = jax.vmap(lambda m, s, q, o, f, b: render.render(
      m, s, q, o, f, cam, b, **TILED, sequential_batch=False)['image'])
  np.testing.assert_allclose(loop_batched(*stacked)[1], render.render(
      *frames[1][:5], cam, frames[1][5], **TILED)['image'], atol=1e-6)
  weights = jax.vmap(lambda m: render.contribution_weights(
      m, *frames[0][1:4], cam, jnp.array([[4.0, 5.0]])))(stacked[0])
  assert weights.shape == (3, 1, 10)


def test_nested_vmap_gradients_over_clips_and_frames():
  frames = [_scene('random', seed=s, n=6) for s in range(4)]
  clips = [np.stack(x).reshape((2, 2) + x[0].shape) for x in zip(*frames)]
  cam = _camera()

  def loss(*args):
    return jnp.sum(render.render(*args[:5], cam, args[5],
                                 **TILED)['image'] ** 2)

  grads = jax.jit(jax.vmap(jax.vmap(jax.grad(loss, argnums=(0, 4)))))(*clips)
  expected = jax.jit(jax.grad(loss, argnums=(0, 4)))(*frames[3])
  np.testing.assert_allclose(grads[0][1, 1], expected[0], rtol=1e-5,
                             atol=1e-5)
  np.testing.assert_allclose(grads[1][1, 1], expected[1], rtol=1e-5,
                             atol=1e-5)


def test_vmap_batched_camera_translation_gradients():
  """Per-frame cameras as one batched Camera pytree under jax.vmap: the
  gradient of the rendered images w.r.t. every frame's camera translation
  (and rotation) matches finite differences in float64 (a camera leaf cut
  from the gradient, or a batched camera shared across frames, breaks
  this)."""
  with jax.enable_x64(True):
    frames = [_scene('random', seed=s, n=6, dtype=np.float64)
              for s in range(3)]  # 3 frames, each with its own camera.
    stacked = [jnp.asarray(np.stack(x)) for x in zip(*frames)]
    focal = jnp.asarray([12.0, 11.0, 13.0])
    rotations = jnp.asarray(np.stack([np.eye(3)] * 3))
    translations = jnp.asarray([[0.0, 0.0, 8.0], [0.3, -0.2, 8.5],
                                [-0.4, 0.1, 7.5]])
    weights = jnp.asarray(np.random.default_rng(2).normal(
        size=(3, HEIGHT, WIDTH, 3)))

    def loss(translations, rotations):
      cams = render.Camera(fx=focal, fy=focal, cx=jnp.full(3, WIDTH / 2.0),
                           cy=jnp.full(3, HEIGHT / 2.0), rotation=rotations,
                           translation=translations, height=HEIGHT,
                           width=WIDTH)
      images = jax.vmap(lambda m, s, q, o, f, c, b: render.render(
          m, s, q, o, f, c, b, **TILED)['image'])(*stacked[:5], cams,
                                                   stacked[5])
      return jnp.sum(images * weights)

    grad = jax.jit(jax.grad(loss))(translations, rotations)
    assert float(jnp.min(jnp.max(jnp.abs(grad), axis=1))) > 1e-2
    jax.test_util.check_grads(jax.jit(loss), (translations, rotations),
                              order=1, modes=('rev',), eps=1e-6, atol=1e-5,
                              rtol=1e-5)


def test_largest_budget_matches_reference():
  """4096 Gaussians (the largest benchmarked budget) on a small image with
  the default options: long tile lists, several pair windows of the default
  buffer; image, alpha and depth equal the float64 reference."""
  n = 4096
  rng = np.random.default_rng(11)
  means = np.stack([rng.uniform(-9, 9, n), rng.uniform(-6, 6, n),
                    rng.uniform(-1, 1, n)], -1)
  scales = rng.uniform(0.5, 3.0, (n, 3))
  quats = rng.normal(size=(n, 4))
  opacities = rng.uniform(0.05, 0.6, n)
  features = rng.uniform(0, 1, (n, 3))
  background = np.array([1.0, 0.5, 0.0])
  args = [np.asarray(a, np.float32) for a in (
      means, scales, quats, opacities, features, background)]
  cam = render.default_camera(8, 12)
  stats = tiles.tile_statistics(*args[:4], cam, tile_size=4)
  assert int(stats['num_windows']) >= 2
  assert int(np.max(stats['counts'])) > 1000
  out = render.render(*args[:5], cam, args[5], tile_size=4)
  image, alpha, depth = render_reference.render(
      *args[:5], _ref_camera(cam), args[5])
  assert 0.5 < float(alpha.min())
  np.testing.assert_allclose(out['image'], image, atol=1e-5)
  np.testing.assert_allclose(out['alpha'], alpha, atol=1e-5)
  np.testing.assert_allclose(out['depth'], depth, atol=1e-5, rtol=1e-5)


def test_memory_grows_with_gaussians_not_tiles_times_gaussians():
  """Compiled forward+backward temporaries grow by well under 1 KB per
  added Gaussian on a 256-tile image (a [tiles, N] list or overlap array
  costs >= 1 KB per Gaussian here; a [pixels, N] one 16 KB)."""
  cam = render.default_camera(64, 64)

  def temp_bytes(n):
    args = [jnp.asarray(a) for a in _scene('random', n=n)]

    def loss(*args):
      return jnp.sum(render.render(*args[:5], cam, args[5],
                                   tile_size=4)['image'])

    compiled = jax.jit(jax.grad(loss, argnums=(0, 4))).lower(*args).compile()
    return compiled.memory_analysis().temp_size_in_bytes

  assert temp_bytes(4096) - temp_bytes(1024) < 3072 * 700


def test_camera_and_projection():
  cam = render.default_camera(224, 224)
  np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy],
                             [112, 112, 112, 112], rtol=1e-6)
  leaves, treedef = jax.tree.flatten(cam)
  assert len(leaves) == 6 and jax.tree.unflatten(treedef, leaves) == cam
  uv, depth = render.project_points(
      jnp.array([[0.0, 0.0, 0.0], [1.0, -2.0, 2.0]]), cam)
  np.testing.assert_allclose(uv, [[112, 112], [112 + 11.2, 112 - 22.4]],
                             rtol=1e-6)
  np.testing.assert_allclose(depth, [8, 10])


def _bad(**overrides):
  means, scales, quats, opacities, features, background = _scene('random')
  args = dict(means=means, scales=scales, quats=quats, opacities=opacities,
              features=features, camera=_camera(), background=background)
  args.update(overrides)
  return args


@pytest.mark.parametrize('overrides,match', [
    (dict(means=np.zeros((10, 2))), 'means'),
    (dict(means=np.zeros(10)), 'means'),
    (dict(scales=np.ones((9, 3))), 'scales'),
    (dict(quats=np.ones((10, 3))), 'quats'),
    (dict(opacities=np.ones((10, 1))), 'opacities'),
    (dict(features=np.ones((8, 3))), 'features'),
    (dict(background=np.ones(4)), 'background'),
    (dict(means=np.full((10, 3), np.nan)), 'means'),
    (dict(features=np.full((10, 3), np.inf)), 'features'),
    (dict(opacities=np.full(10, 1.5)), 'opacities'),
    (dict(opacities=np.full(10, -0.1)), 'opacities'),
    (dict(camera=render.Camera(fx=0.0, fy=10.0, cx=1.0, cy=1.0,
                               rotation=np.eye(3), translation=np.zeros(3),
                               height=16, width=24)), 'fx'),
    (dict(camera=render.Camera(fx=10.0, fy=10.0, cx=1.0, cy=1.0,
                               rotation=np.eye(3), translation=np.zeros(3),
                               height=0, width=24)), 'height'),
    (dict(camera=render.Camera(fx=10.0, fy=10.0, cx=np.nan, cy=1.0,
                               rotation=np.eye(3), translation=np.zeros(3),
                               height=16, width=24)), 'cx'),
    (dict(camera='not a camera'), 'camera'),
    (dict(pair_capacity=0), 'pair_capacity'),
    (dict(capacity=-1), 'capacity'),
])
def test_bad_input_raises(overrides, match):
  args = _bad(**overrides)
  with pytest.raises(ValueError, match=match):
    render.render(**args)


def test_bad_input_weights_and_camera():
  means, scales, quats, opacities, _, _ = _scene('random')
  with pytest.raises(ValueError, match='points'):
    render.contribution_weights(means, scales, quats, opacities, _camera(),
                                np.zeros((3, 3)))
  with pytest.raises(ValueError, match='Camera'):
    render.contribution_weights(means, scales, quats, opacities,
                                np.zeros((3, 2)))
  with pytest.raises(ValueError, match='height'):
    render.default_camera(0, 10)
  with pytest.raises(ValueError, match='points'):
    render.project_points(np.zeros((4, 2)), _camera())


@pytest.mark.parametrize('method', ['tiled', 'dense'])
def test_empty_scene_is_background(method):
  zeros = lambda *shape: np.zeros(shape, np.float32)
  out = render.render(zeros(0, 3), zeros(0, 3), zeros(0, 4), zeros(0),
                      zeros(0, 2), _camera(), np.array([0.25, 0.5]),
                      method=method)
  np.testing.assert_allclose(out['image'], np.broadcast_to(
      [0.25, 0.5], (HEIGHT, WIDTH, 2)))
  np.testing.assert_allclose(out['alpha'], 0.0)
