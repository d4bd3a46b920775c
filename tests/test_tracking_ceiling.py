"""The ground-truth-motion oracle (tools/tracking_ceiling.py)."""
import jax.numpy as jnp
import numpy as np
import pytest

from vgmae_jax import render
from vgmae_jax.data import photo_scenes
from vgmae_jax.tools import tracking_ceiling
from vgmae_jax.tracking import flow_fit
from vgmae_jax.tracking import windows

pytest.importorskip('skimage')

RES = 64


@pytest.fixture(scope='module')
def video():
  return photo_scenes.generate_video(photo_scenes.split_seed('validation', 0),
                                     split='validation', num_frames=4,
                                     resolution=RES, num_points=128,
                                     return_aux=True)


def test_true_displacements_follow_the_generators_tracks(video):
  # Points visible at frames 1 and 2, queried at their frame-1 pixel centre:
  # the oracle's motion must be the generator's own track step.
  aux = video['aux']
  pts, occ = video['points'] * RES, video['occluded']
  layer = aux['layer']
  s = 1
  col = np.clip(pts[:, s, 0].astype(int), 0, RES - 1)
  row = np.clip(pts[:, s, 1].astype(int), 0, RES - 1)
  # Away from layer boundaries (the pixel's 3x3 neighbourhood is one layer),
  # the layer at the pixel is the point's owner.
  pad = np.pad(layer[s], 1, mode='edge')
  same = np.all([pad[row + 1 + dy, col + 1 + dx] == layer[s][row, col]
                 for dy in (-1, 0, 1) for dx in (-1, 0, 1)], axis=0)
  keep = ~occ[:, s] & ~occ[:, s + 1] & same
  assert keep.sum() > 20
  disp, inside, _ = tracking_ceiling.true_displacements(
      aux['scene'], layer, s, pts[keep, s], RES, 2)
  assert inside.all()
  np.testing.assert_allclose(disp[0], 0.0)
  np.testing.assert_allclose(disp[1], pts[keep, s + 1] - pts[keep, s],
                             atol=1e-3)
  # A wrong start frame gives a different motion (the test can fail).
  wrong, _, _ = tracking_ceiling.true_displacements(
      aux['scene'], layer, s + 1, pts[keep, s], RES, 2)
  assert np.abs(wrong[1] - disp[1]).max() > 0.05


@pytest.mark.parametrize('mode', ['local', 'global'])
def test_oracle_gaussians_project_onto_the_true_motion(video, mode):
  camera = render.default_camera(16, 16)
  rng = np.random.default_rng(0)
  n = 24
  uv = rng.uniform(-4, 20, (n, 2))           # some centres outside
  depth = rng.uniform(6.0, 10.0, n)
  cam = np.stack([(uv[:, 0] - 8.) * depth / float(camera.fx),
                  (uv[:, 1] - 8.) * depth / float(camera.fy), depth], -1)
  means0 = cam - np.asarray(camera.translation)
  means = np.stack([means0, means0 + rng.normal(0, 0.1, (n, 3))]
                   ).astype(np.float32)
  g = {'means': jnp.asarray(means), 'scales': jnp.ones((n, 3)),
       'quats': jnp.tile(jnp.asarray([1., 0, 0, 0]), (n, 1)),
       'opacities': jnp.ones((n,))}
  aux = video['aux']
  out = tracking_ceiling.oracle_gaussians(g, aux['scene'], aux['layer'], 1,
                                       camera, mode)
  uv_new = np.asarray(render.project_points(out['means'], camera)[0])
  disp, inside, owner = tracking_ceiling.true_displacements(
      aux['scene'], aux['layer'], 1, uv_new[0], 16, 2)
  if mode == 'global':
    disp[1] = np.median(disp[1][inside & (owner < 0)], axis=0)
  np.testing.assert_allclose(uv_new[0], uv, atol=1e-3)
  np.testing.assert_allclose((uv_new[1] - uv_new[0])[inside], disp[1][inside],
                             atol=1e-3)
  # Centres outside the image keep their predicted motion.
  np.testing.assert_allclose(np.asarray(out['means'])[1][~inside],
                             means[1][~inside], atol=1e-6)
  assert (~inside).any() and inside.sum() > 5


def test_window_index_finds_every_window_start():
  camera = render.default_camera(8, 8)
  frames = np.random.default_rng(1).uniform(0, 1, (7, 32, 32, 3)).astype(
      np.float32)
  start_of = tracking_ceiling.window_index(frames, 3, camera)
  for s in windows.window_starts(7, 3):
    clip = windows.resize_video(jnp.asarray(frames[s:s + 3]), height=8,
                                width=8)
    assert start_of(clip) == s


def test_bad_betas_give_one_clear_error():
  with pytest.raises(Exception, match=r"--betas: expected a comma list of "
                     r"numbers in \[0, 1\], got '0.3,2'"):
    tracking_ceiling.parse_betas('0.3,2')
  assert tracking_ceiling.parse_betas('0.3, 0') == [0.3, 0.0]


def test_window_mse_rows_are_the_renders_errors(video):
  camera = render.default_camera(16, 16)
  rng = np.random.default_rng(2)
  n = 32
  means0 = np.concatenate([rng.uniform(-7, 7, (n, 2)), np.zeros((n, 1))], -1)
  g = {'means': jnp.asarray(np.stack([means0, means0 + 0.3]), jnp.float32),
       'scales': jnp.full((n, 3), 1.5), 'opacities': jnp.full((n,), 0.9),
       'quats': jnp.tile(jnp.asarray([1., 0, 0, 0]), (n, 1)),
       'colors': jnp.asarray(rng.uniform(0, 1, (2, n, 3)), jnp.float32)}
  fit = dict(g, means=g['means'].at[1].add(0.5))
  frames = video['video'].astype(np.float32) / 255.
  white = jnp.ones(3)
  rows = tracking_ceiling.window_mse(frames, {0: g, 2: g}, {('flow', 2): fit},
                                  video['aux']['scene'], video['aux']['layer'],
                                  camera, 2, white)
  clips = {s: np.asarray(windows.resize_video(jnp.asarray(frames[s:s + 2]),
                                              height=16, width=16))
           for s in (0, 2)}
  img = np.asarray(flow_fit.render_frames(g, camera, white))
  still = np.asarray(flow_fit.render_frames(
      dict(g, means=jnp.broadcast_to(g['means'][:1], (2, n, 3))), camera,
      white))
  moved = np.asarray(flow_fit.render_frames(fit, camera, white))
  mse = lambda a, b: np.mean((a - b)**2)
  np.testing.assert_allclose(rows['frame 0'], np.mean(
      [mse(img[0], clips[s][0]) for s in (0, 2)]), rtol=1e-5)
  np.testing.assert_allclose(rows['model'], np.mean(
      [mse(img[1], clips[s][1]) for s in (0, 2)]), rtol=1e-5)
  np.testing.assert_allclose(rows['static (frame 0 everywhere)'], np.mean(
      [mse(still[1], clips[s][1]) for s in (0, 2)]), rtol=1e-5)
  np.testing.assert_allclose(rows['model + flow fit'],
                             mse(moved[1], clips[2][1]), rtol=1e-5)
  assert set(rows) == {'frame 0', 'model', 'static (frame 0 everywhere)',
                       'oracle', 'model + flow fit'}
