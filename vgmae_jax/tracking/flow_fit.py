"""Test-time fit of a window's Gaussian motion to its frames (not in the paper).

The zero-shot tracker follows the flow rendered from the predicted
Gaussians' displacements. `fit_window_motion` keeps everything the model
predicted (frame-0 Gaussians, sizes, opacities, colours) and adjusts only the
displacements: each Gaussian of frames 1 .. k - 1 gets a 2-D image-plane
offset o_i^t (pixels) on top of its predicted mean, fitted with Adam to the
window's own frames under the warping loss of `tracking/flow_loss.py`
(brightness constancy of the rendered forward and backward flow). No labels
are used: it is the same self-supervised signal `model.flow_loss_weight`
trains with, applied to one window at inference. The result is a normal set
of Gaussians, tracked by `zero_shot.track_zero_shot` as before.

`objective='render'` fits the same offsets to the reconstruction MSE of
frames 1 .. k - 1 instead (the paper's training loss; needs 'colors' and the
background): a diagnostic of what that loss prefers (docs/motion_fit.md,
"Why motion is learned slowly"), not a tracker setting.

Offsets are image-plane shifts at each Gaussian's current depth: a pixel
shift (du, dv) at camera depth z is the camera-space shift
(du z / fx, dv z / fy, 0), mapped to world space with the camera's rotation.
"""
import functools
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import optax

from vgmae_jax import render
from vgmae_jax.tracking import flow_loss

Array = Any
GAUSSIAN_KEYS = ('means', 'scales', 'quats', 'opacities')
DEFAULT_LR = 0.1
OBJECTIVES = ('flow', 'render')


def shift_means(means: Array, offsets: Array,
                camera: render.Camera) -> Array:
  """Moves world-space means [..., 3] by image-plane offsets [..., 2] px."""
  _, depth = render.project_points(means, camera)
  cam_shift = jnp.stack([offsets[..., 0] * depth / camera.fx,
                         offsets[..., 1] * depth / camera.fy,
                         jnp.zeros_like(depth)], axis=-1)
  rotation = jnp.asarray(camera.rotation, means.dtype)
  return means + jnp.einsum('ji,...j->...i', rotation, cam_shift)


@functools.partial(jax.jit, static_argnames=('tile_size',))
def render_frames(gaussians: Mapping[str, Array], camera: render.Camera,
                  background: Array, *, tile_size: int = 16) -> jax.Array:
  """[k, H, W, 3] renders of a window ('means' [k, N, 3], 'colors'
  [k, N, 3] or [N, 3], shared 'scales', 'quats', 'opacities')."""
  means = gaussians['means']
  colors = jnp.broadcast_to(gaussians['colors'], means.shape)

  def one(m, c):
    return render.render(m, gaussians['scales'], gaussians['quats'],
                         gaussians['opacities'], c, camera, background,
                         tile_size=tile_size)['image']

  return jax.lax.map(lambda a: one(*a), (means, colors))


@functools.partial(jax.jit, static_argnames=('steps', 'tile_size',
                                             'objective'))
def _fit(clip, gaussians, camera, lr, background, *, steps, tile_size,
         objective):
  means = gaussians['means']

  def window(offsets):
    later = shift_means(means[1:], offsets, camera)
    return dict(gaussians, means=jnp.concatenate([means[:1], later], 0))

  def loss(offsets):
    if objective == 'render':
      frames = render_frames(window(offsets), camera, background,
                             tile_size=tile_size)
      return jnp.mean((frames[1:] - clip[1:])**2)
    return flow_loss.clip_flow_loss(clip, window(offsets), camera,
                                    tile_size=tile_size)

  opt = optax.adam(lr)
  offsets = jnp.zeros(means[1:].shape[:-1] + (2,), means.dtype)

  def body(_, carry):
    offsets, state = carry
    updates, state = opt.update(jax.grad(loss)(offsets), state)
    return optax.apply_updates(offsets, updates), state

  offsets, _ = jax.lax.fori_loop(0, steps, body, (offsets, opt.init(offsets)))
  return window(offsets)['means']


def fit_window_motion(clip: Array, gaussians: Mapping[str, Array],
                      camera: render.Camera, *, steps: int, lr: float = DEFAULT_LR,
                      objective: str = 'flow', background: Array = None,
                      tile_size: int = 16) -> dict[str, jax.Array]:
  """Refits one window's displacements to its frames (module docstring).

  Args:
    clip: float32 [k, S_h, S_w, 3] in [0, 1], the window the Gaussians were
      predicted from (the camera's size).
    gaussians: {'means' [k, N, 3], 'scales' [N, 3], 'quats' [N, 4],
      'opacities' [N]} (other keys are passed through unchanged).
    camera: the model's camera.
    steps: Adam steps (0 returns the Gaussians unchanged).
    lr: Adam learning rate, pixels per step.
    objective: 'flow' (the warping loss, default) or 'render' (the
      reconstruction MSE of frames 1 .. k - 1; needs gaussians['colors']
      and `background` [3]).
    tile_size: renderer tile edge (performance only).

  Returns:
    The same dict with 'means' of frames 1 .. k - 1 moved (frame 0 kept).

  Raises:
    ValueError: on a bad step count, rate or mismatched shapes.
  """
  if int(steps) < 0:
    raise ValueError(f'steps: expected >= 0, got {steps}')
  if not float(lr) > 0:
    raise ValueError(f'lr: expected > 0, got {lr}')
  if objective not in OBJECTIVES:
    raise ValueError(f'objective: expected one of {OBJECTIVES}, got '
                     f'{objective!r}')
  needed = GAUSSIAN_KEYS + (('colors',) if objective == 'render' else ())
  missing = [k for k in needed if k not in gaussians]
  if missing:
    raise ValueError(f'gaussians: missing keys {missing}, got '
                     f'{sorted(gaussians)}')
  means = jnp.asarray(gaussians['means'], jnp.float32)
  clip = jnp.asarray(clip, jnp.float32)
  expected = (means.shape[0], camera.height, camera.width, 3)
  if means.ndim != 3 or clip.shape != expected:
    raise ValueError(f'clip: expected shape [k, S_h, S_w, 3] = {expected} '
                     f"(gaussians['means'] {tuple(means.shape)} and the "
                     f'camera), got {tuple(clip.shape)}')
  out = dict(gaussians)
  if int(steps) == 0 or means.shape[0] < 2:
    return out
  if objective == 'render' and background is None:
    raise ValueError("background: objective='render' needs the model's "
                     'background colour [3], got None')
  core = {k: jnp.asarray(gaussians[k], jnp.float32) for k in needed}
  background = jnp.zeros((3,)) if background is None else background
  out['means'] = _fit(clip, core, camera, jnp.float32(lr),
                      jnp.asarray(background, jnp.float32), steps=int(steps),
                      tile_size=int(tile_size), objective=objective)
  return out
