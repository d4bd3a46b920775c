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

"""Tiled rasteriser with a recomputing `jax.custom_vjp`.

Same math as `dense.py` (conventions in `splat.py` / `docs/renderer.md`);
tiles, culling and lists are in `tiles.py`.

* Forward: for every pass over the per-tile lists (more than one only when a
  tile overflows `capacity`), for every group of tiles (sorted by list
  length), a `lax.while_loop` walks the group's lists in chunks of
  `chunk_size` Gaussians, front to back, until the group's longest list ends
  or all its pixels have stopped (T < 1e-4). Inside a chunk the
  transmittance is multiplied sequentially, as in the reference.
* Only the accumulated image sum_i w_i c_i and the final transmittance are
  saved for the backward pass.
* Backward: walks the same lists front to back again, recomputing alpha, T
  and the stop chunk by chunk (bit-identical to the forward), with
    dL/dalpha_i = T_i g.c_i
                  - (g.(acc - prefix_i) + g_T T_final) / (1 - alpha_i),
  prefix_i = sum_{j <= i} w_j c_j, g = dL/dacc, g_T = dL/dT_final, so it
  needs no per-pair storage: memory does not scale with Gaussians x pixels.
  Per-pair gradients are reduced over the tile's pixels and scatter-added
  into the Gaussians.
"""

import functools
from typing import Any

import jax
import jax.numpy as jnp

from vgmae_jax.render import camera as camera_lib
from vgmae_jax.render import dense
from vgmae_jax.render import tiles

Array = Any


def _pad(x):
  """Appends a zero row (the transparent sentinel Gaussian) to [N, ...]."""
  return jnp.concatenate([x, jnp.zeros((1,) + x.shape[1:], x.dtype)], axis=0)


def _chunk(pixels, params, idx, trans, done):
  """Alpha, T and weights of one chunk of every tile's list.

  Args:
    pixels: [G, P, 2] pixel centres.
    params: padded (mean2d, conic, opacity, colors), each [N + 1, ...].
    idx: [G, K] Gaussian indices, depth order along K.
    trans: [G, P] transmittance before the chunk.
    done: [G, P] bool, pixel already stopped (or outside the image).

  Returns:
    dict of per-pair [G, P, K] arrays, the new 'trans' and 'done' [G, P],
    and the gathered 'conic' [G, K, 3] and 'colors' [G, K, C].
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
  # T is non-increasing, so the first stop ends the pixel for good.
  active = (t_before * one_minus >= dense.T_MIN) & ~done[:, :, None]
  weights = jnp.where(active, alpha * t_before, 0.0)
  new_trans = jnp.min(jnp.where(active, t_before * one_minus,
                                trans[:, :, None]), axis=-1)
  new_done = done | (t < dense.T_MIN)
  return dict(dx=dx, dy=dy, gauss=gauss, raw=raw, alpha=alpha,
              one_minus=one_minus, t_before=t_before, active=active,
              weights=weights, trans=new_trans, done=new_done,
              conic=conic, colors=colors)


def _loop(cfg, fp, step_fn, tile_state, shared, tile_consts):
  """Runs `step_fn` over all pair windows, passes, tile groups and chunks.

  Args:
    cfg: `tiles.TileConfig`.
    fp: `tiles.Footprints` of the frame.
    step_fn: (group_state, shared, group_consts, idx [G, K]) ->
      (group_state, shared).
    tile_state: dict of [T', P, ...] per-pixel loop state; must hold 'done'.
    shared: pytree of global accumulators.
    tile_consts: dict of [T', P, ...] read-only per-pixel inputs.

  Returns:
    (tile_state, shared) after the last chunk.
  """
  cap, k, group = cfg.capacity, cfg.chunk_size, cfg.group_tiles
  n = fp.order.shape[0]
  if n == 0:  # Nothing to composite (and nothing to index).
    return tile_state, shared
  take = lambda tree, ids: jax.tree.map(lambda x: x[ids], tree)

  def window_body(state):
    window, tile_state, shared = state
    setup = tiles.window_setup(fp, window, cfg)
    num_passes = (setup.counts[setup.tile_order[0]] + cap - 1) // cap

    def pass_body(state):
      pass_index, tile_state, shared = state
      pass_counts = jnp.clip(setup.counts - pass_index * cap, 0, cap)

      def group_body(group_carry):
        group_index, tile_state, shared = group_carry
        ids = jax.lax.dynamic_slice_in_dim(setup.tile_order,
                                           group_index * group, group)
        group_state = take(tile_state, ids)
        group_consts = take(tile_consts, ids)
        group_counts = setup.counts[ids]
        num_chunks = (pass_counts[ids[0]] + k - 1) // k

        def chunk_body(chunk_carry):
          chunk, group_state, shared = chunk_carry
          idx = tiles.chunk_indices(setup, ids, pass_index * cap + chunk * k,
                                    group_counts, k, n)
          group_state, shared = step_fn(group_state, shared, group_consts,
                                        idx)
          return chunk + 1, group_state, shared

        def chunk_cond(chunk_carry):
          chunk, group_state, _ = chunk_carry
          return (chunk < num_chunks) & ~jnp.all(group_state['done'])

        _, group_state, shared = jax.lax.while_loop(
            chunk_cond, chunk_body, (jnp.int32(0), group_state, shared))
        tile_state = jax.tree.map(lambda x, y: x.at[ids].set(y), tile_state,
                                  group_state)
        return group_index + 1, tile_state, shared

      def group_cond(group_carry):
        group_index = group_carry[0]
        first = jnp.minimum(group_index * group, cfg.padded_tiles - 1)
        return (group_index < cfg.num_groups) & (
            pass_counts[setup.tile_order[first]] > 0)

      _, tile_state, shared = jax.lax.while_loop(
          group_cond, group_body, (jnp.int32(0), tile_state, shared))
      return pass_index + 1, tile_state, shared

    _, tile_state, shared = jax.lax.while_loop(
        lambda state: state[0] < num_passes, pass_body,
        (jnp.int32(0), tile_state, shared))
    return window + 1, tile_state, shared

  _, tile_state, shared = jax.lax.while_loop(
      lambda state: (state[0] < fp.num_windows) & ~jnp.all(
          state[1]['done']), window_body,
      (jnp.int32(0), tile_state, shared))
  return tile_state, shared


def _forward(cfg, mean2d, conic, opacity, colors, depth):
  fp = tiles.make_footprints(mean2d, conic, opacity, depth, cfg)
  params = tuple(_pad(p) for p in (mean2d, conic, opacity, colors))
  pixels, inside = tiles.tile_pixels(cfg, mean2d.dtype)
  shape = (cfg.padded_tiles, cfg.tile_pixels)

  def step(state, shared, consts, idx):
    out = _chunk(consts['pixels'], params, idx, state['trans'], state['done'])
    acc = state['acc'] + jnp.einsum('gpk,gkc->gpc', out['weights'],
                                    out['colors'])
    return dict(acc=acc, trans=out['trans'], done=out['done']), shared

  state = dict(acc=jnp.zeros(shape + (colors.shape[1],), colors.dtype),
               trans=jnp.ones(shape, mean2d.dtype), done=~inside)
  state, _ = _loop(cfg, fp, step, state, (), dict(pixels=pixels))
  return tiles.from_tiles(state['acc'], cfg), tiles.from_tiles(
      state['trans'], cfg)


def _backward(cfg, mean2d, conic, opacity, colors, depth, acc, t_final,
              g_acc_image, g_trans):
  """Gradients w.r.t. (mean2d, conic, opacity, colors, depth)."""
  fp = tiles.make_footprints(mean2d, conic, opacity, depth, cfg)
  params = tuple(_pad(p) for p in (mean2d, conic, opacity, colors))
  pixels, inside = tiles.tile_pixels(cfg, mean2d.dtype)
  g_acc = tiles.to_tiles(g_acc_image, cfg)
  # g.acc + g_T T_final: minus g.prefix_i, it is what lies behind pair i.
  g_total = tiles.to_tiles(
      jnp.sum(g_acc_image * acc, axis=-1) + g_trans * t_final, cfg)
  shape = (cfg.padded_tiles, cfg.tile_pixels)

  def step(state, grads, consts, idx):
    out = _chunk(consts['pixels'], params, idx, state['trans'], state['done'])
    weights, g_acc = out['weights'], consts['g_acc']
    g_dot_c = jnp.einsum('gpc,gkc->gpk', g_acc, out['colors'])
    g_prefix = state['g_prefix'][:, :, None] + jnp.cumsum(
        weights * g_dot_c, axis=-1)
    g_alpha = out['t_before'] * g_dot_c - (
        consts['g_total'][:, :, None] - g_prefix) / out['one_minus']
    live = out['active'] & (out['raw'] < dense.ALPHA_MAX) & (
        out['alpha'] > 0)
    g_raw = jnp.where(live, g_alpha, 0.0)
    g_sigma = -g_raw * out['raw']
    dx, dy = out['dx'], out['dy']
    a = out['conic'][:, None, :, 0]
    b = out['conic'][:, None, :, 1]
    c = out['conic'][:, None, :, 2]
    g_conic = jnp.stack([
        jnp.sum(g_sigma * 0.5 * dx * dx, axis=1),
        jnp.sum(g_sigma * dx * dy, axis=1),
        jnp.sum(g_sigma * 0.5 * dy * dy, axis=1)
    ], axis=-1)
    g_mean2d = -jnp.stack([
        jnp.sum(g_sigma * (a * dx + b * dy), axis=1),
        jnp.sum(g_sigma * (b * dx + c * dy), axis=1)
    ], axis=-1)
    g_opacity = jnp.sum(g_raw * out['gauss'], axis=1)
    g_colors = jnp.einsum('gpk,gpc->gkc', weights, g_acc)
    grads = tuple(g.at[idx].add(u) for g, u in zip(
        grads, (g_mean2d, g_conic, g_opacity, g_colors)))
    state = dict(trans=out['trans'], done=out['done'],
                 g_prefix=g_prefix[:, :, -1])
    return state, grads

  state = dict(trans=jnp.ones(shape, mean2d.dtype), done=~inside,
               g_prefix=jnp.zeros(shape, mean2d.dtype))
  grads = tuple(jnp.zeros_like(p) for p in params)
  consts = dict(pixels=pixels, g_acc=g_acc, g_total=g_total)
  _, grads = _loop(cfg, fp, step, state, grads, consts)
  n = mean2d.shape[0]
  return tuple(g[:n] for g in grads) + (jnp.zeros_like(depth),)


def _sequential_vmap(fn):
  """Makes `jax.vmap(fn)` run `fn` frame by frame with `lax.map`.

  Batching the while loops directly would run every frame to the longest
  loop of the batch and carry the whole batch through each iteration; a
  sequential map keeps per-frame trip counts and per-frame memory (measured
  2.4x faster for a 16-frame clip on CPU).
  """
  wrapped = jax.custom_batching.custom_vmap(fn)

  def rule(axis_size, in_batched, *args):
    del axis_size
    batched = tuple(a for a, b in zip(args, in_batched) if b)

    def one(batched_slice):
      it = iter(batched_slice)
      return wrapped(*(next(it) if b else a for a, b in zip(args, in_batched)))

    out = jax.lax.map(one, batched)
    return out, jax.tree.map(lambda _: True, out)

  wrapped.def_vmap(rule)
  return wrapped


# Bounded: one entry per static TileConfig (image size, Gaussian count, tile
# options) a process renders with; a few per run, 32 covers sweeps.
@functools.lru_cache(maxsize=32)
def _kernels(cfg):
  """(forward, backward) for a static config, sequential under vmap.

  Cached so that repeated renders with the same config reuse the same
  function objects (and so JAX's tracing caches).
  """
  forward = functools.partial(_forward, cfg)
  backward = functools.partial(_backward, cfg)
  if cfg.sequential_batch:
    forward, backward = _sequential_vmap(forward), _sequential_vmap(backward)
  return forward, backward


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def rasterize(cfg, mean2d, conic, opacity, colors, depth):
  """Composites projected Gaussians front to back.

  Args:
    cfg: static `tiles.TileConfig`.
    mean2d: [N, 2] projected centres, pixels.
    conic: [N, 3] (A, B, C) inverse 2-D covariances.
    opacity: [N] opacities (zero for dropped Gaussians).
    colors: [N, C] features.
    depth: [N] sort keys (not differentiated).

  Returns:
    acc: [H, W, C] sum_i w_i c_i (no background).
    t_final: [H, W] final transmittance.
  """
  return _kernels(cfg)[0](mean2d, conic, opacity, colors, depth)


def _rasterize_fwd(cfg, mean2d, conic, opacity, colors, depth):
  acc, t_final = _kernels(cfg)[0](mean2d, conic, opacity, colors, depth)
  residuals = (mean2d, conic, opacity, colors, depth, acc, t_final)
  return (acc, t_final), residuals


def _rasterize_bwd(cfg, residuals, cotangents):
  return _kernels(cfg)[1](*residuals, *cotangents)


rasterize.defvjp(_rasterize_fwd, _rasterize_bwd)


def render_tiled(means, scales, quats, opacities, features, camera,
                 background, *, tile_size=16, chunk_size=8, capacity=None,
                 group_size=32, sequential_batch=True, pair_capacity=None):
  """Tiled render (no validation; see `splat.render` for the contract)."""
  proj = camera_lib.project_gaussians(means, scales, quats, opacities, camera)
  cfg = tiles.make_config(camera.height, camera.width, means.shape[0],
                          tile_size, chunk_size, capacity, group_size,
                          sequential_batch, pair_capacity)
  num_channels = features.shape[1]
  colors = jnp.concatenate([features, proj['camera_z'][:, None]], axis=1)
  acc, t_final = rasterize(cfg, proj['mean2d'], proj['conic'],
                           proj['opacity'], colors, proj['depth'])
  image = acc[..., :num_channels] + t_final[..., None] * background
  return {'image': image, 'alpha': 1.0 - t_final,
          'depth': acc[..., num_channels]}
