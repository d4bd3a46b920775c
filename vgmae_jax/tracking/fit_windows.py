"""The test-time motion fit of many windows in one call, with warm starts.

`flow_fit.fit_window_motion` fits one window. `fit_windows_motion` fits a
group of consecutive windows of a video in one jitted call (the windows of
`tracking/windows.py`: window w covers frames s_w .. s_w + k - 1):

* warm_start=False: the windows are independent; the fit is vmapped over
  them (the same per-window math as `fit_window_motion`; tested to the
  float tolerance of batched kernels).
* warm_start=True: a `lax.scan` over the windows in order; window w starts
  from window w - 1's fitted motion instead of the model's
  (`warm_start_offsets`), so fewer steps reach the same fit. The scan's
  carry (the last window's fitted Gaussians) is returned, so the next
  group of the same video continues the chain.

Warm start (constant velocity): window w's frame 0 is frame j = s_w -
s_{w-1} of window w - 1 (j = k - 1 except for a last window shifted to end
at the video's end). Window w - 1's fitted velocity arriving at that frame
is the flow v(p) = sum_i w_i(p) (x_i^j - x_i^{j-1}) / sum_i w_i(p),
rendered with window w - 1's frame-j Gaussians (their compositing weights
w_i, `render.contribution_weights`) and normalised by their mass. Each
Gaussian g of window w starts at x_g^t = x_g^0 + t v(x_g^0) in its frames
t = 1 .. k - 1; where the mass at x_g^0 is below `WARM_MIN_MASS` (nothing
of window w - 1 is there) it keeps the model's motion.
"""
import functools
from typing import Any, Mapping

import jax
import jax.numpy as jnp

from vgmae_jax import render
from vgmae_jax.tracking import flow_fit

Array = Any
WARM_MIN_MASS = 1e-3
GEOMETRY_KEYS = ('scales', 'quats', 'opacities')


def warm_start_offsets(prev_means: Array, prev_geometry: Mapping[str, Array],
                       means: Array, camera: render.Camera,
                       shared: Array) -> jax.Array:
  """Starting offsets of a window from its predecessor's fitted motion.

  Args:
    prev_means: [k, N', 3] window w - 1's fitted means.
    prev_geometry: its 'scales' [N', 3], 'quats' [N', 4], 'opacities' [N'].
    means: [k, N, 3] window w's predicted means.
    camera: the model's camera.
    shared: int scalar j in [1, k - 1]: window w's frame 0 is window
      w - 1's frame j.

  Returns:
    [k - 1, N, 2] image-plane offsets (pixels) for `flow_fit.fit_offsets`
    (module docstring).
  """
  prev_uv, _ = render.project_points(prev_means, camera)
  velocity = (jnp.take(prev_uv, shared, axis=0)
              - jnp.take(prev_uv, shared - 1, axis=0))  # [N', 2]
  uv, _ = render.project_points(means, camera)  # [k, N, 2]
  weights = render.contribution_weights(
      jnp.take(prev_means, shared, axis=0), prev_geometry['scales'],
      prev_geometry['quats'], prev_geometry['opacities'], camera, uv[0])
  mass = jnp.sum(weights, axis=1, keepdims=True)  # [N, 1]
  flow = weights @ velocity / jnp.maximum(mass, WARM_MIN_MASS)
  steps = jnp.arange(1, means.shape[0], dtype=uv.dtype)[:, None, None]
  target = uv[:1] + steps * flow[None]
  return jnp.where(mass[None] >= WARM_MIN_MASS, target - uv[1:], 0.)


def empty_carry(num_frames: int, num_gaussians: int) -> dict[str, Array]:
  """The carry of a video's first group: no predecessor ('valid' False)."""
  return {'means': jnp.zeros((num_frames, num_gaussians, 3)),
          'scales': jnp.ones((num_gaussians, 3)),
          'quats': jnp.tile(jnp.asarray([[1., 0., 0., 0.]]),
                            (num_gaussians, 1)),
          'opacities': jnp.zeros((num_gaussians,)),
          'valid': jnp.asarray(False)}


@functools.partial(jax.jit, static_argnames=('settings', 'warm_start'))
def _fit_windows(clips, core, camera, lr, background, shared, carry, *,
                 settings, warm_start):
  num, k, n = core['means'].shape[:3]
  zeros = jnp.zeros((num, k - 1, n, 2))

  def fit(clip, gaussians, offsets):
    offsets = flow_fit.fit_offsets(clip, gaussians, camera, offsets, lr,
                                   background, settings)
    return flow_fit.window_means(gaussians['means'], offsets, camera)

  def as_carry(means, gaussians):
    return {'means': means, **{k: gaussians[k] for k in GEOMETRY_KEYS},
            'valid': jnp.asarray(True)}

  if not warm_start:
    means = jax.vmap(fit)(clips, core, zeros)
    last = jax.tree.map(lambda a: a[-1], core)
    return means, as_carry(means[-1], last)

  def body(carry, inputs):
    clip, gaussians, offsets, j = inputs
    warm = warm_start_offsets(carry['means'], carry, gaussians['means'],
                              camera, j)
    means = fit(clip, gaussians, jnp.where(carry['valid'], warm, offsets))
    return as_carry(means, gaussians), means

  carry, means = jax.lax.scan(body, carry, (clips, core, zeros, shared))
  return means, carry


def fit_windows_motion(clips: Array, gaussians: Mapping[str, Array],
                       camera: render.Camera, *, steps: int,
                       lr: float = flow_fit.DEFAULT_LR,
                       solver: str = 'adam', schedule: str = 'constant',
                       coarse_steps: int = 0, weights_every: int = 0,
                       gain: bool = False, smooth: float = 0.0,
                       warm_start: bool = False, shared: Array = None,
                       carry: Mapping[str, Array] | None = None,
                       tile_size: int = 16
                       ) -> tuple[dict[str, jax.Array], dict[str, Array]]:
  """Fits the motion of consecutive windows in one call (module docstring).

  Args:
    clips: float32 [W, k, S_h, S_w, 3] in [0, 1], the windows in video order.
    gaussians: {'means' [W, k, N, 3], 'scales' [W, N, 3], 'quats'
      [W, N, 4], 'opacities' [W, N]} (other keys are passed through).
    camera: the model's camera.
    steps, lr, tile_size: as `flow_fit.fit_window_motion`.
    solver, schedule, coarse_steps, weights_every, gain, smooth:
      `flow_fit.FitSettings`.
    warm_start: start each window from its predecessor's fitted motion.
    shared: int [W]: window w's frame 0 is frame shared[w] of window w - 1
      (default k - 1 for every window, the stride of `windows.
      window_starts`); shared[0] refers to the carry's window.
    carry: the carry a previous call on the same video returned (None:
      this group starts the video, its first window starts cold).

  Returns:
    (the Gaussians with 'means' [W, k, N, 3] fitted, the carry for the
    next group).

  Raises:
    ValueError: on a bad setting or mismatched shapes (one line).
  """
  flow_fit.check_settings(steps=steps, lr=lr, solver=solver,
                          schedule=schedule, coarse_steps=coarse_steps,
                          weights_every=weights_every, gain=gain,
                          smooth=smooth, camera=camera)
  missing = [k for k in flow_fit.GAUSSIAN_KEYS if k not in gaussians]
  if missing:
    raise ValueError(f'gaussians: missing keys {missing}, got '
                     f'{sorted(gaussians)}')
  core = {k: jnp.asarray(gaussians[k], jnp.float32)
          for k in flow_fit.GAUSSIAN_KEYS}
  means = core['means']
  clips = jnp.asarray(clips, jnp.float32)
  if means.ndim != 4 or means.shape[1] < 2:
    raise ValueError(f"gaussians['means']: expected [W, k, N, 3] with k >= "
                     f'2, got {tuple(means.shape)}')
  num, k, n = means.shape[:3]
  expected = (num, k, camera.height, camera.width, 3)
  if clips.shape != expected:
    raise ValueError(f'clips: expected shape [W, k, S_h, S_w, 3] = '
                     f'{expected}, got {tuple(clips.shape)}')
  shared = jnp.full((num,), k - 1, jnp.int32) if shared is None else (
      jnp.asarray(shared, jnp.int32))
  if shared.shape != (num,):
    raise ValueError(f'shared: expected shape [W] = ({num},), got '
                     f'{tuple(shared.shape)}')
  carry = empty_carry(k, n) if carry is None else carry
  settings = flow_fit.FitSettings(
      steps=int(steps), solver=solver, schedule=schedule,
      coarse_steps=int(coarse_steps), weights_every=int(weights_every),
      tile_size=int(tile_size),
      tile_capacity=flow_fit.tile_capacity_for(core, camera, solver=solver,
                                               steps=steps),
      gain=bool(gain), smooth=float(smooth))
  fitted, carry = _fit_windows(
      clips, core, camera, jnp.float32(lr), jnp.zeros((3,)), shared, carry,
      settings=settings, warm_start=bool(warm_start))
  return dict(gaussians, means=fitted), carry
