# Copyright 2026 The vgmae_jax Authors.
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""Dense reference renderer: every Gaussian at every pixel, plain autodiff.

This is the "dense plain-autodiff implementation of the same math" that the
fast tiled renderer (`tiles.py`) is benchmarked and tested against. It
materialises [pixels, N] arrays, so it is memory-hungry at full resolution
(about 1 GB of temporaries per 224x224 frame with N = 256 for
forward+backward) but obviously correct. It is also used, restricted to a few
pixels, by `contribution_weights`.

Compositing (3DGS): Gaussians sorted front to back by camera depth;
alpha_i = min(0.99, o_i exp(-0.5 d^T Sigma2D^-1 d)), contributions with
alpha_i < 1/255 skipped; a pixel stops before the first Gaussian for which
T_i (1 - alpha_i) < 1e-4 (that Gaussian and all later ones do not
contribute); w_i = alpha_i T_i; image = sum_i w_i c_i + T_final background.
"""

from typing import Any

import jax
import jax.numpy as jnp

from vgmae_jax.render import camera as camera_lib

ALPHA_MAX = 0.99
ALPHA_MIN = 1.0 / 255.0
T_MIN = 1e-4

Array = Any


def gaussian_alpha(pixels: Array, mean2d: Array, conic: Array,
                   opacity: Array) -> Array:
  """alpha of every Gaussian at every pixel, skipped ones set to zero.

  Args:
    pixels: [..., M, 2] pixel positions (x, y).
    mean2d: [..., K, 2] projected centres.
    conic: [..., K, 3] (A, B, C) inverse 2-D covariance.
    opacity: [..., K] opacities (zero for dropped Gaussians).

  Returns:
    [..., M, K] alpha values.
  """
  dx = pixels[..., :, None, 0] - mean2d[..., None, :, 0]
  dy = pixels[..., :, None, 1] - mean2d[..., None, :, 1]
  a = conic[..., None, :, 0]
  b = conic[..., None, :, 1]
  c = conic[..., None, :, 2]
  sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
  alpha = jnp.minimum(ALPHA_MAX, opacity[..., None, :] * jnp.exp(-sigma))
  return jnp.where(alpha >= ALPHA_MIN, alpha, 0.0)


def composite(alpha: Array) -> tuple[Array, Array]:
  """Front-to-back compositing weights with the 3DGS early stop.

  Args:
    alpha: [M, K] alpha values of depth-sorted Gaussians at M pixels.

  Returns:
    weights: [M, K] w_i = alpha_i T_i (zero after the stop).
    t_final: [M] final transmittance.
  """
  one_minus = 1.0 - alpha
  t_after = jnp.cumprod(one_minus, axis=-1)
  t_before = jnp.concatenate(
      [jnp.ones_like(t_after[..., :1]), t_after[..., :-1]], axis=-1)
  # T is non-increasing, so `active` is a prefix: the stop is final.
  active = t_after >= T_MIN
  weights = jnp.where(active, alpha * t_before, 0.0)
  # T_after is non-increasing, so the last active value is the minimum (a
  # cheap gradient, unlike a product reduction).
  t_final = jnp.min(jnp.where(active, t_after, 1.0), axis=-1, initial=1.0)
  return weights, t_final


def sorted_projection(means, scales, quats, opacities, camera):
  """Projects the Gaussians and returns them with the depth order.

  Returns:
    (proj, order): `proj` from `camera.project_gaussians`, `order` [N] the
    stable argsort by depth (dropped Gaussians last).
  """
  proj = camera_lib.project_gaussians(means, scales, quats, opacities, camera)
  order = jnp.argsort(jax.lax.stop_gradient(proj['depth']), stable=True)
  return proj, order


def pixel_centres(height: int, width: int, dtype) -> Array:
  """[H * W, 2] pixel centres (x, y) in row-major order."""
  ys, xs = jnp.meshgrid(
      jnp.arange(height, dtype=dtype) + 0.5,
      jnp.arange(width, dtype=dtype) + 0.5,
      indexing='ij')
  return jnp.stack([xs.reshape(-1), ys.reshape(-1)], axis=-1)


def weights_at(pixels: Array, proj: dict[str, Array],
               order: Array) -> tuple[Array, Array]:
  """Compositing weights at arbitrary pixel positions.

  Args:
    pixels: [M, 2] positions (x, y).
    proj: projected Gaussians.
    order: [N] depth order.

  Returns:
    weights: [M, N] in depth order (column k is Gaussian order[k]).
    t_final: [M].
  """
  alpha = gaussian_alpha(pixels, proj['mean2d'][order], proj['conic'][order],
                         proj['opacity'][order])
  return composite(alpha)


def render_dense(means: Array, scales: Array, quats: Array,
                 opacities: Array, features: Array, camera: camera_lib.Camera,
                 background: Array) -> dict[str, Array]:
  """Dense render (no validation; see `splat.render` for the contract).

  Returns:
    dict with 'image' [H, W, C], 'alpha' [H, W], 'depth' [H, W]
    (expected depth sum_i w_i z_i, zero background).
  """
  height, width = camera.height, camera.width
  proj, order = sorted_projection(means, scales, quats, opacities, camera)
  pixels = pixel_centres(height, width, means.dtype)
  weights, t_final = weights_at(pixels, proj, order)
  image = weights @ features[order] + t_final[:, None] * background[None, :]
  depth = weights @ proj['camera_z'][order]
  return {
      'image': image.reshape(height, width, -1),
      'alpha': (1.0 - t_final).reshape(height, width),
      'depth': depth.reshape(height, width),
  }
