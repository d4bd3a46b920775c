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
  Two stages, both conservative, so culling never drops a contributing pair
  and results are exact, not approximate:
  1. Screen-space extent: the footprint ellipse {sigma <= bound} lies in the
     box mean2d +- sqrt(2 bound diag(Sigma2D)); widened by 1 % (plus the
     float error of inverting the conic) and 1 pixel, it gives each
     Gaussian a rectangle of tiles. Only these (tile, Gaussian) pairs are
     ever generated.
  2. Exact ellipse-vs-tile test on each generated pair: kept iff the minimum
     of sigma over the rectangle spanned by the tile's pixel centres is below
     the bound (plus a small float margin). The minimum of this convex
     quadratic over a box is computed exactly (zero if the centre is inside,
     otherwise the best of the four clamped edge minimisers).
* Lists. Pairs are enumerated Gaussian by Gaussian in depth order into a
  fixed buffer of `pair_capacity` slots and sorted by tile (one packed int32
  key, tile * pair_capacity + slot, so the sort is stable and each tile's
  list stays in depth order). Each tile's list is then the contiguous range
  [start, start + count) of the sorted buffer: its length is what overlaps
  the tile, not N, and no [tiles, N] array is built. Scenes with more pairs
  than `pair_capacity` are finished in further windows over the next slots
  (later Gaussians in depth order), composited on top of the earlier
  windows, so overflow stays exact.
* Within a window, a tile with more than `capacity` Gaussians is finished
  in further passes over its next `capacity` entries (also exact).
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
EXTENT_SLACK = 1e-2  # Relative slack on the footprint's squared extent.
EXTENT_PIXELS = 1.0  # Absolute slack on the footprint's extent, pixels.
MIN_PAIR_CAPACITY = 4096  # Default pair buffer: at least this many slots,
PAIRS_PER_GAUSSIAN = 4  # or this many per Gaussian (at most N x tiles).
_KEY_LIMIT = 2**31 - 1  # Packed sort keys are int32.


class TileConfig(NamedTuple):
  """Static rasteriser configuration (hashable; a custom_vjp nondiff arg)."""
  height: int
  width: int
  tile_size: int
  chunk_size: int  # Gaussians per loop step.
  capacity: int  # Per-tile entries per pass, a multiple of chunk_size.
  group_tiles: int  # Tiles per load-balancing group.
  sequential_batch: bool = True  # jax.vmap runs frames one by one.
  pair_capacity: int = MIN_PAIR_CAPACITY  # (tile, Gaussian) slots / window.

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


def default_pair_capacity(num_gaussians: int, num_tiles: int) -> int:
  """Pair buffer size for `pair_capacity=None`.

  max(4096, 4 N) slots, at most N x tiles (then one window always holds
  every pair). Gaussians of realistic size touch 1 to 4 tiles each; larger
  ones take further windows (each costs one more sort of the buffer and one
  more walk over the tile groups; measured in docs/renderer.md).
  """
  return max(1, min(num_gaussians * num_tiles,
                    max(MIN_PAIR_CAPACITY, PAIRS_PER_GAUSSIAN * num_gaussians)))


def make_config(height: int, width: int, num_gaussians: int,
                tile_size: int = 16, chunk_size: int = 8,
                capacity: int | None = None,
                group_size: int = 32,
                sequential_batch: bool = True,
                pair_capacity: int | None = None) -> TileConfig:
  """Builds a `TileConfig`.

  `capacity=None` means N (a tile never needs a second pass);
  `pair_capacity=None` means `default_pair_capacity`. The pair capacity is
  capped so that packed sort keys fit in int32.
  """
  chunk_size = max(1, min(chunk_size, num_gaussians))
  cap = num_gaussians if capacity is None else min(capacity, num_gaussians)
  cap = max(chunk_size, -(-cap // chunk_size) * chunk_size)
  num_tiles = -(-height // tile_size) * -(-width // tile_size)
  num_groups = -(-num_tiles // max(1, min(group_size, num_tiles)))
  group_tiles = -(-num_tiles // num_groups)
  pairs = (default_pair_capacity(num_gaussians, num_tiles)
           if pair_capacity is None else int(pair_capacity))
  pairs = max(1, min(pairs, _KEY_LIMIT // (num_groups * group_tiles + 1)))
  return TileConfig(height, width, tile_size, chunk_size, cap, group_tiles,
                    bool(sequential_batch), pairs)


def _tile_origin(cfg: TileConfig, tile=None):
  """Top-left pixel (x, y) of tiles `tile` (default: every padded tile) and
  whether each is a real tile."""
  if tile is None:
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


def cull_bound(opacity: Array) -> tuple[Array, Array]:
  """Culling bound on sigma [N] (with float margin) and the live mask [N]
  (opacity > 0 and able to reach alpha >= 1/255 somewhere)."""
  positive = opacity > 0
  bound = jnp.log(jnp.where(positive, 255.0 * opacity, 1.0))
  bound = bound + CULL_MARGIN + 1e-4 * jnp.abs(bound)
  return bound, positive & (bound >= 0)


def pair_overlap(tile, mean2d, conic, bound, live, cfg: TileConfig) -> Array:
  """Exact test: can the Gaussian reach alpha >= 1/255 inside the tile?

  Args:
    tile: int tile indices, any shape broadcasting with the others' leading
      shape.
    mean2d: [..., 2], conic: [..., 3], bound, live: [...] (`cull_bound`).
    cfg: the tile configuration.

  Returns:
    bool, the broadcast shape.
  """
  dtype = mean2d.dtype
  x_start, y_start, real = _tile_origin(cfg, tile)
  x_lo, y_lo = x_start + 0.5, y_start + 0.5  # First and last pixel centres.
  x_hi = jnp.maximum(jnp.minimum(x_start + cfg.tile_size, cfg.width) - 0.5,
                     x_lo)
  y_hi = jnp.maximum(jnp.minimum(y_start + cfg.tile_size, cfg.height) - 0.5,
                     y_lo)
  dx_lo = x_lo.astype(dtype) - mean2d[..., 0]
  dx_hi = x_hi.astype(dtype) - mean2d[..., 0]
  dy_lo = y_lo.astype(dtype) - mean2d[..., 1]
  dy_hi = y_hi.astype(dtype) - mean2d[..., 1]
  a, b, c = conic[..., 0], conic[..., 1], conic[..., 2]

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
  return live & (sigma_min <= bound) & real


def tile_overlap(mean2d, conic, opacity, cfg: TileConfig) -> Array:
  """[T', N] bool: can Gaussian n reach alpha >= 1/255 inside tile t?

  The exact test for every (tile, Gaussian) pair (diagnostics and tests;
  the rasteriser tests only the pairs inside each Gaussian's tile range).
  """
  mean2d, conic, opacity = jax.lax.stop_gradient((mean2d, conic, opacity))
  bound, live = cull_bound(opacity)
  tile = jnp.arange(cfg.padded_tiles)[:, None]
  return pair_overlap(tile, mean2d[None], conic[None], bound[None],
                      live[None], cfg)


def tile_ranges(mean2d, conic, bound, live, cfg: TileConfig) -> Array:
  """Conservative tile rectangle of every Gaussian's footprint.

  The footprint {sigma <= bound} spans mean2d +- sqrt(2 bound Sigma2D_xx)
  in x (Sigma2D_xx = C / (A C - B^2) from the conic; y alike with A),
  widened by EXTENT_SLACK (plus the float error of A C - B^2) and
  EXTENT_PIXELS.

  Returns:
    [N, 4] int32 (x0, x1, y0, y1), inclusive tile columns and rows clipped
    to the image; x1 = x0 - 1 and y1 = y0 - 1 (empty) for Gaussians that
    reach no tile.
  """
  a, b, c = conic[:, 0], conic[:, 1], conic[:, 2]
  det = a * c - b * b
  known = jnp.isfinite(det) & (det > 0)
  safe_det = jnp.where(known, det, 1.0)
  slack = 1.0 + EXTENT_SLACK + 1e-6 * (jnp.abs(a * c) + b * b) / safe_det
  scale = 2.0 * jnp.maximum(bound, 0.0) * slack / safe_det
  hit = live
  ranges = []
  for centre, var, tiles in ((mean2d[:, 0], c, cfg.tiles_x),
                             (mean2d[:, 1], a, cfg.tiles_y)):
    extent = jnp.sqrt(scale * jnp.abs(var)) + EXTENT_PIXELS
    # A degenerate conic (unknown extent) gets the whole image.
    lo = jnp.where(known, jnp.floor((centre - extent) / cfg.tile_size), 0.0)
    hi = jnp.where(known, jnp.floor((centre + extent) / cfg.tile_size),
                   tiles - 1.0)
    hit = hit & (hi >= 0) & (lo <= tiles - 1)  # False for NaN too.
    ranges.append(jnp.clip(lo, 0, tiles - 1).astype(jnp.int32))
    ranges.append(jnp.clip(hi, 0, tiles - 1).astype(jnp.int32))
  x0, x1, y0, y1 = ranges
  return jnp.stack([x0, jnp.where(hit, x1, x0 - 1), y0,
                    jnp.where(hit, y1, y0 - 1)], axis=-1)


def _areas(ranges: Array) -> Array:
  """[N] tiles in each rectangle of `tile_ranges`."""
  return (ranges[:, 1] - ranges[:, 0] + 1) * (ranges[:, 3] - ranges[:, 2] + 1)


class Footprints(NamedTuple):
  """Per-Gaussian culling data of one frame (non-differentiable)."""
  order: Array  # [N] depth order (input indices).
  ranges: Array  # [N, 4] tile rectangles (`tile_ranges`), depth order.
  ends: Array  # [N] int32 inclusive cumsum of the rectangles' areas.
  num_windows: Array  # int32: windows of pair_capacity slots to process.
  mean2d: Array  # [N, 2], input order (stop-gradient, as below).
  conic: Array  # [N, 3]
  bound: Array  # [N] (`cull_bound`)
  live: Array  # [N]


def make_footprints(mean2d, conic, opacity, depth,
                    cfg: TileConfig) -> Footprints:
  """Depth order, tile rectangles and pair counts (O(N) memory)."""
  mean2d, conic, opacity, depth = jax.lax.stop_gradient(
      (mean2d, conic, opacity, depth))
  order = jnp.argsort(depth, stable=True)
  bound, live = cull_bound(opacity)
  ranges = tile_ranges(mean2d, conic, bound, live, cfg)[order]
  ends = jnp.cumsum(_areas(ranges), dtype=jnp.int32)
  total = jnp.sum(_areas(ranges), dtype=jnp.int32)
  num_windows = (total + cfg.pair_capacity - 1) // cfg.pair_capacity
  return Footprints(order, ranges, ends, num_windows.astype(jnp.int32),
                    mean2d, conic, bound, live)


class Setup(NamedTuple):
  """Tile lists of one window of pairs (non-differentiable)."""
  pairs: Array  # [M] Gaussian indices grouped by tile, depth order inside.
  start: Array  # [T'] first slot of every tile's list in `pairs`.
  counts: Array  # [T'] list lengths.
  tile_order: Array  # [T'] tiles by decreasing list length (stable).


def window_setup(fp: Footprints, window, cfg: TileConfig) -> Setup:
  """Enumerates, tests and sorts the pairs in slots window * M .. + M - 1.

  Slot s belongs to the Gaussian of depth rank r with ends[r - 1] <= s <
  ends[r], and to the tile at row-major position s - ends[r - 1] of its
  rectangle; so slots run through the Gaussians in depth order, and a
  stable sort by tile keeps each tile's list in depth order. O(M log M)
  time, O(M + T') memory (M = cfg.pair_capacity, T' padded tiles).
  """
  n = fp.order.shape[0]
  m = cfg.pair_capacity
  index = jnp.arange(m, dtype=jnp.int32)
  slot = window * m + index
  rank = jnp.searchsorted(fp.ends, slot, side='right').astype(jnp.int32)
  valid = rank < n
  rank = jnp.minimum(rank, max(n - 1, 0))
  box = fp.ranges[rank]
  local = slot - (fp.ends[rank] - _areas(box))
  cols = jnp.maximum(box[:, 1] - box[:, 0] + 1, 1)
  tile = (box[:, 2] + local // cols) * cfg.tiles_x + box[:, 0] + local % cols
  gauss = fp.order[rank]
  keep = valid & pair_overlap(tile, fp.mean2d[gauss], fp.conic[gauss],
                              fp.bound[gauss], fp.live[gauss], cfg)
  # One packed int32 key: sorting it is a stable sort by tile (and several
  # times faster than a two-operand sort on CPU).
  key = jnp.sort(jnp.where(keep, tile, cfg.padded_tiles) * m + index)
  sorted_tile = key // m
  pairs = jnp.where(sorted_tile < cfg.padded_tiles, gauss[key % m], n)
  tiles = jnp.arange(cfg.padded_tiles, dtype=jnp.int32)
  start = jnp.searchsorted(sorted_tile, tiles, side='left').astype(jnp.int32)
  end = jnp.searchsorted(sorted_tile, tiles, side='right').astype(jnp.int32)
  counts = end - start
  tile_order = jnp.argsort(-counts, stable=True).astype(jnp.int32)
  return Setup(pairs.astype(jnp.int32), start, counts, tile_order)


def chunk_indices(setup: Setup, ids, first, count, k: int, n: int) -> Array:
  """[G, k] Gaussian indices: entries first .. first + k - 1 of the lists of
  tiles `ids` [G] (`first` a scalar or [G]); sentinel `n` at or after
  `count` [G]."""
  offset = jnp.reshape(first, (-1, 1)) + jnp.arange(k, dtype=jnp.int32)
  where = jnp.clip(setup.start[ids][:, None] + offset, 0,
                   setup.pairs.shape[0] - 1)
  return jnp.where(offset < count[:, None], setup.pairs[where], n)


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
                    chunk_size=8, group_size=32,
                    pair_capacity=None) -> dict[str, Array]:
  """Culling statistics for one frame (for benchmarks / diagnostics).

  Builds the full [T', N] exact test, so meant for diagnostics only.

  Returns:
    dict with 'counts' [T'] Gaussians per tile; 'generated_pairs' (pairs in
    the Gaussians' tile rectangles, stage 1) and 'listed_pairs' (kept by the
    exact test); 'num_windows' (pair windows the rasteriser runs);
    'listed_fraction' (listed Gaussian-pixel pairs / N H W) and
    'evaluated_fraction' (pairs the rasteriser evaluates, incl. chunk, group
    and tile padding, / N H W; one window, capacity N).
  """
  proj = camera_lib.project_gaussians(means, scales, quats, opacities, camera)
  n = means.shape[0]
  cfg = make_config(camera.height, camera.width, n, tile_size, chunk_size,
                    group_size=group_size, pair_capacity=pair_capacity)
  fp = make_footprints(proj['mean2d'], proj['conic'], proj['opacity'],
                       proj['depth'], cfg)
  counts = jnp.sum(tile_overlap(proj['mean2d'], proj['conic'],
                                proj['opacity'], cfg), axis=1, dtype=jnp.int32)
  _, inside = tile_pixels(cfg, means.dtype)
  listed = jnp.sum(counts * jnp.sum(inside, axis=1))
  tile_order = jnp.argsort(-counts, stable=True)
  group_max = counts[tile_order].reshape(cfg.num_groups, -1)[:, 0]
  k = cfg.chunk_size
  evaluated = jnp.sum((group_max + k - 1) // k) * k * cfg.group_tiles * (
      cfg.tile_pixels)
  dense_pairs = n * camera.height * camera.width
  return {
      'counts': counts,
      'generated_pairs': jnp.sum(_areas(fp.ranges)),
      'listed_pairs': jnp.sum(counts),
      'num_windows': fp.num_windows,
      'listed_fraction': listed / dense_pairs,
      'evaluated_fraction': evaluated / dense_pairs,
  }
