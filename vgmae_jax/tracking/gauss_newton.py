"""Gauss-Newton (IRLS) steps on the warping loss of one window's motion.

A solver for the test-time fit (`tracking/flow_fit.py`, `solver=
'gauss_newton'`; not in the paper). It minimises the same objective as the
Adam fit, `flow_loss.clip_flow_loss` (tested: its loss value and gradient
are that function's), but uses the structure of the loss:

* With the rendering geometry held fixed (as the loss does), the flow of
  frame pair (t, t + 1) is linear in that pair's displacements
  d_i = x_i^{t+1} - x_i^t (pixels): F_fwd^t(p) = sum_i w_i^t(p) d_i with
  frame t's compositing weights, F_bwd^{t+1}(p) = -sum_i w_i^{t+1}(p) d_i
  with frame t + 1's (`flow_weights.pixel_weights`).
* Residuals r(p, c) = I_{t+1}(p + F_fwd(p)) - I_t(p) (and the backward
  one) are linearised in d with the exact derivative of the bilinear
  sample; the Charbonnier penalty is handled by iteratively reweighted least
  squares, psi = rho'(r) / r = 1 / sqrt(r^2 + eps^2). Pixels whose target
  leaves the image are left out, as in the loss.
* The normal equations of one pair couple all 2N unknowns: H = sum_p psi
  (w(p) w(p)^T) (x) (g g^T), b = sum_p psi r w(p) (x) g, g the image
  gradient at the warped point. Each step solves (H + lambda diag(H) +
  mu I) delta = -b (Levenberg-Marquardt damping `DAMPING`; mu a tiny ridge
  so Gaussians without pixels stay put) and moves each Gaussian by at most
  `MAX_STEP` pixels (the bilinear linearisation holds within a pixel).
* H is summed over `HESSIAN_BLOCK` x `HESSIAN_BLOCK` pixel blocks (the
  blocks' summed image terms with their mean weights, `hessian_blocks`):
  it only shapes the step; b, and so the fixed point, use every pixel.
* Pairs decouple given the weights (each pair's residuals depend only on its
  own d), so all pairs of a window are solved at once. The weights of
  frames 1 .. k - 1 move with the fit; they are recomputed every
  `weights_every` steps.

One step costs about as much as a few Adam steps (the [N, P] x [P, 3N]
product for H dominates); about 10 steps reach the Adam fit's 80-step AJ
(docs/motion_fit.md). With `tile_capacity` = L > 0 (chosen by
`tile_capacity` from the Gaussians, e.g. for n = 256 at 128 x 128) the
weights are kept per tile instead (`tracking/tile_weights.py`: each
tile's front-most L Gaussians that reach it), and the same terms cost
T L^2 per pair (`tiled_direction_terms`) instead of N^2 P; they equal the
dense terms wherever no tile overflows its slots.
"""
from typing import Any, Callable

import jax
import jax.numpy as jnp

from vgmae_jax import render
from vgmae_jax.render import rendered_flow
from vgmae_jax.tracking import flow_weights
from vgmae_jax.tracking import tile_weights
from vgmae_jax.train import flow_loss

Array = Any
DAMPING = 0.1         # Levenberg-Marquardt lambda, relative to diag(H)
RIDGE = 1e-6          # mu, relative to the mean of diag(H)
MAX_STEP = 1.0        # pixels (of the level) per Gaussian and step
HESSIAN_BLOCK = 2     # H from 2 x 2 pixel blocks (`hessian_blocks`)
TILE_SIZE = 16        # tiles of the per-tile weights (`tile_capacity`)
GAIN_FLOOR = 0.05     # `pair_gain` ignores pixels darker than this


def sample_with_gradient(image: Array, points: Array
                         ) -> tuple[jax.Array, jax.Array]:
  """`rendered_flow.bilinear_sample` and its derivative in the points.

  Args:
    image: [H, W, C]; points: [P, 2] (x, y) raster pixels.

  Returns:
    values [P, C] and gradients [P, C, 2] (d/dx, d/dy; zero where the
    sample is clamped at the border, as autodiff of the sample gives).
  """
  sample = lambda q: rendered_flow.bilinear_sample(image, q)
  unit = lambda axis: jnp.zeros_like(points).at[:, axis].set(1.)
  values, grad_x = jax.jvp(sample, (points,), (unit(0),))
  _, grad_y = jax.jvp(sample, (points,), (unit(1),))
  return values, jnp.stack([grad_x, grad_y], axis=-1)


def hessian_blocks(weights: Array, comps: Array, height: int, width: int
                   ) -> tuple[jax.Array, jax.Array]:
  """Pools pixels into HESSIAN_BLOCK x HESSIAN_BLOCK blocks for H.

  Args:
    weights: [H * W, N]; comps: [H * W, 3] per-pixel (xx, xy, yy) terms.

  Returns:
    (the blocks' mean weights [B, N], their summed terms [B, 3]): H is then
    sum_B comps_B w_B w_B^T, exact where the weights are constant over a
    block. Sizes not divisible by the block are left unpooled.
  """
  block = HESSIAN_BLOCK
  if block == 1 or height % block or width % block:
    return weights, comps
  pool = lambda x: x.reshape(height // block, block, width // block, block,
                             x.shape[-1])
  w_blocks = jnp.mean(pool(weights), axis=(1, 3)).reshape(-1,
                                                          weights.shape[-1])
  c_blocks = jnp.sum(pool(comps), axis=(1, 3)).reshape(-1, 3)
  return w_blocks, c_blocks


def _residual_terms(target: Array, source_values: Array, where: Array,
                    inside: Array) -> dict[str, jax.Array]:
  """The per-pixel IRLS terms shared by the dense and the tiled forms.

  Args:
    target: [H, W, C] frame sampled at `where`.
    source_values: [P, C] the source frame at the pixels.
    where: [P, 2] warped pixel positions; inside: [P] pixels kept.

  Returns:
    {'grad' [P, 2] d(penalty)/d(flow) per pixel, 'comps' [P, 3] its
     Gauss-Newton terms (xx, xy, yy), 'loss', 'count'}.
  """
  values, grads = sample_with_gradient(target, where)
  resid = values - source_values  # [P, C]
  eps = flow_loss.CHARBONNIER_EPS
  psi = jnp.where(inside[:, None], 1. / jnp.sqrt(resid**2 + eps**2), 0.)
  # Sums over the channels written out (XLA's CPU einsum for these
  # [P, C, 2] products is ~2x slower).
  gx, gy = grads[..., 0], grads[..., 1]
  weighted = psi * resid
  pixel_grad = jnp.stack([jnp.sum(weighted * gx, axis=1),
                          jnp.sum(weighted * gy, axis=1)], -1)  # [P, 2]
  comps = jnp.stack([jnp.sum(psi * gx * gx, axis=1),
                     jnp.sum(psi * gx * gy, axis=1),
                     jnp.sum(psi * gy * gy, axis=1)], -1)  # [P, 3]
  loss = jnp.sum(jnp.where(inside[:, None], flow_loss.charbonnier(resid),
                           0.))
  return {'grad': pixel_grad, 'comps': comps, 'loss': loss,
          'count': jnp.sum(inside.astype(jnp.float32))}


def _hessian(prod: Array) -> jax.Array:
  """[N, 3, N] summed (xx, xy, yy) products -> h [N, 2, N, 2]."""
  xx, xy, yy = prod[:, 0], prod[:, 1], prod[:, 2]
  h = jnp.stack([jnp.stack([xx, xy], -1), jnp.stack([xy, yy], -1)], -2)
  return jnp.transpose(h, (0, 2, 1, 3))


def direction_terms(source: Array, target: Array, weights: Array,
                    disp: Array, sign: float, height: int, width: int
                    ) -> dict[str, jax.Array]:
  """Linearised warp residuals of one direction of one frame pair.

  The flow is sign * weights @ disp; the residual target(p + flow(p)) -
  source(p) (module docstring).

  Args:
    source, target: [H, W, C] frames.
    weights: [H * W, N] compositing weights of the rendering frame.
    disp: [N, 2] pair displacements x^{t+1} - x^t, pixels.
    sign: +1 (forward flow) or -1 (backward).
    height, width: the image size.

  Returns:
    {'b' [N, 2] gradient of the summed penalty in disp, 'h' [N, 2, N, 2]
     its Gauss-Newton matrix (from pixel blocks), 'loss' summed Charbonnier
     error, 'count' number of inside pixels}.
  """
  pixels = flow_loss.pixel_centres(height, width)
  where = pixels + sign * (weights @ disp)
  inside = rendered_flow.inside_image(where, height, width)
  terms = _residual_terms(target, source.reshape(-1, source.shape[-1]),
                          where, inside)
  b = sign * (weights.T @ terms['grad'])
  n = weights.shape[1]
  w_sub, comps = hessian_blocks(weights, terms['comps'], height, width)
  prod = (w_sub.T @ (comps[:, :, None] * w_sub[:, None, :]).reshape(
      w_sub.shape[0], 3 * n)).reshape(n, 3, n)  # [i, (xx, xy, yy), j]
  return {'b': b, 'h': _hessian(prod), 'loss': terms['loss'],
          'count': terms['count']}


def _tiled_points(source: Array, weights: tile_weights.TileWeights,
                  disp: Array, sign: float, height: int, width: int,
                  tile_size: int) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Warped points [T * P, 2] of the tiles' pixels under the flow
  sign * sum_l w_l disp[id_l], their in-image mask [T * P] and the source
  frame's values there [T * P, C] (tile layout, `tile_weights`)."""
  pixels, in_image = tile_weights.pixel_layout(height, width, tile_size)
  slot_disp = jnp.concatenate([disp, jnp.zeros_like(disp[:1])])[weights.ids]
  # sum_l w[t, p, l] slot_disp[t, l] (a product and a sum: XLA's CPU
  # einsum with a trailing axis of 2 is ~5x slower)
  flow = sign * jnp.stack(
      [jnp.sum(weights.weights * slot_disp[:, None, :, a], axis=-1)
       for a in range(2)], -1)
  cols = jnp.clip(pixels[..., 0].astype(jnp.int32), 0, width - 1)
  rows = jnp.clip(pixels[..., 1].astype(jnp.int32), 0, height - 1)
  return ((pixels + flow).reshape(-1, 2), in_image.reshape(-1),
          source[rows, cols].reshape(-1, source.shape[-1]))


def tiled_direction_terms(source: Array, target: Array,
                          weights: tile_weights.TileWeights, disp: Array,
                          sign: float, height: int, width: int,
                          tile_size: int) -> dict[str, jax.Array]:
  """`direction_terms` from per-tile weights (`tracking/tile_weights.py`).

  The same terms (equal up to float rounding where no tile overflows):
  the flow gathers each tile's slots, b and H scatter-add back to the N
  Gaussians, and H is summed over each tile's [L, L] slot products
  (from HESSIAN_BLOCK x HESSIAN_BLOCK pixel blocks within the tile when the
  tile divides into them), so its cost is T L^2 instead of N^2 pixels.
  """
  n = disp.shape[0]
  ids, w = weights.ids, weights.weights  # [T, L], [T, P, L]
  where, in_image, values = _tiled_points(source, weights, disp, sign,
                                          height, width, tile_size)
  inside = rendered_flow.inside_image(where, height, width) & in_image
  terms = _residual_terms(target, values, where, inside)
  num_tiles, num_pixels, slots = w.shape
  grad = terms['grad'].reshape(num_tiles, num_pixels, 2)
  slot_grad = jnp.stack([jnp.sum(w * grad[..., a:a + 1], axis=1)
                         for a in range(2)], -1)  # [T, L, 2]
  b = jnp.zeros((n + 1, 2), disp.dtype).at[ids].add(sign * slot_grad)[:n]
  comps = terms['comps'].reshape(num_tiles, num_pixels, 3)
  block = HESSIAN_BLOCK
  if block > 1 and tile_size % block == 0:
    pool = lambda x: x.reshape(num_tiles, tile_size // block, block,
                               tile_size // block, block, x.shape[-1])
    w = jnp.mean(pool(w), axis=(2, 4)).reshape(num_tiles, -1, slots)
    comps = jnp.sum(pool(comps), axis=(2, 4)).reshape(num_tiles, -1, 3)
  slot_prod = jnp.einsum('tblc,tbm->tlmc', w[..., None] * comps[:, :, None],
                         w)  # [T, L, L, 3]
  pair = (ids[:, :, None] * (n + 1) + ids[:, None, :]).reshape(-1)
  prod = jnp.zeros(((n + 1) * (n + 1), 3), disp.dtype).at[pair].add(
      slot_prod.reshape(-1, 3)).reshape(n + 1, n + 1, 3)[:n, :n]
  return {'b': b, 'h': _hessian(jnp.transpose(prod, (0, 2, 1))),
          'loss': terms['loss'], 'count': terms['count']}


def pair_terms(frames: Array, weights: Array, disp: Array, height: int,
               width: int, tile_size: int = 0) -> dict[str, jax.Array]:
  """Both directions of one pair: frames [2, H, W, C], weights [2, P, N]
  (frames t and t + 1; or `TileWeights` with a leading 2 and the
  `tile_size` they were built with), disp [N, 2] -> summed
  `direction_terms`."""
  if tile_size:
    terms = lambda f0, f1, w, sign: tiled_direction_terms(
        f0, f1, w, disp, sign, height, width, tile_size)
  else:
    terms = lambda f0, f1, w, sign: direction_terms(f0, f1, w, disp, sign,
                                                    height, width)
  frame = lambda i: jax.tree.map(lambda x: x[i], weights)
  fwd = terms(frames[0], frames[1], frame(0), 1.)
  bwd = terms(frames[1], frames[0], frame(1), -1.)
  return jax.tree.map(jnp.add, fwd, bwd)


def _order_key(x: Array) -> jax.Array:
  """int32 keys in the order of the float32 values x (finite or inf)."""
  bits = jax.lax.bitcast_convert_type(x.astype(jnp.float32), jnp.int32)
  return jnp.where(bits < 0, bits ^ jnp.int32(0x7fffffff), bits)


def _from_order_key(key: Array) -> jax.Array:
  bits = jnp.where(key < 0, key ^ jnp.int32(0x7fffffff), key)
  return jax.lax.bitcast_convert_type(bits, jnp.float32)


def masked_median(values: Array, mask: Array) -> jax.Array:
  """Median over axis 0 of the values where mask is True, per column.

  Equals `jnp.nanmedian(jnp.where(mask, values, nan), axis=0)` (the mean
  of the two middle values for an even count; nan for a column without
  values) without sorting: each middle order statistic is found by a
  bisection on the float's bits (32 passes of a count over the column),
  as XLA's sort costs ~10 ms for 16384 x 3 values on the CPU.

  Args:
    values: [P, C] finite float32; mask: [P, C] bool.

  Returns:
    [C] float32.
  """
  keys = _order_key(values)
  count = jnp.sum(mask, axis=0, dtype=jnp.int32)  # [C]
  big = jnp.iinfo(jnp.int32).max
  lowest = jnp.min(jnp.where(mask, keys, big), axis=0)
  highest = jnp.max(jnp.where(mask, keys, -big - 1), axis=0)

  safe = jnp.maximum(count, 1)
  # Both middle order statistics (0-based ranks [2, C]) in one bisection.
  rank = jnp.stack([(safe - 1) // 2, safe // 2])

  def body(_, bounds):
    lo, hi = bounds  # [2, C]; each answer lies in [lo, hi]
    mid = (lo >> 1) + (hi >> 1) + (lo & hi & 1)  # floor((lo + hi) / 2)
    below = jnp.sum(mask[None] & (keys[None] <= mid[:, None]), axis=1,
                    dtype=jnp.int32)
    enough = below > rank
    return jnp.where(enough, lo, mid + 1), jnp.where(enough, mid, hi)

  start = (jnp.broadcast_to(lowest, rank.shape),
           jnp.broadcast_to(highest, rank.shape))
  lo, _ = jax.lax.fori_loop(0, 32, body, start)
  middle = _from_order_key(lo)
  median = 0.5 * (middle[0] + middle[1])
  return jnp.where(count > 0, median, jnp.nan)


def pair_gain(frames: Array, weights: Array, disp: Array, height: int,
              width: int, tile_size: int = 0) -> jax.Array:
  """Per-channel gain [C] of frame t + 1 against frame t of one pair.

  The forward flow (frame t's weights, as `pair_terms` takes them) maps
  each pixel p of frame t to p + F(p) in frame t + 1; the gain is
  exp(median of log I_t(p) - log I_{t+1}(p + F(p))) over the pixels mapped
  inside the image with both values above GAIN_FLOOR, so pixels entering
  or leaving the view do not bias it, nor do the pixels the flow still
  misregisters (a minority). 1 for a channel without such pixels; clipped
  to [1/4, 4]; no gradient.
  """
  first = jax.tree.map(lambda x: x[0], weights)
  channels = frames.shape[-1]
  if tile_size:
    where, valid, source = _tiled_points(frames[0], first, disp, 1., height,
                                         width, tile_size)
  else:
    where = flow_loss.pixel_centres(height, width) + first @ disp
    source = frames[0].reshape(-1, channels)
    valid = jnp.ones(where.shape[:1], bool)
  inside = (rendered_flow.inside_image(where, height, width) & valid)[:, None]
  target = rendered_flow.bilinear_sample(frames[1], where)
  usable = inside & (source > GAIN_FLOOR) & (target > GAIN_FLOOR)
  ratio = jnp.log(jnp.maximum(source, GAIN_FLOOR)) - jnp.log(
      jnp.maximum(target, GAIN_FLOOR))
  log_gain = masked_median(ratio, usable)
  gain = jnp.where(jnp.isfinite(log_gain), jnp.exp(log_gain), 1.)
  return jax.lax.stop_gradient(jnp.clip(gain, 0.25, 4.))


def damped_step(b: Array, h: Array) -> jax.Array:
  """Levenberg-Marquardt step [N, 2] from b [N, 2], h [N, 2, N, 2]."""
  n = b.shape[0]
  h = h.reshape(2 * n, 2 * n)
  diag = jnp.diag(h)
  ridge = RIDGE * jnp.mean(diag) + 1e-12
  # H is a sum of outer products (symmetric, positive semi-definite), so
  # the damped matrix is positive definite: Cholesky (half LU's cost).
  factor = jax.scipy.linalg.cho_factor(h + jnp.diag(DAMPING * diag + ridge))
  step = -jax.scipy.linalg.cho_solve(factor, b.reshape(-1)).reshape(n, 2)
  step = jnp.where(jnp.isfinite(step), step, 0.)
  norm = jnp.linalg.norm(step, axis=-1, keepdims=True)
  return step * jnp.minimum(1., MAX_STEP / jnp.maximum(norm, 1e-12))


def map_pairs(fn: Callable[..., Any], *args: Any) -> Any:
  """`jax.vmap(fn)(*args)` over the window's pairs (leading axis), or
  `fn` on the one pair of a 2-frame window: XLA's CPU code for the batched
  gathers and scatters of a vmap of size 1 runs ~1.7x slower."""
  if jax.tree.leaves(args)[0].shape[0] != 1:
    return jax.vmap(fn)(*args)
  out = fn(*jax.tree.map(lambda x: x[0], args))
  return jax.tree.map(lambda x: x[None], out)


def fit_offsets(clip: Array, gaussians: dict[str, Array],
                camera: render.Camera, offsets: Array, *,
                window_means: Callable[[Array], Array], steps: int,
                weights_every: int = 1, factor: int = 1,
                tile_capacity: int = 0, gain: bool = False) -> jax.Array:
  """Gauss-Newton steps on a window's image-plane offsets (traceable).

  Args:
    clip: float32 [k, S_h, S_w, 3], the window at the camera's size.
    gaussians: 'scales', 'quats', 'opacities' of the window.
    camera: the model's camera.
    offsets: [k - 1, N, 2] starting offsets, pixels of the camera.
    window_means: offsets [k - 1, N, 2] -> means [k, N, 3] (the window with
      its later frames shifted, `flow_fit.shift_means`).
    steps: Gauss-Newton steps (static).
    weights_every: recompute the compositing weights every this many steps
      (static, >= 1).
    factor: fit at 1/factor of the camera's size (static; 1 = full).
    tile_capacity: 0: dense weights; L > 0: per-tile weights of L slots
      (static; `tile_capacity`).
    gain: rescale each pair's frame t + 1 by its `pair_gain` under the
      current flow whenever the weights are recomputed (static).

  Returns:
    [k - 1, N, 2] fitted offsets (pixels of the camera).
  """
  level = flow_weights.scaled_camera(camera, factor)
  frames = (flow_weights.downsample_frames(clip, factor) if factor > 1
            else clip)
  pairs = jnp.stack([frames[:-1], frames[1:]], axis=1)  # [k-1, 2, h, w, 3]
  tile_size = TILE_SIZE if tile_capacity else 0
  if tile_size:  # sparse in Gaussians (`tracking/tile_weights.py`)
    frame_weights = lambda means: tile_weights.window_weights(
        means, gaussians, level, tile_size=tile_size, capacity=tile_capacity)
  else:
    frame_weights = lambda means: flow_weights.window_weights(
        means, gaussians, level)
  first = frame_weights(window_means(offsets)[:1])  # frame 0 never moves

  def pair_disp(offsets):
    uv, _ = render.project_points(window_means(offsets), level)
    return uv, uv[1:] - uv[:-1]  # [k - 1, N, 2]

  def pair_weights(weights):
    return jax.tree.map(lambda w: jnp.stack([w[:-1], w[1:]], axis=1),
                        weights)

  def step(pairs, weights, offsets):
    uv, disp = pair_disp(offsets)
    terms = map_pairs(lambda f, w, d: pair_terms(
        f, w, d, level.height, level.width, tile_size),
                      pairs, pair_weights(weights), disp)
    new_disp = disp + map_pairs(damped_step, terms['b'], terms['h'])
    new_uv = uv[:1] + jnp.cumsum(new_disp, axis=0)  # frames 1 .. k - 1
    return offsets + factor * (new_uv - uv[1:])

  def chunk(offsets, num):
    later = frame_weights(window_means(offsets)[1:])
    weights = jax.tree.map(lambda a, b: jnp.concatenate([a, b], axis=0),
                           first, later)
    scaled = pairs
    if gain:
      gains = map_pairs(lambda f, w, d: pair_gain(
          f, w, d, level.height, level.width, tile_size),
                        pairs, pair_weights(weights), pair_disp(offsets)[1])
      scaled = pairs.at[:, 1].multiply(gains[:, None, None, :])
    return jax.lax.fori_loop(0, num, lambda _, o: step(scaled, weights, o),
                             offsets)

  every = max(int(weights_every), 1)
  offsets = jax.lax.fori_loop(0, int(steps) // every,
                              lambda _, o: chunk(o, every), offsets)
  if int(steps) % every:
    offsets = chunk(offsets, int(steps) % every)
  return offsets


@jax.jit
def _max_overlap(means: Array, scales: Array, quats: Array,
                 opacities: Array, camera: render.Camera) -> jax.Array:
  """The most Gaussians reaching one tile, over windows [W] and frames."""
  def window(ms, sc, q, o):
    return jnp.max(jax.vmap(lambda m: tile_weights.overlap_counts(
        m, sc, q, o, camera, tile_size=TILE_SIZE))(ms))
  return jnp.max(jax.vmap(window)(means, scales, quats, opacities))


def tile_capacity(gaussians: dict[str, Array], camera: render.Camera
                  ) -> int:
  """Slots per tile for the fit's per-tile weights, or 0 (dense weights).

  From concrete Gaussians ('means' [W, k, N, 3], 'scales' [W, N, 3],
  'quats' [W, N, 4], 'opacities' [W, N]; or one window without the W
  axis): the most Gaussians that reach one TILE_SIZE tile in any frame,
  plus an eighth and 2 for the fit's moves, rounded up to a power of two
  (so few values compile). 0 when that is more than N / 2, where the
  per-tile form saves little (e.g. 64 Gaussians at 64 x 64). (With
  L = N / 2 it still costs T L^2 against the dense N^2 P / 4: 256
  Gaussians at 128 x 128 with L = 128 fit 1.5x faster than dense.)
  """
  g = {k: jnp.asarray(gaussians[k], jnp.float32)
       for k in ('means', 'scales', 'quats', 'opacities')}
  if g['means'].ndim == 3:
    g = {k: v[None] for k, v in g.items()}
  num = int(g['means'].shape[-2])
  most = int(_max_overlap(g['means'], g['scales'], g['quats'],
                          g['opacities'], camera))
  need = most + most // 8 + 2
  slots = 1 << max(4, (need - 1).bit_length())
  return slots if 2 * slots <= num else 0
