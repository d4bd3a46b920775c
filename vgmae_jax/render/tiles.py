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

"""Tiles, culling and per-tile Gaussian lists for the rasteriser.

* The image is cut into fixed `tile_size` x `tile_size` tiles (the last
  row / column padded; padded pixels are masked out and discarded).
* Culling. A Gaussian can only contribute where alpha >= 1/255, i.e. where
  sigma = 0.5 d^T Sigma2D^-1 d <= log(255 o): the opacity-aware footprint,
  3.33 standard deviations at o = 1, 3 at o = 0.35, none below o = 1/255.
  A (tile, Gaussian) pair is kept iff the minimum of sigma over the
  rectangle spanned by the tile's pixel centres is below that bound (plus a
  small float margin). The minimum of this convex quadratic over a box is
  computed exactly (zero if the centre is inside, otherwise the best of the
  four clamped edge minimisers), so culling never drops a contributing pair:
  results are exact, not approximate.
* Each tile gets a fixed-capacity list of its Gaussians in depth order
  (sentinel index N = a transparent dummy). Tiles with more Gaussians than
  `capacity` are finished in further passes over the next `capacity`
  entries, so overflow stays exact.
* Load balance: tiles are sorted by list length and processed in groups of
  about `group_size`; each group only loops to its own longest list.
"""

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from vgmae_jax.render import camera as camera_lib

Array = Any
CULL_MARGIN = 1e-2  # Absolute slack on sigma in the culling test.


class TileConfig(NamedTuple):
  """Static rasteriser configuration (hashable; a custom_vjp nondiff arg)."""
  height: int
  width: int
  tile_size: int
  chunk_size: int  # Gaussians per loop step.
  capacity: int  # Per-tile list capacity, a multiple of chunk_size.
  group_tiles: int  # Tiles per load-balancing group.
  sequential_batch: bool = True  # jax.vmap runs frames one by one.

  @property
  def tiles_y(self) -> int:
    return -(-self.height // self.tile_size)

  @property
  def tiles_x(self) -> int:
    return -(-self.width // self.tile_size)

  @property
  def num_tiles(self) -> int:
    return self.tiles_y * self.tiles_x

  @property
  def num_groups(self) -> int:
    return -(-self.num_tiles // self.group_tiles)

  @property
  def padded_tiles(self) -> int:
    """Real tiles plus empty dummy tiles filling the last group."""
    return self.num_groups * self.group_tiles

  @property
  def tile_pixels(self) -> int:
    return self.tile_size * self.tile_size


def make_config(height: int, width: int, num_gaussians: int,
                tile_size: int = 16, chunk_size: int = 8,
                capacity: int | None = None,
                group_size: int = 32,
                sequential_batch: bool = True) -> TileConfig:
  """Builds a `TileConfig`; `capacity=None` means N (never overflows)."""
  chunk_size = max(1, min(chunk_size, num_gaussians))
  cap = num_gaussians if capacity is None else min(capacity, num_gaussians)
  cap = max(chunk_size, -(-cap // chunk_size) * chunk_size)
  num_tiles = -(-height // tile_size) * -(-width // tile_size)
  num_groups = -(-num_tiles // max(1, min(group_size, num_tiles)))
  group_tiles = -(-num_tiles // num_groups)
  return TileConfig(height, width, tile_size, chunk_size, cap, group_tiles,
                    bool(sequential_batch))


def _tile_origin(cfg: TileConfig):
  """Top-left pixel (x, y) of every padded tile and the real-tile mask."""
  tile = jnp.arange(cfg.padded_tiles)
  real = tile < cfg.num_tiles
  x_start = (tile % cfg.tiles_x) * cfg.tile_size
  y_start = (tile // cfg.tiles_x) * cfg.tile_size
  return x_start, y_start, real


def tile_pixels(cfg: TileConfig, dtype) -> tuple[Array, Array]:
  """Pixel centres [T', P, 2] (x, y) of every padded tile and the mask
  [T', P] of pixels inside the image (T' = cfg.padded_tiles)."""
  x_start, y_start, real = _tile_origin(cfg)
  pix = jnp.arange(cfg.tile_pixels)
  x = x_start[:, None] + (pix % cfg.tile_size)[None, :]
  y = y_start[:, None] + (pix // cfg.tile_size)[None, :]
  inside = real[:, None] & (x < cfg.width) & (y < cfg.height)
  return jnp.stack([x, y], axis=-1).astype(dtype) + 0.5, inside


def tile_overlap(mean2d, conic, opacity, cfg: TileConfig) -> Array:
  """[T', N] bool: can Gaussian n reach alpha >= 1/255 inside tile t?"""
  mean2d, conic, opacity = jax.lax.stop_gradient((mean2d, conic, opacity))
  dtype = mean2d.dtype
  x_start, y_start, real = _tile_origin(cfg)
  x_lo, y_lo = x_start + 0.5, y_start + 0.5  # First and last pixel centres.
  x_hi = jnp.maximum(jnp.minimum(x_start + cfg.tile_size, cfg.width) - 0.5,
                     x_lo)
  y_hi = jnp.maximum(jnp.minimum(y_start + cfg.tile_size, cfg.height) - 0.5,
                     y_lo)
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
  keep = positive[None, :] & (bound[None, :] >= 0) & (sigma_min <= bound)
  return keep & real[:, None]


class Setup(NamedTuple):
  """Non-differentiable per-frame tile bookkeeping."""
  order: Array  # [N] depth order of the Gaussians.
  overlap: Array  # [T', N] bool, columns in depth order.
  position: Array  # [T', N] int, slot of the pair in the tile's full list.
  counts: Array  # [T'] list lengths.
  tile_order: Array  # [T'] tiles by decreasing list length.


def make_setup(mean2d, conic, opacity, depth, cfg: TileConfig) -> Setup:
  order = jnp.argsort(jax.lax.stop_gradient(depth), stable=True)
  overlap = tile_overlap(mean2d, conic, opacity, cfg)[:, order]
  position = jnp.cumsum(overlap, axis=1, dtype=jnp.int32) - 1
  counts = jnp.sum(overlap, axis=1, dtype=jnp.int32)
  tile_order = jnp.argsort(-counts, stable=True).astype(jnp.int32)
  return Setup(order, overlap, position, counts, tile_order)


def pass_lists(setup: Setup, pass_index, cfg: TileConfig) -> Array:
  """[T', capacity] Gaussian indices of pass `pass_index` (sentinel N)."""
  n = setup.order.shape[0]
  cap = cfg.capacity
  slot = setup.position - pass_index * cap
  selected = setup.overlap & (slot >= 0) & (slot < cap)
  slot = jnp.where(selected, slot, cap)
  tile = jnp.broadcast_to(jnp.arange(cfg.padded_tiles)[:, None], slot.shape)
  values = jnp.broadcast_to(setup.order[None, :], slot.shape)
  lists = jnp.full((cfg.padded_tiles, cap + 1), n, jnp.int32)
  lists = lists.at[tile, slot].set(values.astype(jnp.int32))
  return lists[:, :cap]


def to_tiles(image, cfg: TileConfig):
  """[H, W, ...] -> [T', P, ...] (zero padded, dummy tiles zero)."""
  ts = cfg.tile_size
  pad_h = cfg.tiles_y * ts - cfg.height
  pad_w = cfg.tiles_x * ts - cfg.width
  rest = image.shape[2:]
  image = jnp.pad(image, [(0, pad_h), (0, pad_w)] + [(0, 0)] * len(rest))
  image = image.reshape((cfg.tiles_y, ts, cfg.tiles_x, ts) + rest)
  image = jnp.moveaxis(image, 2, 1)
  image = image.reshape((cfg.num_tiles, ts * ts) + rest)
  extra = cfg.padded_tiles - cfg.num_tiles
  return jnp.pad(image, [(0, extra)] + [(0, 0)] * (image.ndim - 1))


def from_tiles(tiles, cfg: TileConfig):
  """[T', P, ...] -> [H, W, ...]."""
  ts = cfg.tile_size
  rest = tiles.shape[2:]
  tiles = tiles[:cfg.num_tiles]
  image = tiles.reshape((cfg.tiles_y, cfg.tiles_x, ts, ts) + rest)
  image = jnp.moveaxis(image, 2, 1)
  image = image.reshape((cfg.tiles_y * ts, cfg.tiles_x * ts) + rest)
  return image[:cfg.height, :cfg.width]


def tile_statistics(means, scales, quats, opacities, camera, tile_size=16,
                    chunk_size=8, group_size=32) -> dict[str, Array]:
  """Culling statistics for one frame (for benchmarks / diagnostics).

  Returns:
    dict with 'counts' [T'] Gaussians per tile, 'listed_fraction' (pairs in
    the tile lists / N H W) and 'evaluated_fraction' (pairs the rasteriser
    evaluates, incl. chunk, group and tile padding, / N H W; capacity N).
  """
  proj = camera_lib.project_gaussians(means, scales, quats, opacities, camera)
  n = means.shape[0]
  cfg = make_config(camera.height, camera.width, n, tile_size, chunk_size,
                    group_size=group_size)
  setup = make_setup(proj['mean2d'], proj['conic'], proj['opacity'],
                     proj['depth'], cfg)
  _, inside = tile_pixels(cfg, means.dtype)
  listed = jnp.sum(setup.counts * jnp.sum(inside, axis=1))
  group_max = setup.counts[setup.tile_order].reshape(cfg.num_groups, -1)[:, 0]
  k = cfg.chunk_size
  evaluated = jnp.sum((group_max + k - 1) // k) * k * cfg.group_tiles * (
      cfg.tile_pixels)
  dense_pairs = n * camera.height * camera.width
  return {
      'counts': setup.counts,
      'listed_fraction': listed / dense_pairs,
      'evaluated_fraction': evaluated / dense_pairs,
  }
