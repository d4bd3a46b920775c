"""Per-tile fit weights (tracking/tile_weights.py) and the Gauss-Newton terms
built from them equal the dense ones; an overflowing tile keeps its
front-most Gaussians."""
import jax.numpy as jnp
import numpy as np
import pytest

from test_flow_loss import grid_gaussians
from test_flow_loss import moving_clip
from test_flow_loss import SHIFT
from test_flow_loss import SIZE
from test_flow_loss import texture
from vgmae_jax import render
from vgmae_jax.render import tiles
from vgmae_jax.tracking import flow_fit
from vgmae_jax.tracking import flow_weights
from vgmae_jax.tracking import gauss_newton
from vgmae_jax.tracking import tile_weights


def random_gaussians(num, height, width, seed=0, size=1.5):
  """`num` Gaussians scattered over a height x width view, at random depths
  and sizes (world units at depth ~8 with fov 90)."""
  camera = render.default_camera(height=height, width=width, fov_deg=90.,
                                 tz=8.)
  rng = np.random.default_rng(seed)
  per_px = 8.0 / float(camera.fx)
  uv = rng.uniform([0, 0], [width, height], (num, 2))
  means = np.concatenate([(uv - [width / 2, height / 2]) * per_px,
                          rng.uniform(-1, 1, (num, 1))], -1)
  g = {'means': jnp.asarray(means, jnp.float32),
       'scales': jnp.asarray(rng.uniform(0.5, 1.5, (num, 3)) * size * per_px,
                             jnp.float32),
       'quats': jnp.asarray(rng.normal(size=(num, 4)), jnp.float32),
       'opacities': jnp.asarray(rng.uniform(0.3, 0.95, (num,)), jnp.float32)}
  return camera, g


def max_overlap(g, camera, tile_size):
  proj = render.project_gaussians(g['means'], g['scales'], g['quats'],
                                  g['opacities'], camera)
  cfg = tiles.make_config(camera.height, camera.width, g['means'].shape[0],
                          tile_size=tile_size)
  return int(jnp.max(jnp.sum(tiles.tile_overlap(
      proj['mean2d'], proj['conic'], proj['opacity'], cfg), axis=-1)))


@pytest.mark.parametrize('height, width', [(32, 32), (40, 56)])
def test_tile_weights_are_the_dense_weights(height, width):
  """Complete lists give the dense weights exactly, padded tiles included
  (a wrong depth order, slot mix-up or pixel layout would not)."""
  camera, g = random_gaussians(120, height, width)
  capacity = max_overlap(g, camera, 16)
  assert 10 < capacity < 120
  tw = tile_weights.frame_weights(g['means'], g['scales'], g['quats'],
                                  g['opacities'], camera, tile_size=16,
                                  capacity=capacity)
  assert int(tile_weights.overflow(g['means'], g['scales'], g['quats'],
                                   g['opacities'], camera, tile_size=16,
                                   capacity=capacity)) == 0
  want = flow_weights.pixel_weights(g['means'], g['scales'], g['quats'],
                                    g['opacities'], camera)
  got = tile_weights.to_dense(tw, height, width, 120, 16)
  assert float(jnp.max(want)) > 0.3
  np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-6)


def test_an_overflowing_tile_keeps_its_front_most_gaussians():
  camera, g = random_gaussians(120, 32, 32)
  full = max_overlap(g, camera, 16)
  capacity = full - 4
  assert int(tile_weights.overflow(g['means'], g['scales'], g['quats'],
                                   g['opacities'], camera, tile_size=16,
                                   capacity=capacity)) >= 1
  tw = tile_weights.frame_weights(g['means'], g['scales'], g['quats'],
                                  g['opacities'], camera, tile_size=16,
                                  capacity=capacity)
  proj = render.project_gaussians(g['means'], g['scales'], g['quats'],
                                  g['opacities'], camera)
  depth = np.asarray(proj['depth'])
  cfg = tiles.make_config(32, 32, 120, tile_size=16)
  overlap = np.asarray(tiles.tile_overlap(proj['mean2d'], proj['conic'],
                                          proj['opacity'], cfg))
  for t in range(cfg.num_tiles):
    hits = np.flatnonzero(overlap[t])
    want = hits[np.argsort(depth[hits], kind='stable')][:capacity]
    ids = np.asarray(tw.ids[t])
    np.testing.assert_array_equal(ids[ids < 120], want)
    assert np.all(ids[len(want):] == 120)  # empty slots


@pytest.mark.parametrize('height, width', [(32, 32), (48, 40)])
def test_tiled_gauss_newton_terms_are_the_dense_terms(height, width):
  """b, H, loss and count from per-tile weights equal the dense terms."""
  camera, g = random_gaussians(100, height, width, seed=1)
  rng = np.random.default_rng(2)
  frames = jnp.asarray(rng.uniform(0, 1, (2, height, width, 3)), jnp.float32)
  disp = jnp.asarray(rng.normal(0, 0.7, (100, 2)), jnp.float32)
  means = jnp.stack([g['means'], g['means'] + 0.02])
  dense = flow_weights.window_weights(means, g, camera)
  capacity = max(max_overlap(dict(g, means=m), camera, 16) for m in means)
  tiled = tile_weights.window_weights(means, g, camera, tile_size=16,
                                      capacity=capacity)
  want = gauss_newton.pair_terms(frames, dense, disp, height, width)
  got = gauss_newton.pair_terms(frames, tiled, disp, height, width,
                                tile_size=16)
  for key in ('b', 'h', 'loss', 'count'):
    scale = float(jnp.max(jnp.abs(want[key])))
    assert scale > 0, key
    np.testing.assert_allclose(np.asarray(got[key]), np.asarray(want[key]),
                               rtol=2e-5, atol=2e-5 * scale, err_msg=key)


def test_gauss_newton_fit_with_tiles_is_the_dense_fit(monkeypatch):
  """256 small Gaussians at 64 x 64: the fit picks per-tile weights
  (tile_capacity > 0) and moves every Gaussian as the dense fit does."""
  camera, g = random_gaussians(256, 64, 64, seed=3, size=1.0)
  window = dict(g, means=jnp.stack([g['means'], g['means']]))
  capacity = gauss_newton.tile_capacity(window, camera)
  assert 0 < capacity <= 64, capacity
  c = np.arange(64) + 0.5
  x, y = np.meshgrid(c, c)
  clip = jnp.asarray(np.stack([texture(x, y),
                               texture(x - SHIFT[0], y - SHIFT[1])]),
                     jnp.float32)
  fit = lambda: flow_fit.fit_window_motion(
      clip, window, camera, steps=4, solver='gauss_newton',
      weights_every=2)['means']
  tiled = fit()
  monkeypatch.setattr(gauss_newton, 'tile_capacity', lambda *a: 0)
  dense = fit()
  moved = np.abs(np.asarray(tiled[1] - window['means'][1])).max()
  assert moved > 0.05, moved
  np.testing.assert_allclose(np.asarray(tiled), np.asarray(dense),
                             atol=2e-4 * moved)


def test_tile_capacity_is_dense_for_few_or_large_gaussians():
  camera = render.default_camera(height=SIZE, width=SIZE, fov_deg=90.,
                                 tz=8.)
  grid = grid_gaussians(camera, np.zeros(2))  # 116 reach one tile
  assert gauss_newton.tile_capacity(grid, camera) == 0
  camera, few = random_gaussians(30, 64, 64, size=1.0)  # L >= 16 > 30 / 2
  few['means'] = jnp.stack([few['means']] * 2)
  assert gauss_newton.tile_capacity(few, camera) == 0
  camera, many = random_gaussians(256, 64, 64, size=1.0)
  # complete lists (the most reaching a tile, with the margin) of at most
  # half the Gaussians: per-tile
  most = max_overlap(many, camera, gauss_newton.TILE_SIZE)
  many['means'] = jnp.stack([many['means']] * 2)
  capacity = gauss_newton.tile_capacity(many, camera)
  assert most + most // 8 + 2 <= capacity <= 128, (most, capacity)
