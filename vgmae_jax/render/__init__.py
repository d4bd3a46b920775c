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

"""Differentiable 3-D Gaussian splatting in pure jax.numpy.

Public API (conventions in `splat.py`, `camera.py` and `docs/renderer.md`):

* `Camera`, `default_camera(height, width, fov_deg, tz)`,
  `project_points(points, camera) -> (uv, depth)`.
* Per-frame cameras (a `Camera` whose fields carry a leading frame axis):
  `posed_camera(base, rotvec, translation, log_focal)`, `is_per_frame`,
  `frame_camera(camera, t)`, `frame_slice`, `project_frames(points [T, ...,
  3], camera)`. `render` takes one frame's camera; vmap it over frames.
* `render(means, scales, quats, opacities, features, camera, background,
  **perf_opts) -> {'image', 'alpha', 'depth'}`.
* `contribution_weights(means, scales, quats, opacities, camera, points)
  -> [P, N]` (also the render argument order).
* `rendered_flow` (imported explicitly): the one-step flow of moving
  Gaussians rendered as a colour, and bilinear sampling at points.
"""

from vgmae_jax.render.camera import Camera
from vgmae_jax.render.camera import default_camera
from vgmae_jax.render.camera import frame_camera
from vgmae_jax.render.camera import frame_slice
from vgmae_jax.render.camera import is_per_frame
from vgmae_jax.render.camera import posed_camera
from vgmae_jax.render.camera import project_frames
from vgmae_jax.render.camera import project_gaussians
from vgmae_jax.render.camera import project_points
from vgmae_jax.render.splat import contribution_weights
from vgmae_jax.render.splat import render

__all__ = [
    'Camera', 'default_camera', 'project_points', 'project_gaussians',
    'render', 'contribution_weights', 'is_per_frame', 'frame_camera',
    'frame_slice', 'posed_camera', 'project_frames'
]
