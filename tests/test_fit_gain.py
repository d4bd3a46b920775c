"""The Gauss-Newton fit's per-pair gain (`fit_gain`): a global brightness /
colour change of frame t + 1 neither biases the gain estimate nor pulls the
fitted flow."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from test_flow_loss import grid_gaussians
from test_flow_loss import moving_clip
from test_flow_loss import SHIFT
from test_flow_loss import SIZE
from test_tile_weights import random_gaussians
from vgmae_jax import render
from vgmae_jax.evals import protocols
from vgmae_jax.tracking import flow_fit
from vgmae_jax.tracking import flow_weights
from vgmae_jax.tracking import gauss_newton
from vgmae_jax.tracking import tile_weights

GAIN = np.array([0.7, 0.85, 1.2], np.float32)  # per channel


@pytest.fixture(scope='module')
def camera():
  return render.default_camera(height=SIZE, width=SIZE, fov_deg=90., tz=8.)


def lit_clip():
  """moving_clip with frame 1 under the gain (a lighting change)."""
  clip = moving_clip()
  return clip.at[1].multiply(jnp.asarray(GAIN))


def median_motion(means, camera):
  uv, _ = render.project_points(means, camera)
  return np.median(np.asarray(uv[1] - uv[0]), axis=0)


def test_pair_gain_is_the_lighting_change_under_the_true_flow(camera):
  g = grid_gaussians(camera, SHIFT)
  uv, _ = render.project_points(g['means'], camera)
  weights = flow_weights.window_weights(g['means'], g, camera)
  gain = gauss_newton.pair_gain(lit_clip(), weights, uv[1] - uv[0], SIZE,
                                SIZE)
  np.testing.assert_allclose(np.asarray(gain), 1. / GAIN, rtol=2e-3)
  # No lighting change: gain 1; the per-tile form gives the same estimate.
  camera2, r = random_gaussians(100, SIZE, SIZE, seed=4)
  disp = jnp.zeros((100, 2))
  dense = flow_weights.window_weights(jnp.stack([r['means']] * 2), r,
                                      camera2)
  tiled = tile_weights.window_weights(jnp.stack([r['means']] * 2), r,
                                      camera2, tile_size=16, capacity=100)
  clip = moving_clip()
  want = gauss_newton.pair_gain(clip, dense, disp, SIZE, SIZE)
  got = gauss_newton.pair_gain(clip, tiled, disp, SIZE, SIZE, tile_size=16)
  np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5)


def test_a_lighting_change_does_not_pull_the_fit_with_the_gain(camera):
  """From standing still, 10 Gauss-Newton steps recover the analytic
  motion under a 0.7 / 0.85 / 1.2 gain with `gain=True`; without it the
  same fit lands farther from it."""
  g = grid_gaussians(camera, np.zeros(2))
  fit = lambda gain: flow_fit.fit_window_motion(
      lit_clip(), g, camera, steps=10, solver='gauss_newton',
      weights_every=2, gain=gain)['means']
  with_gain = np.abs(median_motion(fit(True), camera) - SHIFT).max()
  without = np.abs(median_motion(fit(False), camera) - SHIFT).max()
  assert with_gain < 0.1, with_gain
  assert without > 2 * with_gain, (without, with_gain)


def test_gain_option_is_checked():
  with pytest.raises(ValueError, match=r"fit_gain: the per-pair gain is a "
                     r"Gauss-Newton option, got solver='adam'"):
    protocols.check_fit_options(steps=5, gain=True)
  with pytest.raises(ValueError, match=r"fit_gain: expected True or False, "
                     r"got 'yes'"):
    protocols.check_fit_options(steps=5, solver='gauss_newton', gain='yes')
  assert protocols.FAST_FIT['fit_gain'] is True


@pytest.mark.parametrize('num', [1, 2, 3, 8, 501])
def test_masked_median_is_nanmedian(num):
  """The sort-free median equals jnp.nanmedian exactly: odd and even
  counts, ties, signed zeros, magnitudes 1e-3 .. 1e2, an empty column."""
  rng = np.random.default_rng(num)
  values = rng.normal(size=(num, 4)) * rng.choice([1e-3, 1., 100.],
                                                  size=(num, 4))
  values[:, 3] = rng.integers(-2, 3, num)  # ties
  values[0, 0] = -0.0
  mask = rng.random((num, 4)) < 0.7
  mask[0, :3] = True
  mask[:, 2] = False if num > 2 else mask[:, 2]
  values, mask = jnp.asarray(values, jnp.float32), jnp.asarray(mask)
  got = gauss_newton.masked_median(values, mask)
  want = jnp.nanmedian(jnp.where(mask, values, jnp.nan), axis=0)
  np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
  np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6,
                             atol=0)


def test_damped_step_solves_the_damped_normal_equations():
  rng = np.random.default_rng(0)
  n = 6
  jac = rng.normal(size=(20, 2 * n))
  h = (jac.T @ jac).astype(np.float32)
  b = rng.normal(size=(n, 2)).astype(np.float32) * 1e-2
  diag = np.diag(h)
  damped = h + np.diag(gauss_newton.DAMPING * diag +
                       gauss_newton.RIDGE * diag.mean() + 1e-12)
  want = -np.linalg.solve(damped.astype(np.float64), b.reshape(-1))
  got = gauss_newton.damped_step(jnp.asarray(b),
                                 jnp.asarray(h.reshape(n, 2, n, 2)))
  assert np.max(np.abs(want)) < gauss_newton.MAX_STEP  # no clipping
  np.testing.assert_allclose(np.asarray(got).reshape(-1), want, rtol=1e-4,
                             atol=1e-6)


@pytest.mark.parametrize('pairs', [1, 3])
def test_map_pairs_is_vmap(pairs):
  """One pair runs unbatched, several vmapped: the same pytree either way."""
  rng = np.random.default_rng(pairs)
  frames = jnp.asarray(rng.random((pairs, 2, 8, 8, 3)), jnp.float32)
  weights = tile_weights.TileWeights(
      jnp.asarray(rng.integers(0, 5, (pairs, 2, 4, 3)), jnp.int32),
      jnp.asarray(rng.random((pairs, 2, 4, 16, 3)), jnp.float32))
  fn = lambda f, w, s: {'sum': jnp.sum(f) * s, 'ids': w.ids[0] + 1,
                        'w': w.weights[1] * s}
  scale = jnp.arange(1., pairs + 1.)
  got = gauss_newton.map_pairs(fn, frames, weights, scale)
  want = jax.vmap(fn)(frames, weights, scale)
  for key in want:
    assert got[key].shape == want[key].shape, key
    np.testing.assert_allclose(np.asarray(got[key]), np.asarray(want[key]),
                               rtol=1e-6, err_msg=key)
