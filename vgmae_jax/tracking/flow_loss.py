"""Photometric warping loss on the rendered one-step flow (not in the paper).

The zero-shot tracker (`tracking/zero_shot.py`) moves a point by the flow
F^t(p) = sum_i w_i^t(p) d_i^t rendered from the Gaussians' projected
displacements d_i^t = x_i^{t+1} - x_i^t with frame t's Gaussians. The
paper trains the Gaussians' motion only through the reconstruction MSE. At a
small Gaussian budget (the tiny model's 64 Gaussians at 64x64) that MSE does
not prefer the true motion: per-window test-time fits of the displacements
lower frame t + 1's MSE below frame t's own reconstruction error while
tracking worse, and the true motion scores no lower MSE than the model's
(docs/motion_fit.md, "Why motion is learned slowly"). The input frames
themselves say where content moves (brightness constancy, as unsupervised
optical flow is trained), so this loss scores the rendered flow directly:

  L_flow = mean over t, p inside, channels of
           rho(I_{t+1}(p + F_fwd^t(p)) - I_t(p))        (forward)
         + rho(I_t(p + F_bwd^{t+1}(p)) - I_{t+1}(p))     (backward)

averaged over both directions, with the Charbonnier penalty
rho(x) = sqrt(x^2 + eps^2) - eps and I(q) bilinear in the pixel centres.
Pixels whose target p + F lies outside the image are left out. F_bwd^{t+1}
is rendered with frame t + 1's Gaussians and displacements x^t - x^{t+1}, as
the tracker's backward pass uses it. The geometry that weights the render
(means, scales, rotations, opacities of the rendering frame) is held fixed
(stop_gradient): the loss moves the displacements, not the Gaussians' shapes.
It uses only the input video (no labels): config `model.flow_loss_weight`.

Coordinates: raster pixels of the model's image, pixel (row i, col j) has
its centre at (j + 0.5, i + 0.5) (docs/DESIGN.md).
"""
from typing import Any

import jax
import jax.numpy as jnp

from vgmae_jax import render
from vgmae_jax.tracking import zero_shot

CHARBONNIER_EPS = 1e-3


def charbonnier(x: jax.Array, eps: float = CHARBONNIER_EPS) -> jax.Array:
  """sqrt(x^2 + eps^2) - eps, elementwise (0 at 0, ~|x| for |x| >> eps)."""
  return jnp.sqrt(x * x + eps * eps) - eps


def pixel_centres(height: int, width: int) -> jax.Array:
  """[H * W, 2] (x, y) raster centres, row-major."""
  ys, xs = jnp.meshgrid(jnp.arange(height, dtype=jnp.float32) + 0.5,
                        jnp.arange(width, dtype=jnp.float32) + 0.5,
                        indexing='ij')
  return jnp.stack([xs.ravel(), ys.ravel()], axis=-1)


def _warp_error(source: jax.Array, target_frame: jax.Array, flow: jax.Array,
                pixels: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Summed Charbonnier error of target_frame(p + flow(p)) vs source(p).

  Returns (sum over inside pixels and channels, number of inside pixels).
  """
  height, width = source.shape[:2]
  where = pixels + flow.reshape(-1, 2)
  inside = zero_shot.inside_image(where, height, width)
  warped = zero_shot.bilinear_sample(target_frame, where)
  err = charbonnier(warped - source.reshape(-1, source.shape[-1]))
  err = jnp.where(inside[:, None], err, 0.)
  return jnp.sum(err), jnp.sum(inside.astype(jnp.float32))


def clip_flow_loss(video: jax.Array, gaussians: dict[str, jax.Array],
                   camera: render.Camera, *, tile_size: int = 16
                   ) -> jax.Array:
  """L_flow of one clip (module docstring).

  Args:
    video: float [T, H, W, 3] in [0, 1], the model's input frames
      (H, W = the camera's size), T >= 2.
    gaussians: {'means' [T, N, 3], 'scales' [N, 3], 'quats' [N, 4],
      'opacities' [N]} (DESIGN.md layout without the batch axis).
    camera: the model's camera.
    tile_size: renderer tile edge (performance only).

  Returns:
    scalar float32: mean Charbonnier error per inside pixel and channel over
    both directions and all T - 1 frame pairs.
  """
  means = gaussians['means']
  if video.shape[0] != means.shape[0] or video.shape[0] < 2:
    raise ValueError(f'video: expected [T, H, W, 3] with T = '
                     f'{means.shape[0]} >= 2 frames (the Gaussians), got '
                     f'{video.shape}')
  uv, _ = render.project_points(means, camera)  # [T, N, 2]
  d_fwd, d_bwd = zero_shot.displacements(uv)
  geometry = jax.lax.stop_gradient(
      (means, gaussians['scales'], gaussians['quats'], gaussians['opacities']))
  flows = zero_shot.render_displacements(*geometry, d_fwd, d_bwd, camera,
                                         tile_size=tile_size)  # [T, H, W, 4]
  return warp_loss(video, flows)


def warp_loss(video: jax.Array, flows: jax.Array) -> jax.Array:
  """L_flow of one clip from its flow fields (the second half of
  `clip_flow_loss`, for callers that render the flow another way).

  Args:
    video: float [T, H, W, 3] in [0, 1], T >= 2.
    flows: float [T, H, W, 4] pixels: channels 0-1 F_fwd^t, 2-3 F_bwd^t
      (`zero_shot.render_displacements` layout).

  Returns:
    scalar float32, as `clip_flow_loss`.
  """
  pixels = pixel_centres(video.shape[1], video.shape[2])

  def pair(args):
    i0, i1, fwd, bwd = args  # frames t, t + 1; F_fwd^t, F_bwd^{t+1}
    e_f, n_f = _warp_error(i0, i1, fwd, pixels)
    e_b, n_b = _warp_error(i1, i0, bwd, pixels)
    return e_f + e_b, n_f + n_b

  errors, counts = jax.lax.map(
      pair, (video[:-1], video[1:], flows[:-1, ..., :2], flows[1:, ..., 2:]))
  channels = video.shape[-1]
  return jnp.sum(errors) / jnp.maximum(jnp.sum(counts) * channels, 1.)


def flow_loss(video: jax.Array, gaussians: dict[str, Any],
              camera: render.Camera, *, tile_size: int = 16) -> jax.Array:
  """Mean `clip_flow_loss` over a batch: video [B, T, H, W, 3], gaussians
  in the DESIGN.md layout ('means' [B, T, N, 3], 'scales' [B, N, 3], ...)."""
  keys = ('means', 'scales', 'quats', 'opacities')
  per_clip = jax.vmap(lambda v, g: clip_flow_loss(v, g, camera,
                                                  tile_size=tile_size))
  return jnp.mean(per_clip(video, {k: gaussians[k] for k in keys}))
