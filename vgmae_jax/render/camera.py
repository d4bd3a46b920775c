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

"""Pinhole camera and the projection of 3-D Gaussians to the image plane.

Conventions (shared by the whole renderer, see `docs/renderer.md`):

* World to camera: x_cam = rotation @ x_world + translation.
* Camera space: x right, y down, z forward (OpenCV / 3DGS / gsplat).
* Pixel coordinates: u = fx * x / z + cx, v = fy * y / z + cy. Pixel (row i,
  column j) has its centre at (u, v) = (j + 0.5, i + 0.5); these are also the
  TAP-Vid raster coordinates (x, y).
* Quaternions are (w, x, y, z) and are normalised here.
* Covariance Sigma = R S S^T R^T with S = diag(scales), R from the quaternion.
* Image-plane covariance Sigma2D = J W Sigma W^T J^T + 0.3 I (EWA splatting with
  gsplat's eps2d = 0.3). J is the Jacobian of the projection at the mean with
  x/z and y/z clamped to +-1.3 tan(half fov), tan(half fov_x) = 0.5 W / fx,
  tan(half fov_y) = 0.5 H / fy (3DGS / gsplat; identical to gsplat's
  asymmetric clamp when the principal point is the image centre).
* Gaussians with camera depth z < 0.01 are dropped (opacity set to zero).
"""

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp

NEAR_PLANE = 0.01
EPS2D = 0.3
CLAMP_FACTOR = 1.3

Array = Any


@dataclasses.dataclass(frozen=True)
class Camera:
  """Pinhole camera (a pytree; `height` and `width` are static).

  Attributes:
    fx: focal length along x, pixels (scalar).
    fy: focal length along y, pixels (scalar).
    cx: principal point x, pixels (scalar).
    cy: principal point y, pixels (scalar).
    rotation: [3, 3] world-to-camera rotation.
    translation: [3] world-to-camera translation.
    height: image height in pixels (static int).
    width: image width in pixels (static int).
  """
  fx: Array
  fy: Array
  cx: Array
  cy: Array
  rotation: Array
  translation: Array
  height: int
  width: int


jax.tree_util.register_dataclass(
    Camera,
    data_fields=['fx', 'fy', 'cx', 'cy', 'rotation', 'translation'],
    meta_fields=['height', 'width'])


def default_camera(height: int = 224,
                   width: int = 224,
                   fov_deg: float = 90.0,
                   tz: float = 8.0) -> Camera:
  """The paper's camera: horizontal FOV `fov_deg`, identity rotation, t_z.

  Args:
    height: image height, pixels.
    width: image width, pixels.
    fov_deg: horizontal field of view, degrees, in (0, 180).
    tz: z translation (world origin lies at camera depth `tz`).

  Returns:
    Camera with fx = fy = W / (2 tan(fov / 2)), cx = W / 2, cy = H / 2.

  Raises:
    ValueError: on non-positive image size or a FOV outside (0, 180).
  """
  if int(height) <= 0 or int(width) <= 0:
    raise ValueError(f'height and width must be positive ints, got '
                     f'height={height}, width={width}')
  if not 0.0 < float(fov_deg) < 180.0:
    raise ValueError(f'fov_deg must be in (0, 180), got {fov_deg}')
  focal = width / (2.0 * math.tan(math.radians(fov_deg) / 2.0))
  return Camera(
      fx=jnp.asarray(focal, jnp.float32),
      fy=jnp.asarray(focal, jnp.float32),
      cx=jnp.asarray(width / 2.0, jnp.float32),
      cy=jnp.asarray(height / 2.0, jnp.float32),
      rotation=jnp.eye(3, dtype=jnp.float32),
      translation=jnp.asarray([0.0, 0.0, tz], jnp.float32),
      height=int(height),
      width=int(width))


def is_per_frame(camera: Camera) -> bool:
  """Whether `camera` holds one pose per frame (fx [T], rotation [T, 3, 3],
  ...) rather than one shared pose (scalar fx, rotation [3, 3])."""
  return jnp.ndim(camera.fx) >= 1


def num_camera_frames(camera: Camera) -> int:
  """T of a per-frame camera (`is_per_frame`); raises on a shared one."""
  if not is_per_frame(camera):
    raise ValueError('camera: expected a per-frame camera (fx [T]), got a '
                     'shared one (scalar fx)')
  return int(jnp.shape(camera.fx)[0])


def frame_camera(camera: Camera, t: Any) -> Camera:
  """The camera of frame `t` (an int or a traced index): a per-frame
  camera's fields at t; a shared camera itself."""
  if not is_per_frame(camera):
    return camera
  return jax.tree.map(lambda x: x[t], camera)


def frame_slice(camera: Camera, start: int, stop: int) -> Camera:
  """Frames [start, stop) of a per-frame camera; a shared camera itself."""
  if not is_per_frame(camera):
    return camera
  return jax.tree.map(lambda x: x[start:stop], camera)


def axis_angle_to_rotation(rotvec: Array) -> Array:
  """Rotation matrices [..., 3, 3] from axis-angle vectors [..., 3] (radians).

  Rodrigues' formula R = I + a K + b K^2 with K the cross-product matrix of
  r, a = sin(theta) / theta, b = (1 - cos(theta)) / theta^2, theta = |r|;
  Taylor series below theta^2 = 1e-6, so R and its gradient are exact and
  finite at r = 0 (the identity).
  """
  rotvec = jnp.asarray(rotvec)
  theta2 = jnp.sum(rotvec * rotvec, axis=-1)
  small = theta2 < 1e-6
  theta = jnp.sqrt(jnp.where(small, 1.0, theta2))
  a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
  b = jnp.where(small, 0.5 - theta2 / 24.0,
                (1.0 - jnp.cos(theta)) / jnp.where(small, 1.0, theta2))
  x, y, z = jnp.moveaxis(rotvec, -1, 0)
  zeros = jnp.zeros_like(x)
  k = jnp.stack([jnp.stack([zeros, -z, y], -1),
                 jnp.stack([z, zeros, -x], -1),
                 jnp.stack([-y, x, zeros], -1)], -2)
  eye = jnp.eye(3, dtype=rotvec.dtype)
  return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def posed_camera(base: Camera, rotvec: Array, translation: Array,
                 log_focal: Array) -> Camera:
  """Per-frame cameras moved from a shared `base` camera.

  Frame t's world-to-camera map is base's, followed by a rotation R_t about
  base's optical centre and a shift: x_cam_t = R_t (R0 x + t0) + tau_t, and
  its focal lengths are base's times exp(log_focal_t) (a zoom about the
  principal point, which stays at base's). Zero pose = base exactly.

  Args:
    base: a shared camera (scalar fields).
    rotvec: [..., 3] axis-angle of R_t, radians (camera axes: x right, y
      down, z forward; a rotation about z rolls the image about its centre).
    translation: [..., 3] tau_t, camera-space world units (+x shifts the
      scene right in the image; z moves it along the optical axis).
    log_focal: [...] log focal-length scale.

  Returns:
    Camera whose data fields carry the leading axes [...] (e.g. [B, T]).
  """
  rel = axis_angle_to_rotation(rotvec)
  dtype = rel.dtype
  rotation = rel @ jnp.asarray(base.rotation, dtype)
  trans = jnp.einsum('...ij,j->...i', rel,
                     jnp.asarray(base.translation, dtype)) + translation
  scale = jnp.exp(log_focal)
  shape = jnp.shape(log_focal)
  return Camera(
      fx=jnp.asarray(base.fx, dtype) * scale,
      fy=jnp.asarray(base.fy, dtype) * scale,
      cx=jnp.broadcast_to(jnp.asarray(base.cx, dtype), shape),
      cy=jnp.broadcast_to(jnp.asarray(base.cy, dtype), shape),
      rotation=rotation, translation=trans,
      height=base.height, width=base.width)


def project_frames(points: Array, camera: Camera) -> tuple[Array, Array]:
  """`project_points` of per-frame points [T, ..., 3]: frame t under
  frame t's camera (per-frame camera) or all under one (shared camera).

  Returns:
    uv [T, ..., 2] pixels and depth [T, ...] camera z.
  """
  if not is_per_frame(camera):
    return project_points(points, camera)
  return jax.vmap(project_points)(points, camera)


def world_to_camera(points: Array, camera: Camera) -> Array:
  """Maps world points [..., 3] to camera space [..., 3]."""
  rotation = jnp.asarray(camera.rotation, points.dtype)
  translation = jnp.asarray(camera.translation, points.dtype)
  return jnp.einsum('ij,...j->...i', rotation, points) + translation


def project_points(points: Array, camera: Camera) -> tuple[Array, Array]:
  """Projects world points to pixel coordinates.

  Args:
    points: [..., 3] world-space points.
    camera: the camera.

  Returns:
    uv: [..., 2] pixel coordinates (x, y); pixel centres at +0.5. Meaningless
      where depth <= 0.
    depth: [...] camera-space z.
  """
  points = jnp.asarray(points)
  if points.shape[-1:] != (3,):
    raise ValueError(f'points must have shape [..., 3], got {points.shape}')
  cam = world_to_camera(points, camera)
  z = cam[..., 2]
  safe_z = jnp.where(jnp.abs(z) > 1e-12, z, 1e-12)
  u = camera.fx * cam[..., 0] / safe_z + camera.cx
  v = camera.fy * cam[..., 1] / safe_z + camera.cy
  return jnp.stack([u, v], axis=-1).astype(points.dtype), z


def quaternion_to_rotation(quats: Array) -> Array:
  """Unit rotation matrices [N, 3, 3] from quaternions [N, 4] (w, x, y, z)."""
  norm = jnp.sqrt(jnp.sum(quats * quats, axis=-1, keepdims=True))
  w, x, y, z = jnp.moveaxis(quats / jnp.maximum(norm, 1e-12), -1, 0)
  rows = [
      [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
  ]
  return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def project_gaussians(means: Array, scales: Array, quats: Array,
                      opacities: Array, camera: Camera) -> dict[str, Array]:
  """EWA projection of 3-D Gaussians (differentiable, plain jax.numpy).

  Args:
    means: [N, 3] world-space centres.
    scales: [N, 3] standard deviations along the local axes (world units).
    quats: [N, 4] rotations (w, x, y, z), normalised here.
    opacities: [N] in [0, 1].
    camera: the camera.

  Returns:
    dict with 'mean2d' [N, 2] pixels, 'conic' [N, 3] (A, B, C of the inverse
    2-D covariance, sigma = 0.5 (A dx^2 + C dy^2) + B dx dy), 'cov2d' [N, 3]
    (xx, xy, yy), 'depth' [N] camera z, 'opacity' [N] (zero for dropped
    Gaussians), 'valid' [N] bool (z >= near plane).
  """
  dtype = means.dtype
  cam = world_to_camera(means, camera)
  x, y, z = cam[:, 0], cam[:, 1], cam[:, 2]
  valid = z >= NEAR_PLANE
  z = jnp.where(valid, z, 1.0)  # Keeps dropped Gaussians NaN-free.
  fx = jnp.asarray(camera.fx, dtype)
  fy = jnp.asarray(camera.fy, dtype)
  cx = jnp.asarray(camera.cx, dtype)
  cy = jnp.asarray(camera.cy, dtype)
  lim_x = CLAMP_FACTOR * 0.5 * camera.width / fx
  lim_y = CLAMP_FACTOR * 0.5 * camera.height / fy
  tx = jnp.clip(x / z, -lim_x, lim_x)
  ty = jnp.clip(y / z, -lim_y, lim_y)
  zeros = jnp.zeros_like(z)
  jac = jnp.stack([
      jnp.stack([fx / z, zeros, -fx * tx / z], axis=-1),
      jnp.stack([zeros, fy / z, -fy * ty / z], axis=-1),
  ], axis=-2)  # [N, 2, 3]
  rot = quaternion_to_rotation(quats)
  m = rot * scales[:, None, :]  # R S.
  cov3d = m @ jnp.swapaxes(m, -1, -2)
  world_rot = jnp.asarray(camera.rotation, dtype)
  t = jac @ world_rot  # J W, [N, 2, 3].
  cov2d = t @ cov3d @ jnp.swapaxes(t, -1, -2)
  a = cov2d[:, 0, 0] + EPS2D
  b = cov2d[:, 0, 1]
  c = cov2d[:, 1, 1] + EPS2D
  det = a * c - b * b
  conic = jnp.stack([c / det, -b / det, a / det], axis=-1)
  mean2d = jnp.stack([fx * x / z + cx, fy * y / z + cy], axis=-1)
  opacity = jnp.where(valid, opacities, 0.0).astype(dtype)
  return {
      'mean2d': mean2d,
      'conic': conic,
      'cov2d': jnp.stack([a, b, c], axis=-1),
      'depth': jnp.where(valid, cam[:, 2], jnp.inf),
      'camera_z': cam[:, 2],
      'opacity': opacity,
      'valid': valid,
  }
