"""Per-frame cameras: the pose parametrisation, the renderer's gradients with
respect to the camera, tracking under a moving camera, and the model option
(`model.camera_motion = 'pose'`)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests import tiny_configs
from vgmae_jax import models
from vgmae_jax import render
from vgmae_jax.models import camera_motion
from vgmae_jax.models import vgmae
from vgmae_jax.tracking import zero_shot
from vgmae_jax.train import losses


def test_axis_angle_is_rodrigues_and_smooth_at_zero():
  """Catches a wrong sign or axis order of the cross-product matrix, a
  missing K^2 term, or a NaN gradient at the identity (where every
  zero-initialised camera starts)."""
  theta = 0.3
  for axis, expected in (
      (2, [[np.cos(theta), -np.sin(theta), 0], [np.sin(theta),
                                                np.cos(theta), 0],
           [0, 0, 1]]),
      (0, [[1, 0, 0], [0, np.cos(theta), -np.sin(theta)],
           [0, np.sin(theta), np.cos(theta)]])):
    rotvec = np.zeros(3, np.float32)
    rotvec[axis] = theta
    np.testing.assert_allclose(
        render.camera.axis_angle_to_rotation(jnp.asarray(rotvec)), expected,
        atol=1e-6)
  r = render.camera.axis_angle_to_rotation(jnp.asarray([0.1, -0.2, 0.25]))
  np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-6)
  np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-6)
  grad = jax.jacobian(render.camera.axis_angle_to_rotation)(jnp.zeros(3))
  assert np.all(np.isfinite(grad))
  # d R / d r_z at 0 is the generator of rotations about z.
  np.testing.assert_allclose(grad[..., 2],
                             [[0, -1, 0], [1, 0, 0], [0, 0, 0]], atol=1e-6)


def test_posed_camera_zero_pose_is_the_base_camera():
  """Catches a pose that moves the camera at zero (the model's start must be
  the paper's static camera) or a zoom about the wrong point."""
  base = render.default_camera(32, 32, 90.0, 8.0)
  cams = render.posed_camera(base, jnp.zeros((2, 3)), jnp.zeros((2, 3)),
                             jnp.zeros((2,)))
  points = jnp.asarray([[1.0, -2.0, 0.5], [-3.0, 0.2, 1.0]])
  uv0, z0 = render.project_points(points, base)
  for t in range(2):
    uv, z = render.project_points(points, render.frame_camera(cams, t))
    np.testing.assert_array_equal(uv, uv0)
    np.testing.assert_array_equal(z, z0)
  zoom = render.posed_camera(base, jnp.zeros(3), jnp.zeros(3),
                             jnp.log(1.5))
  uv, _ = render.project_points(points, zoom)
  centre = jnp.asarray([16.0, 16.0])
  np.testing.assert_allclose(uv - centre, 1.5 * (uv0 - centre), rtol=1e-5)


def _plane_gaussians(num_side=12, extent=9.0, size=0.9, opacity=0.95):
  """A grid of Gaussians tiling the plane at world z = 0 (depth 8); `size`
  is their standard deviation in grid spacings."""
  xs = np.linspace(-extent, extent, num_side)
  gx, gy = np.meshgrid(xs, xs)
  n = gx.size
  means = np.stack([gx.ravel(), gy.ravel(), np.zeros(n)], -1)
  rng = np.random.default_rng(0)
  return dict(
      means=jnp.asarray(means, jnp.float32),
      scales=jnp.full((n, 3), size * (xs[1] - xs[0]), jnp.float32),
      quats=jnp.tile(jnp.asarray([[1., 0., 0., 0.]]), (n, 1)),
      opacities=jnp.full((n,), opacity, jnp.float32),
      colors=jnp.asarray(rng.uniform(0, 1, (n, 3)), jnp.float32))


def test_renderer_gradient_with_respect_to_the_camera_pose():
  """d(render)/d(pose) of a posed camera against central differences.

  Catches a camera path cut by stop_gradient (zero gradient), a wrong
  projection Jacobian through the rotation, translation or focal scale."""
  g = _plane_gaussians(num_side=4, extent=6.0)
  # Distinct depths (0.27 apart): the small rotations of the differences
  # below cannot reorder them, so the loss is smooth there.
  depths = np.random.default_rng(3).permutation(np.linspace(-2, 2, 16))
  g['means'] = g['means'].at[:, 2].set(jnp.asarray(depths, jnp.float32))
  base = render.default_camera(16, 16, 90.0, 8.0)
  weights = jnp.asarray(
      np.random.default_rng(1).normal(size=(16, 16, 3)), jnp.float32)

  def loss(pose):
    cam = camera_motion.cameras_from_pose(base, pose)
    img = render.render(g['means'], g['scales'], g['quats'], g['opacities'],
                        g['colors'], cam, jnp.ones(3))['image']
    return jnp.sum(img * weights)

  pose = jnp.asarray([0.02, -0.03, 0.05, 0.3, -0.2, 0.1, 0.04], jnp.float32)
  grad = np.asarray(jax.grad(loss)(pose))
  eps = 5e-3
  numeric = np.asarray([
      (loss(pose.at[i].add(eps)) - loss(pose.at[i].add(-eps))) / (2 * eps)
      for i in range(7)])
  assert np.all(np.abs(grad) > 1e-2), grad   # every channel moves the image
  np.testing.assert_allclose(grad, numeric, rtol=0.05, atol=0.05)


@pytest.mark.parametrize('motion', ['pan', 'zoom', 'roll'])
def test_moving_camera_over_a_plane_is_tracked_exactly(motion):
  """Static Gaussians on a textured plane, the camera panning / zooming /
  rolling: zero-shot tracks of points on the plane follow its exact image
  motion (their projections under each frame's camera). The points are
  Gaussian centres, the Gaussians small and opaque, and the tracker follows
  its anchors (beta = 1: the normalised weighted mean of the anchors' next
  positions), so the update is exact there (flow advection, beta = 0, is
  not: the rendered flow is sum_i w_i d_i, short of d where coverage is
  below 1, and a blend of neighbours' displacements in a zoom or roll).

  Catches displacements taken under one camera for both frames (the tracks
  would stand still), weights rendered under the wrong frame's camera (the
  point would read a neighbour's motion), a pose applied with the wrong sign
  or about the wrong centre."""
  g = _plane_gaussians(num_side=15, extent=9.0, size=0.2, opacity=0.99)
  base = render.default_camera(64, 64, 90.0, 8.0)
  frames = 4
  t = jnp.arange(frames, dtype=jnp.float32)
  pose = jnp.zeros((frames, 7))
  if motion == 'pan':
    pose = pose.at[:, 3].set(0.6 * t).at[:, 4].set(-0.4 * t)
  elif motion == 'zoom':
    pose = pose.at[:, 6].set(0.06 * t)
  else:
    pose = pose.at[:, 2].set(0.06 * t)
  cams = camera_motion.cameras_from_pose(base, pose)
  means = jnp.broadcast_to(g['means'], (frames,) + g['means'].shape)
  picked = np.random.default_rng(2).choice(
      np.flatnonzero((np.abs(g['means'][:, 0]) < 5) &
                     (np.abs(g['means'][:, 1]) < 5)), 12, replace=False)
  world = np.asarray(g['means'])[picked]
  query_xy = np.asarray(render.project_points(jnp.asarray(world), base)[0])
  queries = np.concatenate([np.zeros((12, 1), np.float32),
                            query_xy[:, ::-1]], 1)
  tracks, occluded = zero_shot.track_zero_shot(
      means, g['scales'], g['quats'], g['opacities'], cams, queries, beta=1.0)
  expected = np.stack([np.asarray(render.project_points(
      jnp.asarray(world), render.frame_camera(cams, i))[0])
                       for i in range(frames)], 1)
  moved = np.abs(expected[:, -1] - expected[:, 0]).max()
  assert moved > 2.0, moved   # the camera motion is not negligible
  assert not np.any(np.asarray(occluded))
  err = np.abs(np.asarray(tracks) - expected).max()
  assert err < 0.05, err


def _pose_model(camera='pose', **model_overrides):
  config = tiny_configs.tiny_config()
  with config.unlocked():
    config.model.image_size = 32
    config.model.num_gaussians = 16
    config.model.camera_motion = camera
    config.model.flow_loss_weight = 0.5
    for k, v in model_overrides.items():
      config.model[k] = v
  model = models.create_model('vgmae', config.model)
  video = jax.random.uniform(jax.random.PRNGKey(1), (2, 2, 32, 32, 3))
  params = tiny_configs.init_params(
      model, {'params': jax.random.PRNGKey(0),
              'masking': jax.random.PRNGKey(1)}, video, train=False)['params']
  return config, model, params, video


def test_pose_model_starts_static_and_learns_the_camera_from_the_flow_loss():
  """camera_motion='pose': every frame's camera is the paper's at init, the
  render uses the per-frame cameras, and the warping loss sends gradient
  into the camera head.

  Catches a camera head that is not zero-initialised (the run would not
  start from the static camera), cameras computed but not used by the
  renderer or the warping loss (zero gradient into the head)."""
  config, model, params, video = _pose_model()
  assert params['camera_head']['kernel'].shape == (
      params['camera_embed'].shape[-1], camera_motion.NUM_POSE_CHANNELS)
  out, aux = model.apply({'params': params}, video, train=False,
                         rngs={'masking': jax.random.PRNGKey(2)})
  base = vgmae.make_camera(config.model)
  assert aux['camera'].fx.shape == (2, 2)
  np.testing.assert_array_equal(aux['camera_pose'], 0.0)
  np.testing.assert_allclose(aux['camera'].translation,
                             np.broadcast_to(base.translation, (2, 2, 3)))
  loss_fn = losses.make_loss_fn('vgmae', config.model)

  def loss(p):
    out, aux = model.apply({'params': p}, video, train=False,
                           rngs={'masking': jax.random.PRNGKey(2)})
    return loss_fn(out, aux, {'video': video})[0]

  grads = jax.grad(loss)(params)
  assert float(jnp.linalg.norm(grads['camera_head']['kernel'])) > 1e-3
  # A non-zero pose changes the render (the renderer uses the cameras).
  moved = jax.tree.map(lambda x: x, params)
  moved['camera_head'] = {'kernel': 0.05 * jax.random.normal(
      jax.random.PRNGKey(3), params['camera_head']['kernel'].shape)}
  out2, _ = model.apply({'params': moved}, video, train=False,
                        rngs={'masking': jax.random.PRNGKey(2)})
  np.testing.assert_array_equal(out2['render'][:, 0], out['render'][:, 0])
  assert float(jnp.max(jnp.abs(out2['render'][:, 1] -
                               out['render'][:, 1]))) > 1e-2


def test_camera_motion_option_is_checked():
  """A typo in model.camera_motion fails with one line naming the field."""
  with pytest.raises(ValueError, match='model.camera_motion'):
    _pose_model(camera='poses')


def test_per_frame_camera_model_in_the_evaluator_predictor():
  """A pose model's predictor returns each window's cameras, in window
  groups as one window at a time, and the same tracks either way; a fit
  asked of it is refused in one line (the fit has one shared camera).

  Catches: group outputs sliced per key (a Camera is a pytree, not an
  array), cameras dropped by the grouped path (tracks under the shared
  camera instead), or a fit silently run under the wrong camera."""
  from vgmae_jax.evals import protocols  # pylint: disable=g-import-not-at-top
  from vgmae_jax.tracking import windows  # pylint: disable=g-import-not-at-top
  config, model, params, _ = _pose_model()
  moved = dict(params, camera_head={'kernel': 0.05 * jax.random.normal(
      jax.random.PRNGKey(3), params['camera_head']['kernel'].shape)})
  video = np.asarray(jax.random.uniform(jax.random.PRNGKey(4),
                                        (5, 32, 32, 3)))
  queries = np.asarray([[0., 10., 12.], [2., 20., 8.], [4., 16., 16.]],
                       np.float32)
  camera = vgmae.make_camera(config.model)
  tracks = {}
  for group in (1, 2):
    predictor = protocols.make_gaussian_predictor(model, moved,
                                                  fit_window_group=group)
    one = predictor(video[:2])
    assert one['camera'].fx.shape == (2,)
    assert float(jnp.max(jnp.abs(one['camera'].translation[1] -
                                 one['camera'].translation[0]))) > 1e-4
    tracks[group] = windows.track_long_video(video, queries, predictor,
                                             camera, window=2, beta=0.0)
  np.testing.assert_allclose(tracks[2][0], tracks[1][0], atol=1e-4)
  np.testing.assert_array_equal(tracks[2][1], tracks[1][1])
  with pytest.raises(ValueError, match=r"fit_steps=5, fit_coarse_steps=0: "
                     'the test-time fit moves the Gaussians under one '
                     "shared camera; this model has "
                     "model.camera_motion='pose'"):
    protocols.make_gaussian_predictor(model, moved, fit_steps=5)


def test_gaussian_motion_prior_adds_its_weighted_term():
  """gaussian_motion_weight adds w * mean Charbonnier(delta-means).

  Catches the prior computed on the wrong array or never added."""
  config, model, params, video = _pose_model()
  with config.unlocked():
    config.model.gaussian_motion_weight = 2.0
  out, aux = model.apply({'params': params}, video, train=False,
                         rngs={'masking': jax.random.PRNGKey(2)})
  aux = dict(aux, delta_means=jnp.full_like(aux['delta_means'], 0.5))
  with_prior, metrics = losses.make_loss_fn('vgmae', config.model)(
      out, aux, {'video': video})
  with config.unlocked():
    config.model.gaussian_motion_weight = 0.0
  without, _ = losses.make_loss_fn('vgmae', config.model)(
      out, aux, {'video': video})
  expected = float(np.sqrt(0.25 + 1e-6) - 1e-3)
  np.testing.assert_allclose(metrics['loss_motion'], expected, rtol=1e-5)
  np.testing.assert_allclose(with_prior - without, 2.0 * expected, rtol=1e-4)


def test_camera_path_maps_each_view_into_frame_0():
  """A pan by tau_x = +1 world unit at depth 8 shifts the scene right by
  fx / 8 px, so frame 1's view centre lies 4 px LEFT of frame 0's (64 px,
  fx = 32); a 2x zoom halves the view about its centre.

  Catches rays cast with the wrong rotation (R instead of R^T) or the view
  mapped with the wrong camera."""
  base = render.default_camera(64, 64, 90.0, 8.0)
  pose = jnp.zeros((3, 7)).at[1, 3].set(1.0).at[2, 6].set(np.log(2.0))
  path = np.asarray(camera_motion.camera_path(
      camera_motion.cameras_from_pose(base, pose), base))
  np.testing.assert_allclose(path[0], [[32, 32], [0, 0], [64, 0], [64, 64],
                                       [0, 64]], atol=1e-4)
  np.testing.assert_allclose(path[1], path[0] - [4.0, 0.0], atol=1e-4)
  np.testing.assert_allclose(path[2], 32 + 0.5 * (path[0] - 32), atol=1e-4)
  roll = camera_motion.camera_path(camera_motion.cameras_from_pose(
      base, jnp.zeros((1, 7)).at[0, 2].set(np.pi / 2)), base)
  # A quarter roll (R = Rz(90 deg), world-to-camera) turns the view's corners
  # a quarter turn: its top-left corner sees the world point R^T (-1, -1) =
  # (-1, +1) directions, frame 0's bottom-left corner.
  np.testing.assert_allclose(np.asarray(roll)[0, 1], [0, 64], atol=1e-3)
