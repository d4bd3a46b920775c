"""The warping loss on the rendered flow and the test-time motion fit."""
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from vgmae_jax import render
from vgmae_jax.tracking import flow_fit
from vgmae_jax.train import flow_loss
from vgmae_jax.train import losses

SIZE = 32
SHIFT = np.array([1.6, -0.9], np.float32)  # true motion, pixels (x, y)


def texture(x, y):
  """Smooth RGB texture [..., 3] at raster points (x, y)."""
  return np.stack([
      0.5 + 0.25 * np.sin(2 * np.pi * x / 11.) * np.cos(2 * np.pi * y / 13.),
      0.5 + 0.25 * np.sin(2 * np.pi * (x + y) / 9.),
      0.5 + 0.2 * np.cos(2 * np.pi * (x - 0.5 * y) / 15.)], -1)


def moving_clip():
  """[2, S, S, 3]: frame 1 is frame 0 moved by SHIFT (exact, analytic)."""
  c = np.arange(SIZE) + 0.5
  x, y = np.meshgrid(c, c)
  return jnp.asarray(np.stack([texture(x, y),
                               texture(x - SHIFT[0], y - SHIFT[1])]),
                     jnp.float32)


def grid_gaussians(camera, motion_px):
  """A dense opaque 16 x 16 grid moving by `motion_px` in frame 1."""
  c = (np.arange(16) + 0.5) * SIZE / 16
  u, v = np.meshgrid(c, c)
  uv = np.stack([u.ravel(), v.ravel()], -1)
  per_px = 8.0 / float(camera.fx)  # world units per pixel at depth 8
  world0 = np.concatenate([(uv - SIZE / 2) * per_px, np.zeros((256, 1))], -1)
  world1 = world0 + np.concatenate(
      [np.broadcast_to(motion_px, (256, 2)) * per_px, np.zeros((256, 1))], -1)
  n = len(uv)
  return {'means': jnp.asarray(np.stack([world0, world1]), jnp.float32),
          'scales': jnp.full((n, 3), 1.5 * per_px, jnp.float32),
          'quats': jnp.tile(jnp.array([[1., 0., 0., 0.]]), (n, 1)),
          'opacities': jnp.full((n,), 0.95, jnp.float32)}


@pytest.fixture(scope='module')
def camera():
  return render.default_camera(height=SIZE, width=SIZE, fov_deg=90.,
                               tz=8.)


def test_loss_is_lowest_at_the_true_motion(camera):
  clip = moving_clip()
  loss = lambda m: float(flow_loss.clip_flow_loss(
      clip, grid_gaussians(camera, m), camera))
  at_truth = loss(SHIFT)
  for wrong in (np.zeros(2), 0.5 * SHIFT, 1.5 * SHIFT, -SHIFT,
                SHIFT + np.array([0.7, 0.])):
    assert at_truth < 0.6 * loss(wrong), (wrong, at_truth, loss(wrong))
  # Bilinear interpolation of a smooth texture: small but not zero.
  assert at_truth < 0.01


def test_gradient_moves_displacements_only(camera):
  clip = moving_clip()
  g = grid_gaussians(camera, np.zeros(2))
  grads = jax.grad(lambda g: flow_loss.clip_flow_loss(clip, g, camera))(g)
  # Geometry of the rendering frame is held fixed.
  for key in ('scales', 'quats', 'opacities'):
    np.testing.assert_array_equal(np.asarray(grads[key]), 0.)
  # Descending the gradient moves frame 1 along the true motion (x right,
  # y down in both pixels and world), and frame 0 the other way.
  step = -np.asarray(grads['means']).mean(axis=1)[:, :2]
  assert np.dot(step[1], SHIFT) > 0 and np.dot(step[0], SHIFT) < 0


def test_targets_outside_the_image_are_left_out(camera):
  # A still clip, Gaussians jumping 5 image widths: every forward target
  # leaves the image (a clamped border sample would cost ~0.1), and frame 1's
  # Gaussians render no backward flow, where the still frames agree.
  clip = jnp.stack([moving_clip()[0]] * 2)
  g = grid_gaussians(camera, np.array([5. * SIZE, 0.]))
  assert float(flow_loss.clip_flow_loss(clip, g, camera)) == 0.


def test_batched_loss_is_the_mean_of_clips(camera):
  clips = jnp.stack([moving_clip(), moving_clip()[::-1]])
  gs = [grid_gaussians(camera, SHIFT), grid_gaussians(camera, -SHIFT)]
  batch = jax.tree.map(lambda a, b: jnp.stack([a, b]), *gs)
  want = np.mean([float(flow_loss.clip_flow_loss(c, g, camera))
                  for c, g in zip(clips, gs)])
  np.testing.assert_allclose(float(flow_loss.flow_loss(clips, batch, camera)),
                             want, rtol=1e-5)


def test_frame_count_mismatch_is_an_error(camera):
  g = grid_gaussians(camera, SHIFT)
  with pytest.raises(ValueError, match=r'video: expected \[T, H, W, 3\]'):
    flow_loss.clip_flow_loss(moving_clip()[:1], g, camera)


def test_fit_recovers_the_motion_from_standing_still(camera):
  clip = moving_clip()
  g = grid_gaussians(camera, np.zeros(2))
  fitted = flow_fit.fit_window_motion(clip, g, camera, steps=60, lr=0.1)
  uv, _ = render.project_points(fitted['means'], camera)
  disp = np.asarray(uv[1] - uv[0])
  np.testing.assert_array_equal(np.asarray(fitted['means'][0]),
                                np.asarray(g['means'][0]))
  inner = np.all(np.abs(np.asarray(uv[0]) - SIZE / 2) < SIZE / 4, axis=-1)
  err = np.linalg.norm(disp[inner] - SHIFT, axis=-1)
  assert np.median(err) < 0.25, np.median(err)
  for key in ('scales', 'quats', 'opacities'):
    assert fitted[key] is g[key]


def test_fit_with_zero_steps_changes_nothing(camera):
  g = grid_gaussians(camera, SHIFT)
  out = flow_fit.fit_window_motion(moving_clip(), g, camera, steps=0)
  assert out['means'] is g['means']


def test_shift_means_is_an_image_plane_shift(camera):
  means = jnp.array([[1.0, -2.0, 0.5], [0.0, 0.0, -3.0]])
  moved = flow_fit.shift_means(means, jnp.array([[2., 1.], [-1., 3.]]),
                               camera)
  uv0, z0 = render.project_points(means, camera)
  uv1, z1 = render.project_points(moved, camera)
  np.testing.assert_allclose(np.asarray(uv1 - uv0), [[2., 1.], [-1., 3.]],
                             atol=1e-4)
  np.testing.assert_allclose(np.asarray(z1), np.asarray(z0), atol=1e-6)


@pytest.mark.parametrize('kwargs, match', [
    (dict(steps=-1), 'steps: expected >= 0, got -1'),
    (dict(steps=5, lr=0.), 'lr: expected > 0, got 0'),
])
def test_fit_bad_settings(camera, kwargs, match):
  with pytest.raises(ValueError, match=match):
    flow_fit.fit_window_motion(moving_clip(), grid_gaussians(camera, SHIFT),
                               camera, **kwargs)


def test_fit_clip_of_the_wrong_size(camera):
  with pytest.raises(ValueError, match=r'clip: expected shape \[k, S_h, S_w, '
                     r'3\] = \(2, 32, 32, 3\).*got \(2, 16, 16, 3\)'):
    flow_fit.fit_window_motion(jnp.zeros((2, 16, 16, 3)),
                               grid_gaussians(camera, SHIFT), camera, steps=3)


def test_loss_fn_adds_the_weighted_flow_loss(camera):
  cfg = ml_collections.ConfigDict(dict(
      loss_pyramid_levels=1, flow_loss_weight=0.5, num_frames=2,
      image_size=SIZE, camera_fov_deg=90., camera_tz=8., render_tile_size=16,
      gaussian_motion_weight=0., flow_photometric='charbonnier',
      flow_occlusion_mask=False, flow_normalize=False))
  fn = losses.make_loss_fn('vgmae', cfg)
  video = moving_clip()[None]
  g = jax.tree.map(lambda a: a[None], grid_gaussians(camera, 0.5 * SHIFT))
  render_out = jnp.clip(video + 0.05, 0., 1.)
  loss, metrics = fn({'render': render_out}, {'gaussians': g},
                     {'video': video})
  flow = float(flow_loss.flow_loss(video, g, camera))
  assert flow > 0.
  np.testing.assert_allclose(float(metrics['loss_flow']), flow, rtol=1e-6)
  np.testing.assert_allclose(float(loss), float(metrics['loss_rgb']) +
                             0.5 * flow, rtol=1e-6)
  plain = losses.make_loss_fn('vgmae', ml_collections.ConfigDict(
      dict(cfg, flow_loss_weight=0.)))
  assert 'loss_flow' not in plain({'render': render_out}, {},
                                  {'video': video})[1]
  with pytest.raises(ValueError, match='config.model.flow_loss_weight: '
                     'expected >= 0, got -1.0'):
    losses.make_loss_fn('vgmae', ml_collections.ConfigDict(
        dict(cfg, flow_loss_weight=-1.)))


def test_render_objective_fits_the_reconstruction(camera):
  clip = moving_clip()
  g = grid_gaussians(camera, np.zeros(2))
  uv, _ = render.project_points(g['means'][0], camera)
  g['colors'] = jnp.asarray(texture(np.asarray(uv[:, 0]),
                                    np.asarray(uv[:, 1])), jnp.float32)
  white = jnp.ones(3)
  mse = lambda gs: float(jnp.mean(
      (flow_fit.render_frames(gs, camera, white)[1] - clip[1])**2))
  fitted = flow_fit.fit_window_motion(clip, g, camera, steps=30,
                                      objective='render', background=white)
  assert mse(fitted) < 0.7 * mse(g)
  with pytest.raises(ValueError, match="background: objective='render'"):
    flow_fit.fit_window_motion(clip, g, camera, steps=3, objective='render')
  no_colors = {k: v for k, v in g.items() if k != 'colors'}
  with pytest.raises(ValueError, match=r"missing keys \['colors'\]"):
    flow_fit.fit_window_motion(clip, no_colors, camera, steps=3,
                               objective='render', background=white)
  with pytest.raises(ValueError, match='objective: expected one of'):
    flow_fit.fit_window_motion(clip, g, camera, steps=3, objective='mse')
