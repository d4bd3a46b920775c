"""Test-time fit of a window's Gaussian motion to its frames (not in the paper).

The zero-shot tracker follows the flow rendered from the predicted
Gaussians' displacements. `fit_window_motion` keeps everything the model
predicted (frame-0 Gaussians, sizes, opacities, colours) and adjusts only the
displacements: each Gaussian of frames 1 .. k - 1 gets a 2-D image-plane
offset o_i^t (pixels) on top of its predicted mean, fitted with Adam to the
window's own frames under the warping loss of `train/flow_loss.py`
(brightness constancy of the rendered forward and backward flow). No labels
are used: it is the same self-supervised signal `model.flow_loss_weight`
trains with, applied to one window at inference. The result is a normal set
of Gaussians, tracked by `zero_shot.track_zero_shot` as before.

`objective='render'` fits the same offsets to the reconstruction MSE of
frames 1 .. k - 1 instead (the paper's training loss; needs 'colors' and the
background): a diagnostic of what that loss prefers (docs/log/
2026-12-24_motion_fit.md, "Why motion is learned slowly"), not a tracker
setting.

Offsets are image-plane shifts at each Gaussian's current depth: a pixel
shift (du, dv) at camera depth z is the camera-space shift
(du z / fx, dv z / fy, 0), mapped to world space with the camera's rotation.
"""
import dataclasses
import functools
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np
import optax

from vgmae_jax import render
from vgmae_jax.tracking import flow_weights
from vgmae_jax.tracking import gauss_newton
from vgmae_jax.train import flow_loss

Array = Any
GAUSSIAN_KEYS = ('means', 'scales', 'quats', 'opacities')
DEFAULT_LR = 0.1
OBJECTIVES = ('flow', 'render')
SOLVERS = ('adam', 'gauss_newton')
SCHEDULES = ('constant', 'cosine')
COARSE_FACTOR = 2  # the coarse level of `coarse_steps`: 1/2 of the size
MAX_SMOOTH = 8.0  # largest `FitSettings.smooth` (pixels)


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


@dataclasses.dataclass(frozen=True)
class FitSettings:
  """How a window's motion is fitted (static: each value compiles once).

  Attributes:
    steps: steps at the camera's size (Adam steps or Gauss-Newton steps).
    solver: 'adam' (default) or 'gauss_newton' (`tracking/gauss_newton.py`).
    schedule: Adam rate schedule: 'constant' (default) or 'cosine' (decays
      to 0 over each level's steps).
    coarse_steps: steps at 1/`COARSE_FACTOR` of the size first
      (coarse-to-fine; 0 = off).
    weights_every: 0 (default): the flow is re-rendered with the tiled
      renderer on every step (Adam; the Gauss-Newton solver then recomputes
      its dense weights every step); r >= 1: the dense compositing weights
      (`tracking/flow_weights.py`) of frames 1 .. k - 1 are recomputed every
      r steps and applied by matmul in between.
    objective: 'flow' or 'render' (module docstring).
    tile_size: renderer tile edge (performance only).
    tile_capacity: Gauss-Newton at the full size: 0 = dense weights, L > 0
      = per-tile weights of L slots (performance only; the wrappers set it
      from the Gaussians, `gauss_newton.tile_capacity`).
    gain: Gauss-Newton only: whenever the weights are recomputed, rescale
      frame t + 1 of every pair by its per-channel gain against frame t on
      the pixels the current flow maps into the image (`gauss_newton.
      pair_gain`), so a global brightness / colour change does not pull
      the flow (default off).
    smooth: > 0: the fit compares the window's frames blurred by a
      Gaussian of this many pixels of the camera (`flow_weights.
      smooth_frames`), both solvers; 0 = the frames as given (default).
  """
  steps: int
  solver: str = 'adam'
  schedule: str = 'constant'
  coarse_steps: int = 0
  weights_every: int = 0
  objective: str = 'flow'
  tile_size: int = 16
  tile_capacity: int = 0
  gain: bool = False
  smooth: float = 0.0


def tile_capacity_for(gaussians: Mapping[str, Array], camera: render.Camera,
                      *, solver: str, steps: int) -> int:
  """`FitSettings.tile_capacity` for concrete Gaussians: the Gauss-Newton
  fit's per-tile slots (`gauss_newton.tile_capacity`), 0 otherwise."""
  if solver != 'gauss_newton' or not int(steps):
    return 0
  return gauss_newton.tile_capacity(gaussians, camera)


def check_settings(*, steps: int, lr: float = DEFAULT_LR,
                   solver: str = 'adam', schedule: str = 'constant',
                   coarse_steps: int = 0, weights_every: int = 0,
                   objective: str = 'flow', gain: bool = False,
                   smooth: float = 0.0, prefix: str = '',
                   camera: render.Camera | None = None) -> None:
  """Raises a one-line ValueError naming the first bad fit setting.

  `prefix` is prepended to the names in the message (e.g. 'fit_' for the
  config fields `fit_steps`, `fit_solver`, ...). With a camera, a coarse
  level must divide its size.
  """
  ints = {'steps': steps, 'coarse_steps': coarse_steps,
          'weights_every': weights_every}
  for name, value in ints.items():
    if isinstance(value, bool) or int(value) != value:
      raise ValueError(f'{prefix}{name}: expected an integer >= 0, got '
                       f'{value!r}')
    if int(value) < 0:
      raise ValueError(f'{prefix}{name}: expected >= 0, got {value}')
  if not float(lr) > 0:
    raise ValueError(f'{prefix}lr: expected > 0, got {lr}')
  for name, value, allowed in (('solver', solver, SOLVERS),
                               ('schedule', schedule, SCHEDULES),
                               ('objective', objective, OBJECTIVES)):
    if value not in allowed:
      raise ValueError(f'{prefix}{name}: expected one of {allowed}, got '
                       f'{value!r}')
  if solver == 'gauss_newton' and objective != 'flow':
    raise ValueError(f"{prefix}solver: 'gauss_newton' fits the warping "
                     f"loss only (objective='flow'), got objective="
                     f'{objective!r}')
  if not isinstance(gain, (bool, np.bool_)):
    raise ValueError(f'{prefix}gain: expected True or False, got {gain!r}')
  if gain and solver != 'gauss_newton':
    raise ValueError(f"{prefix}gain: the per-pair gain is a Gauss-Newton "
                     f"option, got solver={solver!r} (use 'gauss_newton')")
  if (isinstance(smooth, (bool, np.bool_))
      or not isinstance(smooth, (int, float, np.integer, np.floating))
      or not 0 <= float(smooth) <= MAX_SMOOTH):
    raise ValueError(f'{prefix}smooth: expected a blur sigma in [0, '
                     f'{MAX_SMOOTH}] pixels, got {smooth!r}')
  if schedule != 'constant' and solver != 'adam':
    raise ValueError(f"{prefix}schedule: {schedule!r} is an Adam rate "
                     f"schedule, got solver={solver!r} (use 'constant')")
  if camera is not None and int(coarse_steps) and (
      camera.height % COARSE_FACTOR or camera.width % COARSE_FACTOR):
    raise ValueError(f'{prefix}coarse_steps: the coarse level needs a '
                     f'camera size divisible by {COARSE_FACTOR}, got '
                     f'{camera.height}x{camera.width}')


def window_means(means: Array, offsets: Array,
                 camera: render.Camera) -> jax.Array:
  """means [k, N, 3] with frames 1 .. k - 1 shifted by offsets [k - 1, N, 2]
  pixels (`shift_means`); frame 0 is kept."""
  later = shift_means(means[1:], offsets, camera)
  return jnp.concatenate([means[:1], later], axis=0)


def _adam_offsets(clip, gaussians, camera, offsets, lr, background, *,
                  steps, settings, factor):
  """Adam steps on the offsets at 1/factor of the camera's size."""
  means = gaussians['means']
  level = flow_weights.scaled_camera(camera, factor)
  frames = (flow_weights.downsample_frames(clip, factor) if factor > 1
            else clip)
  window = lambda o: dict(gaussians, means=window_means(means, o, camera))

  def loss(o, weights):
    if settings.objective == 'render':
      rendered = render_frames(window(o), level, background,
                               tile_size=settings.tile_size)
      return jnp.mean((rendered[1:] - frames[1:])**2)
    if weights is None:
      return flow_loss.clip_flow_loss(frames, window(o), level,
                                      tile_size=settings.tile_size)
    uv, _ = render.project_points(window_means(means, o, camera), level)
    flows = flow_weights.flows_from_weights(weights, uv, level.height,
                                            level.width)
    return flow_loss.warp_loss(frames, flows)

  rate = lr
  if settings.schedule == 'cosine':
    rate = optax.cosine_decay_schedule(lr, max(int(steps), 1))
  opt = optax.adam(rate)

  def run(carry, num, weights):
    def body(_, carry):
      o, state = carry
      updates, state = opt.update(jax.grad(loss)(o, weights), state)
      return optax.apply_updates(o, updates), state
    return jax.lax.fori_loop(0, num, body, carry)

  carry = (offsets, opt.init(offsets))
  every = int(settings.weights_every)
  if settings.objective == 'render' or not every:
    return run(carry, int(steps), None)[0]
  first = flow_weights.window_weights(means[:1], gaussians, level)

  def chunk(carry, num):
    later = flow_weights.window_weights(
        window_means(means, carry[0], camera)[1:], gaussians, level)
    return run(carry, num, jnp.concatenate([first, later], axis=0))

  carry = jax.lax.fori_loop(0, int(steps) // every,
                            lambda _, c: chunk(c, every), carry)
  if int(steps) % every:
    carry = chunk(carry, int(steps) % every)
  return carry[0]


def fit_offsets(clip: Array, gaussians: Mapping[str, Array],
                camera: render.Camera, offsets: Array, lr: Array,
                background: Array, settings: FitSettings) -> jax.Array:
  """The fit's offsets [k - 1, N, 2] from starting ones (traceable; vmaps
  over windows, `tracking/fit_windows.py`). Settings must be checked."""
  levels = ((COARSE_FACTOR, settings.coarse_steps), (1, settings.steps))
  means = gaussians['means']
  clip = flow_weights.smooth_frames(clip, settings.smooth)
  for factor, steps in levels:
    if not steps:
      continue
    if settings.solver == 'gauss_newton':
      offsets = gauss_newton.fit_offsets(
          clip, gaussians, camera, offsets,
          window_means=lambda o: window_means(means, o, camera),
          steps=steps, weights_every=settings.weights_every, factor=factor,
          tile_capacity=settings.tile_capacity if factor == 1 else 0,
          gain=settings.gain)
    else:
      offsets = _adam_offsets(clip, gaussians, camera, offsets, lr,
                              background, steps=steps, settings=settings,
                              factor=factor)
  return offsets


@functools.partial(jax.jit, static_argnames=('settings',))
def _fit(clip, gaussians, camera, lr, background, offsets, *, settings):
  offsets = fit_offsets(clip, gaussians, camera, offsets, lr, background,
                        settings)
  return window_means(gaussians['means'], offsets, camera)


def fit_window_motion(clip: Array, gaussians: Mapping[str, Array],
                      camera: render.Camera, *, steps: int,
                      lr: float = DEFAULT_LR, objective: str = 'flow',
                      background: Array = None, tile_size: int = 16,
                      solver: str = 'adam', schedule: str = 'constant',
                      coarse_steps: int = 0, weights_every: int = 0,
                      gain: bool = False, smooth: float = 0.0,
                      init_offsets: Array = None) -> dict[str, jax.Array]:
  """Refits one window's displacements to its frames (module docstring).

  Args:
    clip: float32 [k, S_h, S_w, 3] in [0, 1], the window the Gaussians were
      predicted from (the camera's size).
    gaussians: {'means' [k, N, 3], 'scales' [N, 3], 'quats' [N, 4],
      'opacities' [N]} (other keys are passed through unchanged).
    camera: the model's camera.
    steps: steps at the camera's size (0 with coarse_steps = 0 returns the
      Gaussians unchanged).
    lr: Adam learning rate, pixels per step.
    objective: 'flow' (the warping loss, default) or 'render' (the
      reconstruction MSE of frames 1 .. k - 1; needs gaussians['colors']
      and `background` [3]).
    tile_size: renderer tile edge (performance only).
    solver, schedule, coarse_steps, weights_every, gain, smooth: see
      `FitSettings` (defaults: the plain Adam fit).
    init_offsets: [k - 1, N, 2] starting image-plane offsets in pixels
      (None = zeros: start from the model's prediction), e.g.
      `fit_windows.warm_start_offsets`.

  Returns:
    The same dict with 'means' of frames 1 .. k - 1 moved (frame 0 kept).

  Raises:
    ValueError: on a bad setting (one line naming it) or mismatched shapes.
  """
  check_settings(steps=steps, lr=lr, solver=solver, schedule=schedule,
                 coarse_steps=coarse_steps, weights_every=weights_every,
                 objective=objective, gain=gain, smooth=smooth,
                 camera=camera)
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
  if (int(steps) == 0 and int(coarse_steps) == 0) or means.shape[0] < 2:
    return out
  if objective == 'render' and background is None:
    raise ValueError("background: objective='render' needs the model's "
                     'background colour [3], got None')
  shape = means[1:].shape[:-1] + (2,)
  if init_offsets is None:
    init_offsets = jnp.zeros(shape, jnp.float32)
  init_offsets = jnp.asarray(init_offsets, jnp.float32)
  if init_offsets.shape != shape:
    raise ValueError(f'init_offsets: expected shape [k - 1, N, 2] = {shape}, '
                     f'got {tuple(init_offsets.shape)}')
  core = {k: jnp.asarray(gaussians[k], jnp.float32) for k in needed}
  background = jnp.zeros((3,)) if background is None else background
  settings = FitSettings(
      steps=int(steps), solver=solver, schedule=schedule,
      coarse_steps=int(coarse_steps), weights_every=int(weights_every),
      objective=objective, tile_size=int(tile_size),
      tile_capacity=tile_capacity_for(core, camera, solver=solver,
                                      steps=steps),
      gain=bool(gain), smooth=float(smooth))
  out['means'] = _fit(clip, core, camera, jnp.float32(lr),
                      jnp.asarray(background, jnp.float32), init_offsets,
                      settings=settings)
  return out
