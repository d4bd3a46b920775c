"""Gaussian head activations and the integration of per-frame deltas.

The frame-0 head predicts 14 raw channels per Gaussian (paper section 2.2):

  [0:3]   mean       mean_bound * tanh              world units, (x, y, z)
  [3:6]   scale      scale_max * sigmoid            world units
  [6:10]  rotation   normalise(raw + (1, 0, 0, 0))  unit quaternion (w, x, y, z)
  [10:13] colour     sigmoid                        RGB in [0, 1]
  [13]    opacity    sigmoid(raw + opacity_bias)    in [0, 1]

The constant 1 added to w makes a zero (or small) raw output the identity
rotation, keeps the 4-vector away from the origin where normalisation is
ill-conditioned, and leaves every rotation reachable.

`rotation='shoemake'` is the authors' released code instead: with
(u1, u2, u3) = sigmoid(raw[6:9]) (raw[9] is unused), Shoemake's uniform
mapping of the unit cube to unit quaternions,
  (w, x, y, z) = (sqrt(1 - u1) sin(2 pi u2), sqrt(1 - u1) cos(2 pi u2),
                  sqrt(u1) sin(2 pi u3),     sqrt(u1) cos(2 pi u3)),
already unit length (uniform u gives rotations uniform on SO(3)). The two
forms are different functions of the raw channels, so a checkpoint is only
right with the form it was trained with.

The delta head (frames t >= 1) predicts 6 raw channels:

  [0:3]   delta-mean   delta_mean_bound * tanh, integrated cumulatively:
                       mean_t = mean_{t-1} + delta_t (mean_t = mean_0 when
                       delta_mean is off)
  [3:6]   delta-colour logit offset relative to frame 0 (the authors' code):
                       colour_t = sigmoid(logit_0 + delta_t) (colour_t =
                       colour_0 when delta_color is off). The paper writes the
                       cumulative form; this one cannot drift out of range.
                       `color_delta_form='absolute'`: the channels are frame
                       t's own logits, colour_t = sigmoid(delta_t) (the
                       authors' released configuration, rgb_deltas off).

Scale, rotation and opacity keep their frame-0 values in every frame.
"""
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

NUM_CHANNELS = 14
NUM_DELTA_CHANNELS = 6
# Frame-0 head channels (module docstring).
MEAN = slice(0, 3)
SCALE = slice(3, 6)
ROTATION = slice(6, 10)
COLOR = slice(10, 13)
OPACITY = 13
# Delta head channels.
DELTA_MEAN = slice(0, 3)
DELTA_COLOR = slice(3, 6)


ROTATIONS = ('normalize', 'shoemake')


def shoemake_quaternion(u: jax.Array) -> jax.Array:
  """Unit quaternions (w, x, y, z) [..., 4] from u in [0, 1]^3 [..., 3]
  (module docstring, Shoemake's uniform mapping)."""
  u1, u2, u3 = u[..., 0:1], u[..., 1:2], u[..., 2:3]
  a, b = jnp.sqrt(1.0 - u1), jnp.sqrt(u1)
  return jnp.concatenate([a * jnp.sin(2 * jnp.pi * u2),
                          a * jnp.cos(2 * jnp.pi * u2),
                          b * jnp.sin(2 * jnp.pi * u3),
                          b * jnp.cos(2 * jnp.pi * u3)], -1)


def frame0(raw: jax.Array, *, mean_bound: Any, scale_max: float,
           opacity_bias: float,
           mean_offset: Any = None,
           rotation: str = 'normalize') -> dict[str, jax.Array]:
  """Activates the frame-0 head output.

  Args:
    raw: float [..., N, 14] head output.
    mean_bound: scalar or per-axis (x, y, z) bound of mean = bound * tanh.
    scale_max, opacity_bias: see module docstring.
    mean_offset: optional [N, 3] pre-activation offset added to the mean
      channels (e.g. `grid_mean_offset`, which starts the Gaussians on a grid
      covering the image); None = no offset (the paper).
    rotation: 'normalize' | 'shoemake' (module docstring).

  Returns:
    dict: 'means' [..., N, 3], 'scales' [..., N, 3], 'quats' [..., N, 4]
    (unit, w first), 'opacities' [..., N], 'colors' [..., N, 3],
    'color_logits' [..., N, 3].
  """
  if raw.shape[-1] != NUM_CHANNELS:
    raise ValueError(
        f'raw: expected {NUM_CHANNELS} channels, got shape {raw.shape}')
  if not scale_max > 0.:
    raise ValueError(f'scale_max: expected > 0, got {scale_max}')
  if rotation == 'shoemake':
    quat = shoemake_quaternion(jax.nn.sigmoid(raw[..., ROTATION][..., :3]))
  elif rotation == 'normalize':
    quat = raw[..., ROTATION] + jnp.asarray([1., 0., 0., 0.], raw.dtype)
    quat = quat * jax.lax.rsqrt(jnp.sum(quat**2, -1, keepdims=True) + 1e-12)
  else:
    raise ValueError(f'model.rotation_head: expected one of {ROTATIONS}, got '
                     f'{rotation!r}')
  color_logits = raw[..., COLOR]
  mean_raw = raw[..., MEAN]
  if mean_offset is not None:
    mean_raw = mean_raw + jnp.asarray(mean_offset, raw.dtype)
  return {
      'means': jnp.asarray(mean_bound, raw.dtype) * jnp.tanh(mean_raw),
      'scales': scale_max * jax.nn.sigmoid(raw[..., SCALE]),
      'quats': quat,
      'opacities': jax.nn.sigmoid(raw[..., OPACITY] + opacity_bias),
      'colors': jax.nn.sigmoid(color_logits),
      'color_logits': color_logits,
  }


def grid_mean_offset(num_gaussians: int, *, mean_bound: Any,
                     half_extent: float, per_cell: int = 1) -> np.ndarray:
  """Pre-tanh offsets [N, 3] that place N Gaussians on a square grid.

  The grid has ceil(sqrt(C)) columns of C = N / per_cell cells and covers
  [-half_extent, half_extent]^2 in world x and y (cell centres) at world
  z = 0; with the default camera (R = I, t_z = camera_tz) half_extent =
  camera_tz * tan(fov / 2) is the edge of the view at that depth, so the
  Gaussians start tiling the whole frame. Rows fill from the top; a partial
  last row is centred. With per_cell = k > 1 (`model.gaussians_per_query`)
  Gaussian c * k + s is point s of a ceil(sqrt(k))-column sub-grid centred
  in cell c (rows fill from the top), so one query's k Gaussians tile its
  cell.

  Args:
    num_gaussians: N (a multiple of per_cell).
    mean_bound: scalar or (x, y, z) bound of mean = bound * tanh.
    half_extent: world half-width covered by the grid.
    per_cell: k, Gaussians per grid cell.

  Returns:
    float32 [N, 3] with atanh(grid / bound) in x, y and 0 in z.
  """
  bound = np.broadcast_to(np.asarray(mean_bound, np.float64), (3,))
  cells = num_gaussians // per_cell
  cols = int(np.ceil(np.sqrt(cells)))
  rows = int(np.ceil(cells / cols))
  cell = 2.0 * half_extent / cols
  xy = []
  for r in range(rows):
    count = min(cols, cells - r * cols)
    x0 = -half_extent + 0.5 * cell + 0.5 * (cols - count) * cell
    y = -half_extent + (r + 0.5) * (2.0 * half_extent / rows)
    xy += [(x0 + c * cell, y) for c in range(count)]
  xy = np.asarray(xy, np.float64)
  if per_cell > 1:
    sub_cols = int(np.ceil(np.sqrt(per_cell)))
    sub_rows = int(np.ceil(per_cell / sub_cols))
    r, c = np.divmod(np.arange(per_cell), sub_cols)
    sub = np.stack([((c + 0.5) / sub_cols - 0.5) * cell,
                    ((r + 0.5) / sub_rows - 0.5) * (2.0 * half_extent / rows)],
                   1)
    xy = (xy[:, None] + sub[None]).reshape(-1, 2)
  offset = np.zeros((num_gaussians, 3), np.float64)
  offset[:, :2] = np.arctanh(np.clip(xy / bound[:2], -0.95, 0.95))
  return offset.astype(np.float32)


COLOR_DELTA_FORMS = ('authors', 'paper', 'absolute')


def integrate(first: dict[str, jax.Array], delta_raw: jax.Array, *,
              delta_mean_bound: float, delta_mean: bool = True,
              delta_color: bool = True,
              color_delta_form: str = 'authors'
              ) -> tuple[dict[str, jax.Array], jax.Array]:
  """Integrates per-frame deltas into per-frame Gaussians.

  Args:
    first: output of `frame0`, arrays with leading [B, N].
    delta_raw: float [B, T-1, N, 6] delta head output for frames 1..T-1.
    delta_mean_bound: delta-mean = delta_mean_bound * tanh(raw).
    delta_mean: integrate mean deltas (else means are static).
    delta_color: apply colour deltas (else colours are static).
    color_delta_form: how colour deltas apply (the colour logits l_t, colour
      = sigmoid(l_t)): 'authors' (their code): l_t = l_0 + delta_t, each
      delta relative to frame 0; 'paper' (the paper's G_t = dG_t + G_{t-1}):
      l_t = l_{t-1} + delta_t, cumulative like the means; 'absolute' (the
      authors' released configuration): l_t = delta_t.

  Returns:
    (G, delta_means): G = {'means' [B,T,N,3], 'scales' [B,N,3],
    'quats' [B,N,4], 'opacities' [B,N], 'colors' [B,T,N,3]} (the
    docs/conventions.md layout) and delta_means [B, T-1, N, 3], the applied mean deltas
    (zeros when delta_mean is off), so means[:, t] - means[:, t-1] =
    delta_means[:, t-1].
  """
  if delta_raw.ndim != 4 or delta_raw.shape[-1] != NUM_DELTA_CHANNELS:
    raise ValueError(
        f'delta_raw: expected [B, T-1, N, {NUM_DELTA_CHANNELS}], got '
        f'{delta_raw.shape}')
  mean0 = first['means'][:, None]                      # [B, 1, N, 3]
  logit0 = first['color_logits'][:, None]
  if delta_mean:
    delta_means = delta_mean_bound * jnp.tanh(delta_raw[..., DELTA_MEAN])
  else:
    delta_means = jnp.zeros_like(delta_raw[..., DELTA_MEAN])
  means = jnp.concatenate(
      [mean0, mean0 + jnp.cumsum(delta_means, axis=1)], 1)
  if color_delta_form not in COLOR_DELTA_FORMS:
    raise ValueError(f'color_delta_form must be one of {COLOR_DELTA_FORMS}, '
                     f'got {color_delta_form!r}')
  if delta_color:
    delta_logits = delta_raw[..., DELTA_COLOR]
    if color_delta_form == 'paper':
      delta_logits = jnp.cumsum(delta_logits, axis=1)
    base = 0.0 if color_delta_form == 'absolute' else logit0
    logits = jnp.concatenate([logit0, base + delta_logits], 1)
  else:
    logits = jnp.broadcast_to(
        logit0, (logit0.shape[0], delta_raw.shape[1] + 1) + logit0.shape[2:])
  gaussians = {
      'means': means,
      'scales': first['scales'],
      'quats': first['quats'],
      'opacities': first['opacities'],
      'colors': jax.nn.sigmoid(logits),
  }
  return gaussians, delta_means


def check_layout(gaussians: Any, batch: int, frames: int, num: int) -> None:
  """Raises ValueError if `gaussians` is not the docs/conventions.md layout."""
  expected = {'means': (batch, frames, num, 3), 'scales': (batch, num, 3),
              'quats': (batch, num, 4), 'opacities': (batch, num),
              'colors': (batch, frames, num, 3)}
  got = {k: tuple(v.shape) for k, v in gaussians.items()}
  if got != expected:
    raise ValueError(f'gaussians: expected shapes {expected}, got {got}')
