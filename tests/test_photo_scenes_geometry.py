"""Real-photo videos: non-square frames and the camera's rotation.

The other photo tests use square frames and small camera rotations, where an
aspect-ratio slip or a transposed rotation moves tracks by a fraction of a
pixel. These tests use frames twice as wide as tall (and the reverse), and
check the camera warps exactly.
"""
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip('skimage')
pytest.importorskip('sklearn')

# pylint: disable=g-import-not-at-top,wrong-import-position
from vgmae_jax.data import photo_scenes
from vgmae_jax.data import photo_warps
from vgmae_jax.render import rendered_flow


@pytest.mark.parametrize('height, width', [(48, 96), (96, 48)])
def test_non_square_tracks_are_tapvid_normalised(height, width):
  """Tracks are (u / W, v / H): at its query frame every track sits on the
  pixel centre it was sampled at, and along visible tracks the colour stays
  that of the query frame (mean 0.013 measured, interpolation only).

  Would catch: dropping the aspect factor of the output y (y = v / W:
  measured 0.25 / 0.5 px off the pixel grid at the query frame, colour
  error 0.10 / 0.04), or an aspect slip in the camera's or sprites' warps.
  """
  ex = photo_scenes.generate_video(3, split='train',
                                   resolution=(height, width), num_frames=8,
                                   num_points=128, edge='hard',
                                   return_aux=True)
  assert ex['video'].shape == (8, height, width, 3)
  tq = ex['aux']['query_frame']
  n = len(tq)
  xy = ex['points'].astype(np.float64) * [width, height]
  at_query = xy[np.arange(n), tq] - 0.5   # pixel (i, j) centre: (j, i) here
  np.testing.assert_allclose(at_query, np.round(at_query), atol=1e-3)
  assert (at_query >= 0).all() and (at_query < [width, height]).all()
  video = jnp.asarray(ex['video'].astype(np.float32) / 255.)
  points = jnp.asarray(xy, jnp.float32)
  samples = np.stack([np.asarray(rendered_flow.bilinear_sample(
      video[t], points[:, t])) for t in range(video.shape[0])])  # [T, N, 3]
  reference = samples[tq, np.arange(n)]
  errors = np.abs(samples - reference[None]).mean(-1).T[~ex['occluded']]
  assert len(errors) > 500
  assert errors.mean() < 0.025 and np.median(errors) < 0.01, (
      errors.mean(), np.median(errors))


def test_camera_warps_are_inverse_and_rotate_counterclockwise():
  """`camera_to_photo` and `photo_to_camera` are exact inverses under a large
  rotation (0.7 rad) and zoom, for tall frames; `rot(a)` maps (1, 0) to
  (cos a, sin a), and a point right of the view centre lands at
  centre + s * (cos theta, sin theta) * distance on the photo.

  Would catch: a transposed rotation in either camera warp (the round trip
  then rotates by 2 theta: 0.1 width units off here) or in `rot` itself
  (the convention check), and an aspect slip in the view centre.
  """
  cam = {'centre': np.array([[120., 80.], [60., 140.]]),
         'theta': np.array([0.7, -0.4]), 'zoom': np.array([1.3, 0.8]),
         'view': 50.}
  aspect = 1.5
  rng = np.random.default_rng(0)
  x = rng.uniform(0., 1., (2, 64))
  y = rng.uniform(0., aspect, (2, 64))
  t = np.array([[0], [1]])
  px, py = photo_warps.camera_to_photo(cam, t, x, y, aspect)
  back_x, back_y = photo_warps.photo_to_camera(cam, t, px, py, aspect)
  np.testing.assert_allclose(back_x, x, atol=1e-9)
  np.testing.assert_allclose(back_y, y, atol=1e-9)
  a = 0.3
  np.testing.assert_allclose(photo_warps.rot(np.float64(a)) @ [1., 0.],
                             [np.cos(a), np.sin(a)], atol=1e-12)
  px, py = photo_warps.camera_to_photo(cam, 0, np.float64(0.5 + 0.2),
                                       np.float64(0.5 * aspect), aspect)
  s = 1.3 * 50.
  np.testing.assert_allclose(
      [px, py], [120. + s * 0.2 * np.cos(0.7), 80. + s * 0.2 * np.sin(0.7)],
      atol=1e-9)
