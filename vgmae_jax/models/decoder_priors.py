"""Grid-cell geometry and the decoder priors of `vgmae_jax.models.vgmae`.

Everything here is a function of the model config (`config.model`) and, for
the colour prior, of the visible patches: per-axis mean bounds and the grid
initialisation of the Gaussian means, the image position of each Gaussian's
initial grid cell, and the three small-budget priors built on it
(docs/training.md, "Decoder priors"): `locality_bias` (`decoder_locality`),
`query_patch_cells` (`query_from_patches`) and `visible_color_prior`
(`color_init='visible'` / `'visible_all'`). Token order everywhere:
frame-major, then row-major patches; query order: frame-major, then query
index. A query decodes `model.gaussians_per_query` = k Gaussians (Gaussian
j * k + s is output s of query j; k = 1, the paper: one each), so the query
geometry here is that of the q = n / k query cells (`num_queries`), the
mean initialisation that of the n Gaussians (k per cell).
"""
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from vgmae_jax.models import gaussians as gaussians_lib
from vgmae_jax.models import pixel_mae
from vgmae_jax.models import vit

# 'visible': frame-0 colours start at the nearby visible patch colours;
# 'visible_all': every frame's colour does (frame t's prior minus frame 0's
# is added to its colour-delta logits; needs delta_color).
COLOR_INITS = ('none', 'visible', 'visible_all')


def mean_bounds(model_config: Any) -> tuple[float, float, float]:
  """Per-axis bounds (x, y, z) of mean = bound * tanh."""
  b = float(model_config.mean_bound)
  return (b, b, float(model_config.mean_bound_z))


def num_queries(model_config: Any) -> int:
  """q = num_gaussians / gaussians_per_query, the query tokens per frame.

  Raises:
    ValueError: gaussians_per_query is not a divisor >= 1 of num_gaussians.
  """
  n, k = int(model_config.num_gaussians), model_config.gaussians_per_query
  if isinstance(k, bool) or not isinstance(k, int) or k < 1 or n % k:
    raise ValueError(f'model.gaussians_per_query: expected a divisor >= 1 of '
                     f'model.num_gaussians={n}, got {k!r}')
  return n // k


def initial_mean_offset(model_config: Any, *, per_query: bool = False
                        ) -> Optional[np.ndarray]:
  """[N, 3] pre-tanh mean offsets for `mean_init` ('none' | 'grid'), k per
  query cell; with per_query, [q, 3]: the query cells' centres."""
  if model_config.priors.mean_init == 'none':
    return None
  if model_config.priors.mean_init != 'grid':
    raise ValueError(f"mean_init: expected 'none' or 'grid', got "
                     f'{model_config.priors.mean_init!r}')
  half = model_config.camera_tz * np.tan(
      np.deg2rad(model_config.camera_fov_deg) / 2)
  k = model_config.num_gaussians // num_queries(model_config)
  if per_query:
    return gaussians_lib.grid_mean_offset(
        num_queries(model_config), mean_bound=mean_bounds(model_config),
        half_extent=float(half))
  return gaussians_lib.grid_mean_offset(
      model_config.num_gaussians, mean_bound=mean_bounds(model_config),
      half_extent=float(half), per_cell=k)


def decoder_position_embeddings(model_config: Any, dim: int) -> tuple[
    np.ndarray, np.ndarray]:
  """Fixed decoder position embeddings for `decoder_pos_embed`.

  The first 3/4 of the channels encode the image position in patch units
  (half rows, half columns, sin-cos), the last 1/4 the frame index. Patch
  tokens use their patch centre; query tokens use the image position of their
  Gaussian's initial grid cell (`mean_init='grid'`; without a grid only the
  frame part is set). Queries and the patches they start on thus share an
  embedding, which lets the decoder's attention find a Gaussian's patch.

  Returns:
    (tokens float32 [T*L, dim], queries float32 [T*q, dim]).
  """
  t, q = model_config.num_frames, num_queries(model_config)
  d_time = (dim // 4) // 2 * 2
  d_axis = ((dim - d_time) // 2) // 2 * 2
  d_time = dim - 2 * d_axis

  def embed(rows, cols, frames):
    return np.concatenate([vit.sincos_at(rows, d_axis),
                           vit.sincos_at(cols, d_axis),
                           vit.sincos_at(frames, d_time)], 1)

  token_pos = embed(*_patch_centres(model_config).T)
  if model_config.priors.mean_init == 'none':
    q_rows = q_cols = np.zeros(t * q)
    query_pos = embed(q_rows, q_cols, np.repeat(np.arange(t), q))
    query_pos[:, :2 * d_axis] = 0.
  else:
    query_pos = embed(*_query_centres(model_config).T)
  return token_pos.astype(np.float32), query_pos.astype(np.float32)


def _patch_centres(model_config: Any) -> np.ndarray:
  """float64 [T*L, 3]: (row, col, frame) of every patch token (patch units,
  centres at +0.5; token order)."""
  t = model_config.num_frames
  side = model_config.image_size // model_config.patch_size
  rows, cols = np.meshgrid(np.arange(side) + 0.5, np.arange(side) + 0.5,
                           indexing='ij')
  return np.stack([np.tile(rows.reshape(-1), t), np.tile(cols.reshape(-1), t),
                   np.repeat(np.arange(t), side * side)], 1).astype(np.float64)


def _query_centres(model_config: Any) -> np.ndarray:
  """float64 [T*q, 3]: (row, col, frame) of every query's initial grid cell
  (query order; see `query_patch_positions`)."""
  t, q = model_config.num_frames, num_queries(model_config)
  rows, cols = query_patch_positions(model_config)
  return np.stack([np.tile(rows, t), np.tile(cols, t),
                   np.repeat(np.arange(t), q)], 1).astype(np.float64)


def query_patch_positions(model_config: Any) -> tuple[np.ndarray, np.ndarray]:
  """Image position (rows, cols) [q] of each query's initial grid cell (of
  its Gaussian's, for gaussians_per_query = 1).

  In patch units (pixel / patch_size, pixel centres at +0.5 like the patch
  centres of `decoder_position_embeddings`), from the default camera in numpy
  (this runs at trace time): fx = fy = S / (2 tan(fov / 2)), principal point
  S / 2, R = I, t = (0, 0, t_z). Needs `mean_init='grid'`.
  """
  offset = initial_mean_offset(model_config, per_query=True)
  if offset is None:
    raise ValueError("query positions need model.mean_init='grid', got "
                     f'{model_config.priors.mean_init!r}')
  s, p = model_config.image_size, model_config.patch_size
  focal = s / (2 * np.tan(np.deg2rad(model_config.camera_fov_deg) / 2))
  xyz = np.asarray(mean_bounds(model_config)) * np.tanh(offset)   # [q, 3]
  z = xyz[:, 2] + model_config.camera_tz
  u = focal * xyz[:, 0] / z + s / 2
  v = focal * xyz[:, 1] / z + s / 2
  return v / p, u / p


def all_if_none(keep_idx: Optional[jax.Array], b: int, k: int,
                 num_tokens: Optional[int] = None) -> jax.Array:
  """keep_idx, or all tokens in order [B, K] when None (K must be T*L)."""
  if keep_idx is not None:
    return keep_idx
  if num_tokens is not None and k != num_tokens:
    raise ValueError(f'keep_idx: needed for {k} of {num_tokens} tokens')
  return jnp.broadcast_to(jnp.arange(k), (b, k))


def patch_mean_colors(video: jax.Array, patch_size: int) -> jax.Array:
  """[B, T, S, S, 3] -> mean RGB of each p x p patch [B, T*L, 3] (token
  order: frame-major, then row-major patches)."""
  patches = pixel_mae.patchify(video, patch_size)          # [B, T*L, p*p*3]
  return jnp.mean(patches.reshape(patches.shape[:2] + (-1, 3)), axis=2)


def visible_color_prior(model_config: Any, patch_colors: jax.Array,
                        keep_idx: jax.Array, *,
                        all_frames: bool = False) -> jax.Array:
  """Colour-logit offsets [B, n, 3] (or [B, T, n, 3]) for `color_init`.

  Gaussian i starts at the colour of the visible patches around its query's
  initial grid cell (weights exp(-d^2 / (2 sigma^2)) over (row, col, frame) distance
  to frame 0, in patch units, sigma = `color_init_sigma`), the way 3-D
  Gaussian splatting starts its Gaussians at the colours of the points they
  come from; the head predicts the correction. Only visible pixels are used.
  With `all_frames` the same is done around each frame t (distance to frame
  t), giving every frame's colour its own data-initialised starting point
  (`color_init='visible_all'`, used with colour deltas).

  Args:
    model_config: the model config.
    patch_colors: float [B, K, 3] mean RGB of the visible patches.
    keep_idx: int [B, K] their indices among the T*L patch tokens.
    all_frames: return [B, T, n, 3], one prior per frame.
  """
  if model_config.priors.color_init not in COLOR_INITS[1:]:
    raise ValueError(f'color_init: expected one of {COLOR_INITS}, got '
                     f'{model_config.priors.color_init!r}')
  q = num_queries(model_config)
  d2 = query_patch_sq_dist(model_config)                    # [T*q, T*L]
  if not all_frames:
    d2 = d2[:q]                                             # frame 0
  sigma = float(model_config.priors.color_init_sigma)
  # Subtract the row minimum so a far cell cannot underflow to all zeros.
  logw = -(d2 - d2.min(1, keepdims=True)) / (2. * sigma**2)
  weights = jnp.exp(jnp.asarray(logw, jnp.float32))[:, keep_idx]  # [q,B,K]
  weights = jnp.moveaxis(weights, 1, 0)                           # [B,q,K]
  colors = jnp.einsum('bnk,bkc->bnc', weights, patch_colors) / jnp.maximum(
      jnp.sum(weights, -1, keepdims=True), 1e-30)
  colors = jnp.clip(colors, 0.02, 0.98)
  logits = jnp.log(colors) - jnp.log1p(-colors)
  if all_frames:
    logits = logits.reshape(logits.shape[0], model_config.num_frames, q, 3)
  k = model_config.num_gaussians // q
  return jnp.repeat(logits, k, axis=-2) if k > 1 else logits


def query_patch_cells(model_config: Any) -> np.ndarray:
  """int [T*q]: index among the T*L patch tokens of the patch under each
  query's initial grid cell, in the query's frame (frame-major like both)."""
  side = model_config.image_size // model_config.patch_size
  rows, cols = query_patch_positions(model_config)
  cell = (np.clip(np.floor(rows), 0, side - 1) * side
          + np.clip(np.floor(cols), 0, side - 1)).astype(np.int64)
  frames = np.arange(model_config.num_frames)
  return (frames[:, None] * side * side + cell[None]).reshape(-1)


def query_patch_sq_dist(model_config: Any) -> np.ndarray:
  """float64 [T*q, T*L]: squared (row, col, frame) distance from each
  query's initial grid cell and frame to each patch centre and frame (patch
  units; one frame counts as one patch)."""
  q, k = _query_centres(model_config), _patch_centres(model_config)
  return np.sum((q[:, None] - k[None])**2, -1)


def locality_bias(model_config: Any, num_heads: int) -> np.ndarray:
  """Decoder attention-logit bias of query tokens on patch tokens.

  `decoder_locality` = sigma > 0 (patch units) gives head h < heads - 1 the
  bias -d^2 / (2 (sigma 2^h)^2), where d^2 is the squared distance in
  (row, col, frame) between a query's initial grid cell and frame and a patch
  centre and frame (one frame counts as one patch); the last head stays
  global (bias 0). A Gaussian's query thus reads the patches around it from
  the first step, instead of the uniform average that random attention
  weights give (which makes every query output the clip's mean colour).

  Returns:
    float32 [heads, T * q, T * L] (rows frame-major like the queries,
    columns like the patch tokens).
  """
  sigma = float(model_config.priors.decoder_locality)
  if sigma <= 0:
    raise ValueError(f'decoder_locality: expected > 0, got {sigma}')
  d2 = query_patch_sq_dist(model_config)
  widths = sigma * 2.0**np.arange(num_heads - 1)
  bias = [-d2 / (2 * w**2) for w in widths] + [np.zeros_like(d2)]
  return np.stack(bias).astype(np.float32)
