"""The fit's frame smoothing (`fit_smooth`): the blur itself, and that it
keeps sensor noise from pulling the fitted flow."""
import jax.numpy as jnp
import numpy as np
import pytest

from test_fit_gain import median_motion
from test_flow_loss import grid_gaussians
from test_flow_loss import moving_clip
from test_flow_loss import SHIFT
from test_flow_loss import SIZE
from vgmae_jax import render
from vgmae_jax.data import transforms
from vgmae_jax.evals import protocols
from vgmae_jax.tracking import flow_fit
from vgmae_jax.tracking import flow_weights


def blur_reference(image, sigma):
  """Direct 2-D convolution of one [H, W] image with the separable
  Gaussian (float64, edge pixels repeated)."""
  taps = transforms.gaussian_taps(sigma).astype(np.float64)
  r = len(taps) // 2
  kernel = np.outer(taps, taps)
  padded = np.pad(image, r, mode='edge')
  out = np.zeros_like(image, np.float64)
  for i in range(2 * r + 1):
    for j in range(2 * r + 1):
      out += kernel[i, j] * padded[i:i + image.shape[0], j:j + image.shape[1]]
  return out


def test_kernel_is_a_normalised_gaussian_of_the_given_sigma():
  for sigma in (1.0, 1.7, 2.5):
    taps = transforms.gaussian_taps(sigma).astype(np.float64)
    x = np.arange(len(taps)) - len(taps) // 2
    assert len(taps) == 2 * np.ceil(3 * sigma) + 1
    assert abs(taps.sum() - 1) < 1e-6
    np.testing.assert_allclose(taps, taps[::-1])
    # Sampled at whole pixels and cut at 3 sigma: the variance is sigma^2
    # to 3 % for sigma >= 1.
    np.testing.assert_allclose((taps * x**2).sum(), sigma**2, rtol=0.03)


def test_smooth_frames_is_the_2d_blur_and_keeps_constants_and_ramps():
  rng = np.random.default_rng(0)
  frames = rng.uniform(size=(2, 12, 15, 3)).astype(np.float32)
  got = np.asarray(flow_weights.smooth_frames(frames, 1.3))
  for t in range(2):
    for c in range(3):
      np.testing.assert_allclose(got[t, ..., c],
                                 blur_reference(frames[t, ..., c], 1.3),
                                 atol=2e-6)
  assert np.array_equal(np.asarray(flow_weights.smooth_frames(frames, 0.0)),
                        frames)
  np.testing.assert_allclose(
      np.asarray(flow_weights.smooth_frames(np.full((9, 9, 3), 0.4), 2.0)),
      0.4, atol=1e-6)
  # A linear ramp is unchanged away from the border (symmetric taps).
  ramp = np.broadcast_to(np.arange(20.)[None, :, None], (20, 20, 1))
  out = np.asarray(flow_weights.smooth_frames(ramp.astype(np.float32), 1.0))
  np.testing.assert_allclose(out[3:-3, 3:-3], ramp[3:-3, 3:-3], atol=1e-4)


@pytest.mark.parametrize('solver', ['gauss_newton', 'adam'])
def test_smoothing_keeps_noise_from_pulling_the_fit(solver):
  """Both frames under i.i.d. noise (sd 0.15): from standing still, the
  fit with frames blurred by sigma = 1 px lands nearer the analytic motion
  than the same fit on the raw frames."""
  camera = render.default_camera(height=SIZE, width=SIZE, fov_deg=90.,
                                 tz=8.)
  noise = np.random.default_rng(3).normal(0, 0.15, (2, SIZE, SIZE, 3))
  clip = moving_clip() + jnp.asarray(noise, jnp.float32)
  g = grid_gaussians(camera, np.zeros(2))
  steps = dict(gauss_newton=dict(steps=10, weights_every=2),
               adam=dict(steps=80, weights_every=0))[solver]
  fit = lambda smooth: flow_fit.fit_window_motion(
      clip, g, camera, solver=solver, smooth=smooth, **steps)['means']
  err = lambda smooth: np.abs(median_motion(fit(smooth), camera)
                              - SHIFT).max()
  smoothed, raw = err(1.0), err(0.0)
  assert smoothed < 0.5 * raw, (smoothed, raw)


def test_smooth_option_is_checked():
  for bad in (-0.5, 9.0, True, 'big'):
    with pytest.raises(ValueError, match=r'fit_smooth: expected a blur '
                       r'sigma in \[0, 8.0\] pixels, got'):
      protocols.check_fit_options(steps=5, smooth=bad)
  with pytest.raises(ValueError, match=r'sigma: expected > 0, got -1.0'):
    transforms.gaussian_taps(-1.0)
