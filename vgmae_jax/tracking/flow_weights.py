"""Rendered flow from explicit compositing weights, and the fit's pyramid.

The warping loss (`train/flow_loss.py`) holds the rendering geometry
fixed, so the flow it scores is linear in the displacements:
F^t(p) = sum_i w_i^t(p) d_i^t with w_i^t(p) = alpha_i T_i, the compositing
weights of frame t's Gaussians at pixel centre p. The tiled renderer
recomputes those weights on every render and again in its backward pass;
the test-time fit (`tracking/flow_fit.py`) can instead compute them once as
a dense [H * W, N] matrix (`pixel_weights`, the dense reference renderer's
math: `render/dense.py`) and apply it with matmuls (`flows_from_weights`),
recomputing it only every few steps as the Gaussians move.

The coarse level of a coarse-to-fine fit renders at 1/f of the camera's
size (`scaled_camera`: focal lengths, principal point and image size
divided by f) and compares against frames averaged over f x f pixel blocks
(`downsample_frames`). The centre (J + 0.5, I + 0.5) of coarse pixel
(row I, col J) is the fine point (f (J + 0.5), f (I + 0.5)), the centre of
its f x f block: raster coordinates scale by exactly 1 / f with no
half-pixel shift (docs/conventions.md), which is what dividing fx, fy, cx,
cy by f does. A displacement of one coarse pixel is f fine pixels.

`smooth_frames` low-passes the frames the fit compares (a separable
Gaussian of standard deviation sigma pixels, edge pixels repeated), so
sensor noise and fine texture do not dominate the photometric gradients.
"""
from typing import Any

import jax
import jax.numpy as jnp

from vgmae_jax import render
from vgmae_jax.data import transforms
from vgmae_jax.render import dense
from vgmae_jax.render import rendered_flow

Array = Any


def pixel_weights(means: Array, scales: Array, quats: Array,
                  opacities: Array, camera: render.Camera) -> jax.Array:
  """Compositing weights of every Gaussian at every pixel centre.

  Args:
    means: [N, 3] world-space means of one frame.
    scales: [N, 3]; quats: [N, 4] (w, x, y, z); opacities: [N].
    camera: the camera (its size sets the pixels).

  Returns:
    float32 [H * W, N] (rows row-major pixels, columns the input order),
    w_i(p) = alpha_i T_i as `render.render` composites them; no gradient
    flows through it (the warping loss holds the geometry fixed).
  """
  proj, order = dense.sorted_projection(means, scales, quats, opacities,
                                        camera)
  pixels = dense.pixel_centres(camera.height, camera.width, means.dtype)
  weights, _ = dense.weights_at(pixels, proj, order)
  weights = jnp.zeros_like(weights).at[:, order].set(weights)
  return jax.lax.stop_gradient(weights)


def window_weights(means: Array, gaussians: dict[str, Array],
                   camera: render.Camera) -> jax.Array:
  """`pixel_weights` of every frame: means [T, N, 3] -> [T, H * W, N]."""
  return jax.vmap(lambda m: pixel_weights(
      m, gaussians['scales'], gaussians['quats'], gaussians['opacities'],
      camera))(means)


def flows_from_weights(weights: Array, uv: Array, height: int,
                       width: int) -> jax.Array:
  """The forward / backward flow fields of `rendered_flow.flow_fields`.

  Args:
    weights: [T, H * W, N] (`window_weights`).
    uv: [T, N, 2] projected means, pixels.
    height, width: the image size.

  Returns:
    [T, H, W, 4]: channels 0-1 F_fwd^t = W^t (x^{t+1} - x^t), 2-3
    F_bwd^t = W^t (x^{t-1} - x^t) (zero at the last / first frame), the
    layout `flow_loss.warp_loss` reads.
  """
  d_fwd, d_bwd = rendered_flow.displacements(uv)
  features = jnp.concatenate([d_fwd, d_bwd], axis=-1)  # [T, N, 4]
  flows = jnp.einsum('tpn,tnc->tpc', weights, features)
  return flows.reshape(uv.shape[0], height, width, 4)


def scaled_camera(camera: render.Camera, factor: int) -> render.Camera:
  """The camera rendering 1/factor of the size (module docstring).

  Raises:
    ValueError: unless factor >= 1 divides the camera's height and width.
  """
  factor = int(factor)
  if factor < 1 or camera.height % factor or camera.width % factor:
    raise ValueError(f'factor: expected an integer >= 1 dividing the '
                     f'camera size {camera.height}x{camera.width}, got '
                     f'{factor}')
  return render.Camera(
      fx=camera.fx / factor, fy=camera.fy / factor, cx=camera.cx / factor,
      cy=camera.cy / factor, rotation=camera.rotation,
      translation=camera.translation, height=camera.height // factor,
      width=camera.width // factor)


def downsample_frames(frames: Array, factor: int) -> jax.Array:
  """[..., H, W, C] -> [..., H / f, W / f, C], the mean of f x f blocks."""
  factor = int(factor)
  *lead, height, width, channels = frames.shape
  blocks = frames.reshape(*lead, height // factor, factor, width // factor,
                          factor, channels)
  return jnp.mean(blocks, axis=(-4, -2))


def smooth_frames(frames: Array, sigma: float) -> jax.Array:
  """[..., H, W, C] frames blurred by a Gaussian of `sigma` pixels along H
  and W (`transforms.gaussian_blur`: separable, taps to 3 sigma, edge
  pixels repeated beyond the border); sigma = 0 returns them unchanged.
  sigma is static."""
  frames = jnp.asarray(frames)
  if not float(sigma):
    return frames
  return transforms.gaussian_blur(frames, float(sigma), xp=jnp)
