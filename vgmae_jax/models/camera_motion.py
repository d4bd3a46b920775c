"""A per-frame camera the decoder predicts (`model.camera_motion`).

Not in the paper: its Limitations name the static camera as a cause of its
zero-shot failures (camera motion must then be explained by moving every
Gaussian). With `camera_motion = 'pose'` the decoder gets T - 1 extra query
tokens (frames 1 .. T - 1; mask token + a learnable per-frame embedding,
initialised like the Gaussian queries), attending to everything like the
Gaussian queries do, and a linear head (no bias, zero-initialised) maps each
to 7 pose channels:

  [0:3] axis-angle rotation of the camera about frame 0's optical centre
        (radians; camera axes x right, y down, z forward, so z rolls the
        image about its centre)
  [3:6] translation added to the world-to-camera map in frame-0 camera
        axes (world units; +x shifts the scene right in the image, i.e. the
        camera pans left; z moves the scene along the optical axis)
  [6]   log focal-length scale (a zoom about the principal point)

each relative to frame 0, whose camera is the paper's (`vgmae.make_camera`).
The zero initialisation makes every frame's camera the paper's static camera
at step 0, so training starts where the paper does. Frame t's camera is
`render.posed_camera(base, rotvec_t, translation_t, log_focal_t)`; the renderer,
the warping loss and the zero-shot tracker use it for frame t (a Gaussian's
image motion is its projection under frame t + 1's camera minus its
projection under frame t's).

`camera_motion = 'none'` (default, the paper): no camera tokens or head.
"""
import jax
import jax.numpy as jnp

from vgmae_jax import render

CAMERA_MOTIONS = ('none', 'pose')
NUM_POSE_CHANNELS = 7
ROTATION = slice(0, 3)
TRANSLATION = slice(3, 6)
LOG_FOCAL = 6


def check_option(camera_motion: str) -> None:
  """Raises ValueError naming `model.camera_motion` unless it is known."""
  if camera_motion not in CAMERA_MOTIONS:
    raise ValueError(f'model.camera_motion: expected one of {CAMERA_MOTIONS},'
                     f' got {camera_motion!r}')


def pose_with_frame0(raw: jax.Array) -> jax.Array:
  """Head outputs [B, T-1, 7] -> poses [B, T, 7] with frame 0's = 0."""
  if raw.ndim != 3 or raw.shape[-1] != NUM_POSE_CHANNELS:
    raise ValueError(f'raw camera pose: expected [B, T-1, '
                     f'{NUM_POSE_CHANNELS}], got {raw.shape}')
  return jnp.concatenate([jnp.zeros_like(raw[:, :1]), raw], axis=1)


def cameras_from_pose(base: render.Camera, pose: jax.Array) -> render.Camera:
  """Per-frame cameras [..., T] from poses [..., T, 7] (module docstring)."""
  return render.posed_camera(base, pose[..., ROTATION],
                             pose[..., TRANSLATION], pose[..., LOG_FOCAL])


def clip_camera(cameras: render.Camera, index: int) -> render.Camera:
  """Clip `index` of batched per-frame cameras [B, T] -> cameras [T]."""
  return jax.tree.map(lambda x: x[index], cameras)


def camera_path(cameras: render.Camera, base: render.Camera,
                plane_z: float = 0.0) -> jax.Array:
  """Where each frame's view lies in frame 0's image: [T, 5, 2] pixels.

  For frame t, the image centre and the four corners (in that order: centre,
  top-left, top-right, bottom-right, bottom-left) are cast as rays from
  frame t's camera onto the world plane z = plane_z (the paper camera's
  plane at depth t_z for 0) and projected with `base` (frame 0's camera).
  Drawn over frame 0, the centres trace the camera's path and the corners
  its view (pan, roll and zoom at a glance).

  Args:
    cameras: per-frame cameras (fields [T]).
    base: frame 0's camera (shared fields).
    plane_z: world z of the plane the views are cast on.
  """
  w, h = float(base.width), float(base.height)
  pixels = jnp.asarray([[w / 2, h / 2], [0., 0.], [w, 0.], [w, h], [0., h]])

  def one(cam):
    rays = jnp.stack([(pixels[:, 0] - cam.cx) / cam.fx,
                      (pixels[:, 1] - cam.cy) / cam.fy,
                      jnp.ones(5)], -1) @ cam.rotation     # R^T d, [5, 3]
    origin = -cam.rotation.T @ cam.translation             # camera centre
    s = (plane_z - origin[2]) / rays[:, 2]
    world = origin + s[:, None] * rays
    return render.project_points(world, base)[0]

  return jax.vmap(one)(cameras)
