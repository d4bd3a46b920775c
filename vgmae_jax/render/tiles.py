"""Tiled, culled rasteriser with a recomputing custom VJP.

Same math as `dense.py` (conventions in `splat.py` / `docs/renderer.md`),
organised for speed and memory:

* The image is cut into fixed `tile_size` x `tile_size` tiles (the last
  row / column padded; padded pixels are discarded).
* Culling. A Gaussian can only contribute where alpha >= 1/255, i.e. where
  sigma = 0.5 d^T Sigma2D^-1 d <= log(255 o) (the opacity-aware extent,
  3.3 standard deviations at o = 1, 3 at o = 0.35). A (tile, Gaussian) pair
  is kept iff the minimum of sigma over the rectangle spanned by the tile's
  pixel centres is below that bound (plus a small float margin). The minimum
  of this convex quadratic over a box is computed exactly (zero inside,
  otherwise the best of the four clamped edge minimisers), so culling never
  drops a contributing pair: results are exact, not approximate.
* Each tile gets a fixed-capacity list of its Gaussians in depth order
  (sentinel index N = a transparent dummy). Tiles with more Gaussians than
  `capacity` are finished in further passes over the next `capacity`
  entries, so overflow stays exact.
* Lists are walked in chunks of `chunk_size` Gaussians in a
  `lax.while_loop` that stops at the longest list (or when every pixel has
  hit the T < 1e-4 stop).
* `jax.custom_vjp`: the forward saves only the accumulated image and the
  final transmittance. The backward walks the lists front to back again,
  recomputing alpha and T chunk by chunk, and uses
  dL/dalpha_i = T_i g.c_i - (g.(acc - prefix_i) + g_T T_final) / (1 - alpha_i)
  (prefix_i = sum_{j <= i} w_j c_j), so memory never scales with
  Gaussians x pixels.
"""

import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from vgmae_jax.render import camera as camera_lib
from vgmae_jax.render import dense

Array = Any
CULL_MARGIN = 1e-2  # Absolute slack on sigma in the culling test.


class TileConfig(NamedTuple):
  """Static rasteriser configuration."""
  height: int
  width: int
  tile_size: int
  chunk_size: int
  capacity: int  # Multiple of chunk_size.

  @property
  def tiles_y(self) -> int:
    return -(-self.height // self.tile_size)

  @property
  def tiles_x(self) -> int:
    return -(-self.width // self.tile_size)

  @property
  def num_tiles(self) -> int:
    return self.tiles_y * self.tiles_x


def make_config(height, width, num_gaussians, tile_size=16, chunk_size=8,
                capacity=None) -> TileConfig:
  chunk_size = max(1, min(chunk_size, num_gaussians))
  cap = num_gaussians if capacity is None else min(capacity, num_gaussians)
  cap = max(chunk_size, -(-cap // chunk_size) * chunk_size)
  return TileConfig(height, width, tile_size, chunk_size, cap)


def _tile_pixels(cfg: TileConfig, dtype) -> Array:
  """[T, P, 2] pixel centres (x, y) of every tile (padded pixels included)."""
  ts = cfg.tile_size
  tile = jnp.arange(cfg.num_tiles)
  pix = jnp.arange(ts * ts)
  x = (tile % cfg.tiles_x)[:, None] * ts + (pix % ts)[None, :]
  y = (tile // cfg.tiles_x)[:, None] * ts + (pix // ts)[None, :]
  return jnp.stack([x, y], axis=-1).astype(dtype) + 0.5


def tile_overlap(mean2d, conic, opacity, cfg: TileConfig) -> Array:
  """[T, N] bool: can Gaussian n reach alpha >= 1/255 inside tile t?"""
  mean2d, conic, opacity = jax.lax.stop_gradient((mean2d, conic, opacity))
  ts = cfg.tile_size
  dtype = mean2d.dtype
  tile = jnp.arange(cfg.num_tiles)
  x_start = (tile % cfg.tiles_x) * ts
  y_start = (tile // cfg.tiles_x) * ts
  x_lo, y_lo = x_start + 0.5, y_start + 0.5  # First and last pixel centres.
  x_hi = jnp.minimum(x_start + ts, cfg.width) - 0.5
  y_hi = jnp.minimum(y_start + ts, cfg.height) - 0.5
  dx_lo = x_lo.astype(dtype)[:, None] - mean2d[None, :, 0]
  dx_hi = x_hi.astype(dtype)[:, None] - mean2d[None, :, 0]
  dy_lo = y_lo.astype(dtype)[:, None] - mean2d[None, :, 1]
  dy_hi = y_hi.astype(dtype)[:, None] - mean2d[None, :, 1]
  a, b, c = conic[None, :, 0], conic[None, :, 1], conic[None, :, 2]

  def sigma(dx, dy):
    return 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy

  candidates = []
  for ex in (dx_lo, dx_hi):
    candidates.append(sigma(ex, jnp.clip(-b * ex / c, dy_lo, dy_hi)))
  for ey in (dy_lo, dy_hi):
    candidates.append(sigma(jnp.clip(-b * ey / a, dx_lo, dx_hi), ey))
  sigma_min = functools.reduce(jnp.minimum, candidates)
  inside = (dx_lo <= 0) & (dx_hi >= 0) & (dy_lo <= 0) & (dy_hi >= 0)
  sigma_min = jnp.where(inside, 0.0, sigma_min)
  positive = opacity > 0
  bound = jnp.log(jnp.where(positive, 255.0 * opacity, 1.0))
  bound = bound + CULL_MARGIN + 1e-4 * jnp.abs(bound)
  return positive[None, :] & (bound[None, :] >= 0) & (sigma_min <= bound)


class _Setup(NamedTuple):
  order: Array     # [N] depth order.
  overlap: Array   # [T, N] bool, columns in depth order.
  position: Array  # [T, N] int, slot of the pair in the tile's full list.
  max_count: Array  # Scalar int, the longest tile list.


def _setup(mean2d, conic, opacity, depth, cfg: TileConfig) -> _Setup:
  order = jnp.argsort(jax.lax.stop_gradient(depth), stable=True)
  overlap = tile_overlap(mean2d, conic, opacity, cfg)[:, order]
  position = jnp.cumsum(overlap, axis=1, dtype=jnp.int32) - 1
  max_count = jnp.max(jnp.sum(overlap, axis=1, dtype=jnp.int32))
  return _Setup(order, overlap, position, max_count)


def _pass_lists(setup: _Setup, pass_index, cfg: TileConfig) -> Array:
  """[T, capacity] Gaussian indices of pass `pass_index` (sentinel N)."""
  n = setup.order.shape[0]
  cap = cfg.capacity
  slot = setup.position - pass_index * cap
  selected = setup.overlap & (slot >= 0) & (slot < cap)
  slot = jnp.where(selected, slot, cap)
  tile = jnp.broadcast_to(jnp.arange(cfg.num_tiles)[:, None], slot.shape)
  values = jnp.broadcast_to(setup.order[None, :], slot.shape)
  lists = jnp.full((cfg.num_tiles, cap + 1), n, jnp.int32)
  lists = lists.at[tile, slot].set(values.astype(jnp.int32))
  return lists[:, :cap]


def _pad(x):
  """Appends a zero row (the sentinel Gaussian) to [N, ...]."""
  return jnp.concatenate([x, jnp.zeros_like(x[:1])], axis=0)


def _chunk(pixels, params, idx, trans, done):
  """Alpha, T and weights of one chunk of every tile's list.

  Args:
    pixels: [T, P, 2].
    params: padded (mean2d, conic, opacity, colors), each [N + 1, ...].
    idx: [T, K] Gaussian indices.
    trans: [T, P] transmittance before the chunk.
    done: [T, P] bool, pixel already stopped.

  Returns:
    dict of per-pair [T, P, K] arrays and the gathered parameters.
  """
  mean2d, conic, opacity, colors = (p[idx] for p in params)
  dx = pixels[:, :, None, 0] - mean2d[:, None, :, 0]
  dy = pixels[:, :, None, 1] - mean2d[:, None, :, 1]
  a = conic[:, None, :, 0]
  b = conic[:, None, :, 1]
  c = conic[:, None, :, 2]
  gauss = jnp.exp(-(0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy))
  raw = opacity[:, None, :] * gauss
  alpha = jnp.minimum(dense.ALPHA_MAX, raw)
  alpha = jnp.where(alpha >= dense.ALPHA_MIN, alpha, 0.0)
  one_minus = 1.0 - alpha
  t_before = []
  t = trans
  for k in range(idx.shape[1]):  # Sequential, as the reference.
    t_before.append(t)
    t = t * one_minus[:, :, k]
  t_before = jnp.stack(t_before, axis=-1)
  active = (t_before * one_minus >= dense.T_MIN) & ~done[:, :, None]
  weights = jnp.where(active, alpha * t_before, 0.0)
  new_trans = trans * jnp.prod(jnp.where(active, one_minus, 1.0), axis=-1)
  new_done = done | (t < dense.T_MIN)
  return dict(dx=dx, dy=dy, gauss=gauss, raw=raw, alpha=alpha,
              one_minus=one_minus, t_before=t_before, active=active,
              weights=weights, trans=new_trans, done=new_done,
              conic=conic, colors=colors)


def _loop(cfg: TileConfig, setup: _Setup, step_fn, carry):
  """Runs `step_fn(carry, idx) -> carry` over all passes and chunks."""
  cap, k = cfg.capacity, cfg.chunk_size
  num_passes = (setup.max_count + cap - 1) // cap

  def pass_body(state):
    pass_index, carry = state
    lists = _pass_lists(setup, pass_index, cfg)
    remaining = setup.max_count - pass_index * cap
    num_chunks = (jnp.minimum(remaining, cap) + k - 1) // k

    def chunk_body(inner):
      chunk, carry = inner
      idx = jax.lax.dynamic_slice_in_dim(lists, chunk * k, k, axis=1)
      return chunk + 1, step_fn(carry, idx)

    def chunk_cond(inner):
      chunk, carry = inner
      return (chunk < num_chunks) & ~jnp.all(carry['done'])

    _, carry = jax.lax.while_loop(chunk_cond, chunk_body,
                                  (jnp.int32(0), carry))
    return pass_index + 1, carry

  def pass_cond(state):
    pass_index, carry = state
    return (pass_index < num_passes) & ~jnp.all(carry['done'])

  _, carry = jax.lax.while_loop(pass_cond, pass_body, (jnp.int32(0), carry))
  return carry


def _to_tiles(image, cfg: TileConfig):
  """[H, W, ...] -> [T, P, ...] (zero padded)."""
  ts = cfg.tile_size
  pad_h = cfg.tiles_y * ts - cfg.height
  pad_w = cfg.tiles_x * ts - cfg.width
  rest = image.shape[2:]
  image = jnp.pad(image, [(0, pad_h), (0, pad_w)] + [(0, 0)] * len(rest))
  image = image.reshape((cfg.tiles_y, ts, cfg.tiles_x, ts) + rest)
  image = jnp.moveaxis(image, 2, 1)
  return image.reshape((cfg.num_tiles, ts * ts) + rest)


def _from_tiles(tiles, cfg: TileConfig):
  """[T, P, ...] -> [H, W, ...]."""
  ts = cfg.tile_size
  rest = tiles.shape[2:]
  image = tiles.reshape((cfg.tiles_y, cfg.tiles_x, ts, ts) + rest)
  image = jnp.moveaxis(image, 2, 1)
  image = image.reshape((cfg.tiles_y * ts, cfg.tiles_x * ts) + rest)
  return image[:cfg.height, :cfg.width]


def _forward(cfg, mean2d, conic, opacity, colors, depth):
  setup = _setup(mean2d, conic, opacity, depth, cfg)
  params = tuple(_pad(p) for p in (mean2d, conic, opacity, colors))
  pixels = _tile_pixels(cfg, mean2d.dtype)
  shape = (cfg.num_tiles, cfg.tile_size**2)

  def step(carry, idx):
    out = _chunk(pixels, params, idx, carry['trans'], carry['done'])
    acc = carry['acc'] + jnp.einsum('tpk,tkc->tpc', out['weights'],
                                    out['colors'])
    return dict(acc=acc, trans=out['trans'], done=out['done'])

  carry = dict(acc=jnp.zeros(shape + (colors.shape[1],), colors.dtype),
               trans=jnp.ones(shape, mean2d.dtype),
               done=jnp.zeros(shape, bool))
  carry = _loop(cfg, setup, step, carry)
  return _from_tiles(carry['acc'], cfg), _from_tiles(carry['trans'], cfg)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def rasterize(cfg: TileConfig, mean2d, conic, opacity, colors, depth):
  """Composites projected Gaussians.

  Args:
    cfg: static `TileConfig`.
    mean2d: [N, 2] pixel centres of the Gaussians.
    conic: [N, 3] (A, B, C) inverse 2-D covariances.
    opacity: [N] opacities (zero for dropped Gaussians).
    colors: [N, C] features.
    depth: [N] sort keys (not differentiated).

  Returns:
    acc: [H, W, C] sum_i w_i c_i (no background).
    t_final: [H, W] final transmittance.
  """
  return _forward(cfg, mean2d, conic, opacity, colors, depth)


def _rasterize_fwd(cfg, mean2d, conic, opacity, colors, depth):
  acc, t_final = _forward(cfg, mean2d, conic, opacity, colors, depth)
  return (acc, t_final), (mean2d, conic, opacity, colors, depth, acc,
                          t_final)


def _rasterize_bwd(cfg, residuals, cotangents):
  mean2d, conic, opacity, colors, depth, acc, t_final = residuals
  g_acc, g_trans = cotangents
  setup = _setup(mean2d, conic, opacity, depth, cfg)
  params = tuple(_pad(p) for p in (mean2d, conic, opacity, colors))
  pixels = _tile_pixels(cfg, mean2d.dtype)
  g_acc = _to_tiles(g_acc, cfg)
  # Total "behind" term g.acc + g_T T_final; what lies behind pair i is this
  # minus g.prefix_i.
  g_total = (jnp.sum(g_acc * _to_tiles(acc, cfg), axis=-1) +
             _to_tiles(g_trans * t_final, cfg))
  n = mean2d.shape[0]
  shape = (cfg.num_tiles, cfg.tile_size**2)

  def step(carry, idx):
    out = _chunk(pixels, params, idx, carry['trans'], carry['done'])
    weights = out['weights']
    g_dot_c = jnp.einsum('tpc,tkc->tpk', g_acc, out['colors'])
    g_prefix = carry['g_prefix'][:, :, None] + jnp.cumsum(
        weights * g_dot_c, axis=-1)
    g_alpha = out['t_before'] * g_dot_c - (g_total[:, :, None] -
                                           g_prefix) / out['one_minus']
    live = out['active'] & (out['raw'] < dense.ALPHA_MAX) & (
        out['alpha'] > 0)
    g_raw = jnp.where(live, g_alpha, 0.0)
    g_opacity = jnp.sum(g_raw * out['gauss'], axis=1)
    g_sigma = -g_raw * out['raw']
    dx, dy = out['dx'], out['dy']
    g_conic = jnp.stack([
        jnp.sum(g_sigma * 0.5 * dx * dx, axis=1),
        jnp.sum(g_sigma * dx * dy, axis=1),
        jnp.sum(g_sigma * 0.5 * dy * dy, axis=1)
    ], axis=-1)
    a = out['conic'][:, None, :, 0]
    b = out['conic'][:, None, :, 1]
    c = out['conic'][:, None, :, 2]
    g_mean2d = -jnp.stack([
        jnp.sum(g_sigma * (a * dx + b * dy), axis=1),
        jnp.sum(g_sigma * (b * dx + c * dy), axis=1)
    ], axis=-1)
    g_colors = jnp.einsum('tpk,tpc->tkc', weights, g_acc)
    grads = carry['grads']
    grads = (grads[0].at[idx].add(g_mean2d), grads[1].at[idx].add(g_conic),
             grads[2].at[idx].add(g_opacity), grads[3].at[idx].add(g_colors))
    return dict(trans=out['trans'], done=out['done'],
                g_prefix=g_prefix[:, :, -1], grads=grads)

  carry = dict(trans=jnp.ones(shape, mean2d.dtype),
               done=jnp.zeros(shape, bool),
               g_prefix=jnp.zeros(shape, mean2d.dtype),
               grads=tuple(jnp.zeros_like(p) for p in params))
  carry = _loop(cfg, setup, step, carry)
  grads = tuple(g[:n] for g in carry['grads'])
  return grads + (jnp.zeros_like(depth),)


rasterize.defvjp(_rasterize_fwd, _rasterize_bwd)


def render_tiled(means, scales, quats, opacities, features, camera,
                 background, *, tile_size=16, chunk_size=8, capacity=None):
  """Tiled render (no validation; see `splat.render` for the contract)."""
  proj = camera_lib.project_gaussians(means, scales, quats, opacities, camera)
  cfg = make_config(camera.height, camera.width, means.shape[0], tile_size,
                    chunk_size, capacity)
  num_channels = features.shape[1]
  colors = jnp.concatenate([features, proj['camera_z'][:, None]], axis=1)
  acc, t_final = rasterize(cfg, proj['mean2d'], proj['conic'],
                           proj['opacity'], colors, proj['depth'])
  image = acc[..., :num_channels] + t_final[..., None] * background
  return {'image': image, 'alpha': 1.0 - t_final,
          'depth': acc[..., num_channels]}


def tile_statistics(means, scales, quats, opacities, camera, tile_size=16,
                    chunk_size=8) -> dict[str, Array]:
  """Culling statistics for one frame (for benchmarks / diagnostics).

  Returns:
    dict with 'counts' [T] Gaussians per tile, 'listed_fraction' (pairs in
    the tile lists / N H W), 'evaluated_fraction' (pairs actually evaluated,
    incl. chunk and tile padding, / N H W).
  """
  proj = camera_lib.project_gaussians(means, scales, quats, opacities, camera)
  n = means.shape[0]
  cfg = make_config(camera.height, camera.width, n, tile_size, chunk_size)
  overlap = tile_overlap(proj['mean2d'], proj['conic'], proj['opacity'], cfg)
  counts = jnp.sum(overlap, axis=1)
  ts = cfg.tile_size
  tile = jnp.arange(cfg.num_tiles)
  tile_w = jnp.minimum(ts, camera.width - (tile % cfg.tiles_x) * ts)
  tile_h = jnp.minimum(ts, camera.height - (tile // cfg.tiles_x) * ts)
  dense_pairs = n * camera.height * camera.width
  k = cfg.chunk_size
  evaluated = cfg.num_tiles * ts * ts * k * (
      (jnp.max(counts) + k - 1) // k)
  return {
      'counts': counts,
      'listed_fraction': jnp.sum(counts * tile_w * tile_h) / dense_pairs,
      'evaluated_fraction': evaluated / dense_pairs,
  }
