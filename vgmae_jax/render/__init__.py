"""Differentiable 3-D Gaussian splatting in pure jax.numpy.

Public API (conventions in `splat.py`, `camera.py` and `docs/renderer.md`):

* `Camera`, `default_camera(height, width, fov_deg, tz)`,
  `project_points(points, camera) -> (uv, depth)`.
* `render(means, scales, quats, opacities, features, camera, background,
  **perf_opts) -> {'image', 'alpha', 'depth'}`.
* `contribution_weights(means, scales, quats, opacities, camera, points)
  -> [P, N]` (also the render argument order).
"""

from vgmae_jax.render.camera import Camera
from vgmae_jax.render.camera import default_camera
from vgmae_jax.render.camera import project_gaussians
from vgmae_jax.render.camera import project_points
from vgmae_jax.render.splat import contribution_weights
from vgmae_jax.render.splat import render

__all__ = [
    'Camera', 'default_camera', 'project_points', 'project_gaussians',
    'render', 'contribution_weights'
]
