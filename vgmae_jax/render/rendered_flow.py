"""Rendered one-step flow of moving Gaussians, and sampling it at points.

The zero-shot tracker (`tracking/zero_shot.py`) and the warping loss
(`train/flow_loss.py`) both read the flow F^t(p) = sum_i w_i^t(p) d_i^t: the
projected per-Gaussian displacements d_i^t rendered as a 2-channel colour
with frame t's Gaussians over a black background (w_i = alpha_i T_i, the
compositing weights). Forward (to frame t + 1) and backward (to frame t - 1)
displacements are one 4-channel render per frame.

Coordinates: (x, y) raster pixels, pixel (row i, col j) has its centre at
(j + 0.5, i + 0.5), the image spans [0, W] x [0, H] (docs/conventions.md).
"""

from typing import Any

import jax
import jax.numpy as jnp

from vgmae_jax.render import camera as camera_lib
from vgmae_jax.render import splat

Array = Any

# `normalize`d flow divides by alpha = sum_i w_i; below this (a pixel no
# Gaussian reaches) the division would only amplify rounding.
NORMALIZE_MIN_ALPHA = 1e-4


def bilinear_sample(image: Array, points: Array) -> Array:
  """Samples an image bilinearly at sub-pixel raster points.

  Args:
    image: [H, W, C] float.
    points: [P, 2] (x, y) raster pixels; pixel (i, j) has its centre at
      (j + 0.5, i + 0.5). Points outside are clamped to the border pixels.

  Returns:
    [P, C] interpolated values.
  """
  height, width = image.shape[:2]
  u = jnp.clip(points[:, 0] - 0.5, 0.0, width - 1.0)
  v = jnp.clip(points[:, 1] - 0.5, 0.0, height - 1.0)
  j0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, max(width - 2, 0))
  i0 = jnp.clip(jnp.floor(v).astype(jnp.int32), 0, max(height - 2, 0))
  j1 = jnp.minimum(j0 + 1, width - 1)
  i1 = jnp.minimum(i0 + 1, height - 1)
  fu = (u - j0)[:, None]
  fv = (v - i0)[:, None]
  top = image[i0, j0] * (1 - fu) + image[i0, j1] * fu
  bottom = image[i1, j0] * (1 - fu) + image[i1, j1] * fu
  return top * (1 - fv) + bottom * fv


def inside_image(points: Array, height: int, width: int) -> Array:
  """True where (x, y) points [..., 2] lie in [0, W] x [0, H] (bool [...])."""
  x, y = points[..., 0], points[..., 1]
  return (x >= 0) & (x <= width) & (y >= 0) & (y <= height)


def flow_fields(means: Array, scales: Array, quats: Array, opacities: Array,
                camera: camera_lib.Camera, *, normalize: bool = False) -> Array:
  """Renders forward and backward one-step flow for every frame.

  Args:
    means: [T, N, 3] integrated world-space means.
    scales: [N, 3]; quats: [N, 4] (w, x, y, z); opacities: [N] in [0, 1].
    camera: the model's render camera.

    normalize: divide the render by its alpha (`render_displacements`).

  Returns:
    [T, H, W, 4] float32: channels 0-1 are F_fwd^t (displacement to frame
    t + 1, zero at t = T - 1), channels 2-3 are F_bwd^t (to frame t - 1, zero
    at t = 0), each rendered with frame t's Gaussians over black, in pixels.
  """
  uv, _ = camera_lib.project_frames(means, camera)
  d_fwd, d_bwd = displacements(uv)
  return render_displacements(means, scales, quats, opacities, d_fwd, d_bwd,
                              camera, normalize=normalize)


def render_displacements(means: Array, scales: Array, quats: Array,
                         opacities: Array, d_fwd: Array, d_bwd: Array,
                         camera: camera_lib.Camera, *,
                         tile_size: int = 16,
                         normalize: bool = False) -> Array:
  """`flow_fields` for given per-Gaussian displacements.

  Args:
    means, scales, quats, opacities, camera: as `flow_fields` (frame t's
      Gaussians render frame t's flow).
    d_fwd, d_bwd: [T, N, 2] pixel displacements (`displacements`).
    tile_size: renderer tile edge (performance only).
    normalize: False (the paper): F = sum_i w_i d_i; True: F / alpha with
      alpha = sum_i w_i, the weighted mean displacement of what is visible
      at the pixel (0 where nothing is), so partial coverage does not
      shorten the motion (`model.flow_normalize`).

  Returns:
    [T, H, W, 4] float32: channels 0-1 from d_fwd, 2-3 from d_bwd.
  """
  features = jnp.concatenate([d_fwd, d_bwd], axis=-1)  # [T, N, 4]
  background = jnp.zeros((4,), means.dtype)

  def finish(out):
    if not normalize:
      return out['image']
    return out['image'] / jnp.maximum(out['alpha'], NORMALIZE_MIN_ALPHA)[
        ..., None]

  if camera_lib.is_per_frame(camera):  # frame t rendered by frame t's camera
    def render_posed(args):
      means_t, features_t, camera_t = args
      return finish(splat.render(means_t, scales, quats, opacities,
                                 features_t, camera_t, background,
                                 tile_size=tile_size))

    return jax.lax.map(render_posed, (means, features, camera))

  def render_frame(args):
    means_t, features_t = args
    out = splat.render(means_t, scales, quats, opacities, features_t, camera,
                       background, tile_size=tile_size)
    return finish(out)

  return jax.lax.map(render_frame, (means, features))


def displacements(uv: Array) -> tuple[Array, Array]:
  """[T, N, 2] projected means -> (x^{t+1} - x^t, x^{t-1} - x^t), each
  [T, N, 2], zero at the last and the first frame respectively."""
  zero = jnp.zeros_like(uv[:1])
  d_fwd = jnp.concatenate([uv[1:] - uv[:-1], zero], axis=0)
  d_bwd = jnp.concatenate([zero, uv[:-1] - uv[1:]], axis=0)
  return d_fwd, d_bwd
