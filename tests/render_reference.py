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

"""Slow, obviously-correct numpy reference for the Gaussian renderer.

Written from the conventions in `docs/renderer.md`, independently of the JAX
code: float64, explicit loops over pixels and over depth-sorted Gaussians.
"""

import math

import numpy as np


def _rotation(q):
  w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
  return np.array([
      [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
  ])


def project(means, scales, quats, opacities, cam):
  """Per-Gaussian (u, v, inverse 2-D covariance, depth, opacity)."""
  out = []
  rot_w = np.asarray(cam['rotation'], np.float64)
  t_w = np.asarray(cam['translation'], np.float64)
  fx, fy, cx, cy = (float(cam[k]) for k in ('fx', 'fy', 'cx', 'cy'))
  height, width = cam['height'], cam['width']
  for n in range(len(means)):
    x, y, z = rot_w @ np.asarray(means[n], np.float64) + t_w
    if z < 0.01:
      out.append(None)
      continue
    lim_x = 1.3 * 0.5 * width / fx
    lim_y = 1.3 * 0.5 * height / fy
    tx = min(max(x / z, -lim_x), lim_x) * z
    ty = min(max(y / z, -lim_y), lim_y) * z
    jac = np.array([[fx / z, 0.0, -fx * tx / (z * z)],
                    [0.0, fy / z, -fy * ty / (z * z)]])
    r = _rotation(quats[n])
    s = np.diag(np.asarray(scales[n], np.float64))
    sigma = r @ s @ s.T @ r.T
    cov2d = jac @ rot_w @ sigma @ rot_w.T @ jac.T + 0.3 * np.eye(2)
    out.append((fx * x / z + cx, fy * y / z + cy, np.linalg.inv(cov2d), z,
                float(opacities[n])))
  return out


def pixel_weights(proj, px, py):
  """List of (gaussian index, w_i) at (px, py) and the final T."""
  order = sorted([n for n in range(len(proj)) if proj[n] is not None],
                 key=lambda n: proj[n][3])
  t = 1.0
  weights = []
  for n in order:
    u, v, inv, _, o = proj[n]
    d = np.array([px - u, py - v])
    alpha = min(0.99, o * math.exp(-0.5 * d @ inv @ d))
    if alpha < 1.0 / 255.0:
      continue
    if t * (1.0 - alpha) < 1e-4:
      break
    weights.append((n, alpha * t))
    t *= 1.0 - alpha
  return weights, t


def render(means, scales, quats, opacities, features, cam, background):
  """Returns (image [H, W, C], alpha [H, W], depth [H, W]) in float64."""
  proj = project(means, scales, quats, opacities, cam)
  height, width = cam['height'], cam['width']
  c = np.asarray(features).shape[1]
  image = np.zeros((height, width, c))
  alpha = np.zeros((height, width))
  depth = np.zeros((height, width))
  for i in range(height):
    for j in range(width):
      weights, t = pixel_weights(proj, j + 0.5, i + 0.5)
      for n, w in weights:
        image[i, j] += w * np.asarray(features[n], np.float64)
        depth[i, j] += w * proj[n][3]
      image[i, j] += t * np.asarray(background, np.float64)
      alpha[i, j] = 1.0 - t
  return image, alpha, depth


def weight_maps(means, scales, quats, opacities, cam):
  """[H, W, N] per-pixel compositing weights."""
  proj = project(means, scales, quats, opacities, cam)
  height, width = cam['height'], cam['width']
  maps = np.zeros((height, width, len(means)))
  for i in range(height):
    for j in range(width):
      for n, w in pixel_weights(proj, j + 0.5, i + 0.5)[0]:
        maps[i, j, n] = w
  return maps


def bilinear(maps, points):
  """Samples [H, W, N] maps at [P, 2] (x, y) points, pixel-centre grid."""
  height, width = maps.shape[:2]
  out = []
  for x, y in np.asarray(points, np.float64):
    sx = min(max(x - 0.5, 0.0), width - 1.0)
    sy = min(max(y - 0.5, 0.0), height - 1.0)
    x0 = min(int(math.floor(sx)), max(width - 2, 0))
    y0 = min(int(math.floor(sy)), max(height - 2, 0))
    x1, y1 = min(x0 + 1, width - 1), min(y0 + 1, height - 1)
    ax, ay = sx - x0, sy - y0
    out.append((1 - ax) * (1 - ay) * maps[y0, x0] + ax * (1 - ay) *
               maps[y0, x1] + (1 - ax) * ay * maps[y1, x0] +
               ax * ay * maps[y1, x1])
  return np.stack(out)
