"""Per-tile compositing weights: the fit's weights, sparse in Gaussians.

`flow_weights.pixel_weights` is dense, [H * W, N]: every Gaussian at every
pixel. A Gaussian only reaches alpha >= 1/255 near its centre, so most of
that array is zero, and at 128 x 128 with N = 256 it is what the
Gauss-Newton fit spends its time on (building it and reading it in every
step). Here each `tile_size` x `tile_size` tile keeps only the Gaussians
that can reach it (the renderer's exact ellipse-vs-tile test,
`render/tiles.py`), the first `capacity` of them in depth order:

  ids     [T, L] int32  Gaussian index of slot l of tile t (N: empty slot)
  weights [T, P, L]     w of slot l at pixel p of tile t (P = tile_size^2,
                        pixels row-major within the tile, tiles row-major)

T = ceil(H / tile) * ceil(W / tile), L = `capacity`. The weights equal the
dense ones (`pixel_weights`, same compositing: 3DGS alpha clamp and early
stop) wherever a tile has at most L overlapping Gaussians; a tile with more
keeps its L front-most and drops the rest (an approximation: the dropped
ones are behind L others). `overflow` counts such tiles. Pixels of padded
tiles outside the image have zero weights.
"""
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from vgmae_jax import render
from vgmae_jax.render import dense
from vgmae_jax.render import tiles

Array = Any


class TileWeights(NamedTuple):
  """Sparse weights of one frame (module docstring); leading axes batch."""
  ids: Array      # [..., T, L] int32, N marks an empty slot
  weights: Array  # [..., T, P, L] float32


def tile_config(camera: render.Camera, num_gaussians: int,
                tile_size: int) -> tiles.TileConfig:
  """The renderer's tile grid for the camera's size."""
  return tiles.make_config(camera.height, camera.width, num_gaussians,
                           tile_size=tile_size)


def pixel_layout(height: int, width: int, tile_size: int
                 ) -> tuple[jax.Array, jax.Array]:
  """Pixel centres [T, P, 2] (x, y) of the tiles and their in-image mask
  [T, P] (padded pixels False)."""
  cfg = tiles.make_config(height, width, 1, tile_size=tile_size)
  pixels, inside = tiles.tile_pixels(cfg, jnp.float32)
  return pixels[:cfg.num_tiles], inside[:cfg.num_tiles]


def frame_weights(means: Array, scales: Array, quats: Array,
                  opacities: Array, camera: render.Camera, *,
                  tile_size: int, capacity: int) -> TileWeights:
  """Per-tile weights of one frame (module docstring).

  Args:
    means: [N, 3] world-space means; scales [N, 3]; quats [N, 4];
      opacities [N].
    camera: the camera (its size sets the pixels).
    tile_size, capacity: the tile edge and the slots per tile (static).

  Returns:
    `TileWeights` (no gradient flows through it).
  """
  num = means.shape[0]
  capacity = min(int(capacity), num)
  proj, order = dense.sorted_projection(means, scales, quats, opacities,
                                        camera)
  cfg = tile_config(camera, num, tile_size)
  overlap = tiles.tile_overlap(proj['mean2d'], proj['conic'],
                               proj['opacity'], cfg)[:cfg.num_tiles]
  # Each tile's overlapping Gaussians in depth order fill its slots; the
  # slot of the j-th (front to back) is the count of those before it.
  # (A cumulative count and one scatter: XLA's top_k/sort on the CPU
  # cost ~15x more here.)
  in_order = overlap[:, order]  # [T, N], columns front to back
  slot = jnp.cumsum(in_order, axis=1, dtype=jnp.int32) - 1
  slot = jnp.where(in_order & (slot < capacity), slot, capacity)
  rows = jnp.arange(overlap.shape[0], dtype=jnp.int32)[:, None]
  ids = jnp.full((overlap.shape[0], capacity + 1), num, jnp.int32).at[
      rows, slot].set(jnp.broadcast_to(order.astype(jnp.int32),
                                       slot.shape))[:, :capacity]
  valid = ids < num
  safe = jnp.minimum(ids, num - 1)
  pixels, inside = pixel_layout(camera.height, camera.width, tile_size)
  alpha = dense.gaussian_alpha(
      pixels, proj['mean2d'][safe], proj['conic'][safe],
      jnp.where(valid, proj['opacity'][safe], 0.))
  weights, _ = dense.composite(alpha)
  weights = jnp.where(inside[..., None], weights, 0.)
  return jax.lax.stop_gradient(TileWeights(ids, weights))


def window_weights(means: Array, gaussians: dict[str, Array],
                   camera: render.Camera, *, tile_size: int,
                   capacity: int) -> TileWeights:
  """`frame_weights` of every frame: means [T, N, 3] -> leading axis T."""
  return jax.vmap(lambda m: frame_weights(
      m, gaussians['scales'], gaussians['quats'], gaussians['opacities'],
      camera, tile_size=tile_size, capacity=capacity))(means)


def overlap_counts(means: Array, scales: Array, quats: Array,
                   opacities: Array, camera: render.Camera, *,
                   tile_size: int) -> jax.Array:
  """[T] int: how many Gaussians of one frame can reach each tile."""
  proj = render.project_gaussians(means, scales, quats, opacities, camera)
  cfg = tile_config(camera, means.shape[0], tile_size)
  overlap = tiles.tile_overlap(proj['mean2d'], proj['conic'],
                               proj['opacity'], cfg)[:cfg.num_tiles]
  return jnp.sum(overlap, axis=-1)


def overflow(means: Array, scales: Array, quats: Array, opacities: Array,
             camera: render.Camera, *, tile_size: int,
             capacity: int) -> jax.Array:
  """Tiles of one frame with more than `capacity` overlapping Gaussians
  (those whose weights `frame_weights` approximates)."""
  return jnp.sum(overlap_counts(means, scales, quats, opacities, camera,
                                tile_size=tile_size) > capacity)


def to_dense(tw: TileWeights, height: int, width: int,
             num_gaussians: int, tile_size: int) -> jax.Array:
  """[H * W, N] dense weights of one frame's `TileWeights` (tests and
  diagnostics; row-major pixels like `flow_weights.pixel_weights`)."""
  pixels, inside = pixel_layout(height, width, tile_size)
  rows = (pixels[..., 1].astype(jnp.int32) * width
          + pixels[..., 0].astype(jnp.int32))  # [T, P]
  rows = jnp.where(inside, rows, height * width)
  out = jnp.zeros((height * width + 1, num_gaussians + 1), tw.weights.dtype)
  out = out.at[rows[..., None], tw.ids[:, None, :]].add(tw.weights)
  return out[:-1, :-1]
