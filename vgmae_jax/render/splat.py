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

"""Public entry points: `render` and `contribution_weights`.

Conventions (also in `docs/renderer.md`; projection details in `camera.py`):

* World to camera x_cam = R x_world + t; camera x right, y down, z forward.
* u = fx x / z + cx, v = fy y / z + cy; pixel (row i, col j) has its centre at
  (j + 0.5, i + 0.5), the TAP-Vid raster convention.
* Quaternions (w, x, y, z), normalised inside. Sigma = R S S^T R^T.
* Sigma2D = J W Sigma W^T J^T + 0.3 I, J clamped as in 3DGS / gsplat
  (x/z, y/z within +-1.3 tan(half fov)); Gaussians with z < 0.01 dropped.
* alpha_i = min(0.99, o_i exp(-0.5 d^T Sigma2D^-1 d)); alpha_i < 1/255 is
  skipped; front to back by camera depth (stable for ties); a pixel stops
  before the Gaussian with T_i (1 - alpha_i) < 1e-4, which does not
  contribute; w_i = alpha_i T_i; image = sum_i w_i c_i + T_final background;
  alpha = 1 - T_final; depth = sum_i w_i z_i (zero background).
* The 0.99 / 1/255 clamps, the Jacobian clamp and the T stop are
  discontinuities; gradients are those of the piecewise function.

`render` runs the tiled custom-VJP renderer (`raster.py`, `tiles.py`) by
default and the dense plain-autodiff one (`dense.py`) with `method='dense'`.
Both are jit-compilable (image size static through the camera) and vmap over
leading axes of the Gaussian arrays (shared or batched camera).
"""

import functools
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from vgmae_jax.render import camera as camera_lib
from vgmae_jax.render import dense
from vgmae_jax.render import raster

Array = Any
Camera = camera_lib.Camera


def _is_concrete(x) -> bool:
  return not isinstance(x, jax.core.Tracer)


def _check_shape(name: str, x: Array, expected: tuple, description: str):
  shape = tuple(x.shape)
  ok = len(shape) == len(expected) and all(
      e is None or s == e for s, e in zip(shape, expected))
  if not ok:
    raise ValueError(f'{name} must have shape {description}, got {shape}')


def _check_finite(name: str, x: Array):
  if _is_concrete(x) and not bool(np.all(np.isfinite(np.asarray(x)))):
    raise ValueError(f'{name} must be finite, got non-finite values '
                     f'(shape {tuple(x.shape)})')


def validate_camera(camera) -> None:
  """Raises ValueError unless `camera` is a usable `Camera`."""
  if not isinstance(camera, Camera):
    raise ValueError(f'camera must be a vgmae_jax.render.Camera, got '
                     f'{type(camera).__name__}')
  for name in ('height', 'width'):
    value = getattr(camera, name)
    if not isinstance(value, (int, np.integer)) or value <= 0:
      raise ValueError(f'camera.{name} must be a positive int, got {value!r}')
  for name in ('fx', 'fy', 'cx', 'cy'):
    value = jnp.asarray(getattr(camera, name))
    if value.shape != ():
      raise ValueError(f'camera.{name} must be a scalar, got shape '
                       f'{value.shape}')
    _check_finite(f'camera.{name}', value)
  for name in ('fx', 'fy'):
    value = getattr(camera, name)
    if _is_concrete(value) and not float(value) > 0:
      raise ValueError(f'camera.{name} (focal length) must be > 0 pixels, '
                       f'got {float(value)}')
  _check_shape('camera.rotation', jnp.asarray(camera.rotation), (3, 3),
               '[3, 3]')
  _check_shape('camera.translation', jnp.asarray(camera.translation), (3,),
               '[3]')
  _check_finite('camera.rotation', camera.rotation)
  _check_finite('camera.translation', camera.translation)


def _prepare(means, scales, quats, opacities, camera, features=None,
             background=None):
  """Validates and casts the inputs; returns them as jnp arrays."""
  arrays = [means, scales, quats, opacities]
  if features is not None:
    arrays += [features, background]
  arrays = [jnp.asarray(a) for a in arrays]
  dtype = jnp.result_type(*arrays)
  if not jnp.issubdtype(dtype, jnp.floating):
    dtype = jnp.float32
  arrays = [a.astype(dtype) for a in arrays]
  means, scales, quats, opacities = arrays[:4]
  _check_shape('means', means, (None, 3), '[N, 3]')
  n = means.shape[0]
  _check_shape('scales', scales, (n, 3), f'[N, 3] with N = {n}')
  _check_shape('quats', quats, (n, 4), f'[N, 4] (w, x, y, z) with N = {n}')
  _check_shape('opacities', opacities, (n,), f'[N] with N = {n}')
  names = ['means', 'scales', 'quats', 'opacities']
  if features is not None:
    features, background = arrays[4:]
    _check_shape('features', features, (n, None), f'[N, C] with N = {n}')
    c = features.shape[1]
    _check_shape('background', background, (c,), f'[C] with C = {c}')
    names += ['features', 'background']
  for name, a in zip(names, arrays):
    _check_finite(name, a)
  if _is_concrete(opacities):
    o = np.asarray(opacities)
    if o.size and (o.min() < 0 or o.max() > 1):
      raise ValueError(f'opacities must lie in [0, 1], got values in '
                       f'[{o.min()}, {o.max()}]')
  if _is_concrete(quats):
    norms = np.linalg.norm(np.asarray(quats), axis=-1)
    if norms.size and norms.min() == 0:
      raise ValueError('quats must be non-zero (w, x, y, z) quaternions, '
                       'got a zero quaternion')
  validate_camera(camera)
  return arrays


@functools.partial(
    jax.jit,
    static_argnames=('method', 'tile_size', 'chunk_size', 'capacity',
                     'group_size', 'sequential_batch', 'pair_capacity'))
def _render_jit(means, scales, quats, opacities, features, camera, background,
                method, tile_size, chunk_size, capacity, group_size,
                sequential_batch, pair_capacity):
  if method == 'dense':
    return dense.render_dense(means, scales, quats, opacities, features,
                              camera, background)
  return raster.render_tiled(
      means, scales, quats, opacities, features, camera, background,
      tile_size=tile_size, chunk_size=chunk_size, capacity=capacity,
      group_size=group_size, sequential_batch=sequential_batch,
      pair_capacity=pair_capacity)


def render(means: Array,
           scales: Array,
           quats: Array,
           opacities: Array,
           features: Array,
           camera: Camera,
           background: Array,
           *,
           method: str = 'tiled',
           tile_size: int = 16,
           chunk_size: int = 8,
           capacity: Optional[int] = None,
           group_size: int = 32,
           sequential_batch: bool = True,
           pair_capacity: Optional[int] = None) -> dict[str, Array]:
  """Renders 3-D Gaussians with front-to-back alpha compositing.

  Args:
    means: [N, 3] world-space centres.
    scales: [N, 3] standard deviations along the local axes (world units).
    quats: [N, 4] rotations (w, x, y, z); normalised inside.
    opacities: [N] in [0, 1].
    features: [N, C] per-Gaussian colours / features (any C).
    camera: `Camera` (image size static).
    background: [C] background value.
    method: 'tiled' (custom-VJP, culled, default) or 'dense' (plain
      autodiff over all Gaussian-pixel pairs; memory heavy).
    tile_size: tile edge, pixels ('tiled' only).
    chunk_size: Gaussians composited per loop step ('tiled' only).
    capacity: per-tile entries per pass ('tiled'; None = N). Tiles with
      more Gaussians are finished in extra passes, so results stay exact.
    group_size: tiles per load-balancing group ('tiled' only).
    sequential_batch: under `jax.vmap`, rasterise the frames one after the
      other with `lax.map` (default; per-frame loop lengths and memory,
      faster on CPU) instead of batching the loops ('tiled' only).
    pair_capacity: (tile, Gaussian) pair slots per window ('tiled'; None =
      max(4096, 4 N), at most N x tiles). The Gaussians' tile rectangles
      are enumerated in depth order; scenes with more pairs are finished in
      further windows, so results stay exact. Memory O(pair_capacity).

  Returns:
    dict with 'image' [H, W, C], 'alpha' [H, W] (= 1 - T_final) and 'depth'
    [H, W] (sum_i w_i z_i, not normalised).

  Raises:
    ValueError: on wrong ranks or sizes, mismatched N, non-finite values,
      opacities outside [0, 1], or a bad camera (checked values only where
      they are concrete, i.e. outside jit).
  """
  means, scales, quats, opacities, features, background = _prepare(
      means, scales, quats, opacities, camera, features, background)
  if method not in ('tiled', 'dense'):
    raise ValueError(f"method must be 'tiled' or 'dense', got {method!r}")
  for name, value in (('tile_size', tile_size), ('chunk_size', chunk_size),
                      ('group_size', group_size)):
    if int(value) <= 0:
      raise ValueError(f'{name} must be a positive int, got {value}')
  for name, value in (('capacity', capacity),
                      ('pair_capacity', pair_capacity)):
    if value is not None and int(value) <= 0:
      raise ValueError(f'{name} must be None or a positive int, got {value}')
  return _render_jit(means, scales, quats, opacities, features, camera,
                     background, method, int(tile_size), int(chunk_size),
                     None if capacity is None else int(capacity),
                     int(group_size), bool(sequential_batch),
                     None if pair_capacity is None else int(pair_capacity))


def _parse_weights_args(args, kwargs):
  """Accepts (camera, points) or (features, camera, background, points)."""
  camera = kwargs.pop('camera', None)
  points = kwargs.pop('points', None)
  features = kwargs.pop('features', None)
  kwargs.pop('background', None)
  if kwargs:
    raise ValueError(f'unexpected keyword arguments {sorted(kwargs)}')
  args = list(args)
  if args and isinstance(args[0], Camera):
    camera, rest = args[0], args[1:]
  elif len(args) >= 2 and isinstance(args[1], Camera):
    features, camera, rest = args[0], args[1], args[3:]
  elif camera is not None:
    rest = args
  else:
    raise ValueError('contribution_weights expects (means, scales, quats, '
                     'opacities, camera, points) or the render order (..., '
                     'features, camera, background, points); got no Camera')
  if rest:
    if points is not None or len(rest) > 1:
      raise ValueError('points given twice or too many positional arguments')
    points = rest[0]
  if points is None:
    raise ValueError('points [P, 2] (x, y pixels) is required')
  return camera, points, features


def contribution_weights(means: Array, scales: Array, quats: Array,
                         opacities: Array, *args, **kwargs) -> Array:
  """Compositing weights w_i, bilinearly interpolated at sub-pixel points.

  Call as `contribution_weights(means, scales, quats, opacities, camera,
  points)` or in the render order `(means, scales, quats, opacities,
  features, camera, background, points)`; `points=` and `camera=` may be
  keywords. Features and background do not change the weights.

  The weights are evaluated directly at the 4 pixel centres around each
  point (sample coordinate minus 0.5, clamped at the border) and bilinearly
  combined, so memory is O(P N); no [H, W, N] map is built.

  Args:
    means, scales, quats, opacities: as in `render`.
    *args: see above.
    **kwargs: `points`, `camera` (and ignored `features`, `background`).

  Returns:
    [P, N] weights, column n belonging to Gaussian n (input order).

  Raises:
    ValueError: on bad inputs as in `render`, or points not [P, 2].
  """
  camera, points, features = _parse_weights_args(args, dict(kwargs))
  means, scales, quats, opacities = _prepare(means, scales, quats, opacities,
                                             camera)
  if features is not None:
    features = jnp.asarray(features)
    _check_shape('features', features, (means.shape[0], None),
                 f'[N, C] with N = {means.shape[0]}')
  points = jnp.asarray(points)
  if not jnp.issubdtype(points.dtype, jnp.floating):
    points = points.astype(means.dtype)
  _check_shape('points', points, (None, 2), '[P, 2] (x, y pixels)')
  _check_finite('points', points)
  return _weights_jit(means, scales, quats, opacities, camera, points)


@jax.jit
def _weights_jit(means, scales, quats, opacities, camera, points):
  height, width = camera.height, camera.width
  proj, order = dense.sorted_projection(means, scales, quats, opacities,
                                        camera)
  dtype = means.dtype
  sx = jnp.clip(points[:, 0].astype(dtype) - 0.5, 0.0, width - 1.0)
  sy = jnp.clip(points[:, 1].astype(dtype) - 0.5, 0.0, height - 1.0)
  x0 = jnp.clip(jnp.floor(jax.lax.stop_gradient(sx)), 0, max(width - 2, 0))
  y0 = jnp.clip(jnp.floor(jax.lax.stop_gradient(sy)), 0, max(height - 2, 0))
  x1 = jnp.minimum(x0 + 1, width - 1)
  y1 = jnp.minimum(y0 + 1, height - 1)
  fx = sx - x0
  fy = sy - y0
  corners = jnp.stack([
      jnp.stack([x0, y0], -1), jnp.stack([x1, y0], -1),
      jnp.stack([x0, y1], -1), jnp.stack([x1, y1], -1)
  ], axis=0) + 0.5  # [4, P, 2] pixel centres.
  num_points = points.shape[0]
  weights, _ = dense.weights_at(corners.reshape(-1, 2), proj, order)
  weights = weights.reshape(4, num_points, -1)
  inverse = jnp.argsort(order)
  weights = weights[:, :, inverse]  # Back to input order.
  bilinear = jnp.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy,
                        fx * fy], axis=0)
  return jnp.sum(bilinear[:, :, None] * weights, axis=0)
