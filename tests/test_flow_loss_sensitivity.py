"""The warping loss and the motion fit on cases where a single-point bug
changes the result by far more than the test's margin.

Scenes are those of tests/test_flow_loss.py (a smooth analytic texture
moved by SHIFT between two frames, a dense 16 x 16 grid of Gaussians); each
test says which bugs it catches and by how much (measured with the bug
applied by hand).
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vgmae_jax import render
from vgmae_jax.tracking import flow_fit
from vgmae_jax.train import flow_loss

import test_flow_loss as scenes


@pytest.fixture(scope='module')
def camera():
  return render.default_camera(height=scenes.SIZE, width=scenes.SIZE,
                               fov_deg=90., tz=8.)


def test_geometry_gets_no_gradient_under_a_wrong_motion(camera):
  """With a nonzero wrong motion, the rendering geometry still gets an
  exactly zero gradient and the means a nonzero one.

  The Gaussians are anisotropic, rotated and half transparent and move by
  half the true motion, so the rendered flow depends on their scales,
  rotations and opacities (at zero motion it does not: the flow is 0 for
  any weights).

  Would catch: removing the stop_gradient on the geometry in
  `clip_flow_loss` (gradients of 4e-5 to 8e-5 on scales, quats and
  opacities where the test requires exact zeros); a loss that stops moving
  the displacements (means gradient 9e-4).
  """
  g = scenes.grid_gaussians(camera, 0.5 * scenes.SHIFT)
  n = g['scales'].shape[0]
  g['scales'] = g['scales'] * jnp.asarray([1.6, 0.7, 1.0])
  g['quats'] = jnp.tile(jnp.asarray([[0.95, 0., 0., 0.31]]), (n, 1))
  g['opacities'] = jnp.full((n,), 0.6)
  grads = jax.grad(lambda g: flow_loss.clip_flow_loss(
      scenes.moving_clip(), g, camera))(g)
  for key in ('scales', 'quats', 'opacities'):
    np.testing.assert_array_equal(np.asarray(grads[key]), 0., err_msg=key)
  assert float(jnp.abs(grads['means']).max()) > 1e-4


def test_backward_term_scores_frame_t_plus_1(camera):
  """A moving clip whose Gaussians jump 5 image widths: every forward target
  leaves the image (no forward pixel counts) and frame 1's Gaussians render
  no backward flow, so the loss is exactly the backward term with zero
  flow, mean rho(I_0(p) - I_1(p)) over pixels and channels (0.094).

  Would catch: dropping the backward term (the loss becomes 0), swapping
  its source and target frames or its flow direction only where they
  matter, or normalising by the forward count alone.
  """
  clip = scenes.moving_clip()
  g = scenes.grid_gaussians(camera, np.array([5. * scenes.SIZE, 0.]))
  want = float(jnp.mean(flow_loss.charbonnier(clip[0] - clip[1])))
  assert want > 0.05
  np.testing.assert_allclose(float(flow_loss.clip_flow_loss(clip, g, camera)),
                             want, rtol=1e-5)


def test_render_objective_fits_frame_t_plus_1_not_frame_t(camera):
  """The 'render' fit (30 steps) must bring frame 1's render close to frame
  1 (0.30 x the initial MSE) and closer to frame 1 than to frame 0.

  Would catch: comparing the renders of frames 1 .. k - 1 with frames
  0 .. k - 2 (measured: 0.66 x the initial MSE, and the render then matches
  frame 0 better, 0.0037 vs 0.0122); an objective that does not move the
  offsets at all (1.0 x).
  """
  clip = scenes.moving_clip()
  g = scenes.grid_gaussians(camera, np.zeros(2))
  uv, _ = render.project_points(g['means'][0], camera)
  g['colors'] = jnp.asarray(scenes.texture(np.asarray(uv[:, 0]),
                                           np.asarray(uv[:, 1])), jnp.float32)
  white = jnp.ones(3)

  def mse(gaussians, frame):
    rendered = flow_fit.render_frames(gaussians, camera, white)[1]
    return float(jnp.mean((rendered - clip[frame])**2))

  fitted = flow_fit.fit_window_motion(clip, g, camera, steps=30,
                                      objective='render', background=white)
  assert mse(fitted, 1) < 0.45 * mse(g, 1), (mse(fitted, 1), mse(g, 1))
  assert mse(fitted, 1) < 0.8 * mse(fitted, 0), (mse(fitted, 1),
                                                 mse(fitted, 0))
