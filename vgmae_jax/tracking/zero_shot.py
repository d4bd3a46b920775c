"""Zero-shot point tracking from predicted 3-D Gaussian trajectories.

Implements section 4 of the paper ("Zero-shot Point Tracking"). Given the
integrated per-frame means of one window of Gaussians, and the camera the
model renders with:

1. Project the means: x_i^t = Pi(K [R|t], mu_i^t), pixels (with per-frame
   cameras, frame t's K [R|t]: `models/camera_motion.py`).
2. Per-Gaussian one-step displacement d_i^t = x_i^{t+1} - x_i^t.
3. Render d^t as a 2-channel colour with frame t's Gaussians over a BLACK
   background: F^t(u) = sum_i w_i^t(u) d_i^t, where w_i = alpha_i T_i are the
   compositing weights. The render is used as is (the authors' code multiplies
   it by alpha once more; the paper does not, and we follow the paper).
   F^t(p) at a sub-pixel point p is bilinear in the four nearest pixel centres.
4. Anchors: the top-k Gaussians by compositing weight w_i(p) at the query
   point in the query frame, chosen once per query. Gaussians with zero
   weight there are never anchors (where fewer than k Gaussians contribute,
   the set is smaller), so a sparse scene cannot pick arbitrary far-away
   Gaussians that later lend the point their mass.
5. Per frame t, at the current position p^t:
     omega^t = sum_{i in S} w_i^t(p^t)             (anchor mass)
     visible^t = omega^t >= tau_vis and p^t inside the image
     pi_i = w_i^t(p^t) / (omega^t + eps)           (i in S)
     a^t = p^t + F^t(p^t)                          (flow advection)
     s^{t+1} = sum_{i in S} pi_i (x_i^t + d_i^t)   (anchor proposal)
     p^{t+1} = (1 - beta) a^t + beta s^{t+1}   if omega^t >= tau_vis
             = s^{t+1}                         otherwise.
   Edge case: when omega^t < MIN_ANCHOR_MASS the proposal is undefined (its
   normalised weights are 0 / 0; a literal implementation jumps to the image
   origin). Then a visible point (possible only for tau_vis ~ 0) moves to the
   advected position a^t, and an occluded one keeps its last position p^t:
   its anchors are hidden completely (e.g. behind an opaque occluder, where
   the renderer's transmittance stop zeroes their weights), so the flow at
   p^t is the occluder's motion, not the point's.

Coordinates follow `docs/conventions.md`: query points are (t, y, x) with
(x, y) in raster pixels (pixel (row i, col j) has its centre at (j + 0.5,
i + 0.5)); tracks are (x, y) in the same pixels; the image spans
[0, W] x [0, H].

Queries may lie on any frame. Each query is tracked forwards from its query
frame to T - 1 with the displacements x^{t+1} - x^t, and backwards to frame 0
on the reversed sequence, i.e. with displacements x^{t-1} - x^t and frame t's
weights. The anchors are the same set in both directions. At the query frame
the track is the query point itself, and its visibility is the same mass test
(omega >= tau_vis at the query point, inside the image).

Implementation notes (see `docs/tracking.md`): the flow fields of both
directions are one 4-channel render per frame (`render/rendered_flow.py`;
[T, H, W, 4] in total); the compositing weights are evaluated only at the Q
current track positions via `render.contribution_weights` ([Q, N] per frame,
never [H, W, N]); frames are a `lax.scan`, queries are vectorised.
"""

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vgmae_jax import render
from vgmae_jax.render import rendered_flow

Array = Any

# Guards the paper's division pi = w / (omega + eps). The zero-mass case is
# handled explicitly (see MIN_ANCHOR_MASS), so eps only has to avoid 0 / 0; a
# tiny value keeps the normalised weights summing to 1 (a larger eps would
# pull every proposal towards the image origin by eps / omega).
EPS = 1e-12
# Below this anchor mass the anchor proposal is treated as undefined and the
# advected position is used instead (the renderer skips alphas < 1/255, so a
# real contribution is at least ~4e-7 times a bilinear factor).
MIN_ANCHOR_MASS = 1e-6
FLOW_SOURCES = ('render', 'weights')
# The paper's tracker settings (section 4), the one home of these defaults:
# anchors per query, visibility threshold, and the occlusion weight's beta.
TOP_K = 8
TAU_VIS = 0.5
BETA = 0.3


def _track_one_direction(weights_fn, flow_fn, next_uv, next_valid, query_t,
                         query_xy, tau_vis, beta, *, top_k, num_frames,
                         height, width, forward):
  """Runs the update rule over all frames in one direction.

  Frames before the query frame (in the direction of travel) leave the state
  untouched, so one fixed-length scan serves queries on any frame.

  Returns:
    tracks [Q, T, 2], visible [Q, T] (valid only on the travelled side,
    including the query frame).
  """
  num_queries = query_xy.shape[0]
  num_gaussians = next_uv.shape[1]
  frames = jnp.arange(num_frames)
  if not forward:
    frames = frames[::-1]

  def step(carry, t):
    pos, anchors, anchor_ok = carry
    active = (t >= query_t) if forward else (t <= query_t)
    # Frames no query has reached yet cost nothing (e.g. the whole backward
    # scan when every query is on frame 0).
    weights = jax.lax.cond(
        jnp.any(active), lambda: weights_fn(t, pos),
        lambda: jnp.zeros((num_queries, num_gaussians), pos.dtype))  # [Q, N]
    at_query = t == query_t
    top_w, new_anchors = jax.lax.top_k(weights, top_k)
    anchors = jnp.where(at_query[:, None], new_anchors, anchors)
    # Only Gaussians that contribute at the query point are anchors.
    anchor_ok = jnp.where(at_query[:, None], top_w > 0, anchor_ok)
    anchor_w = jnp.where(
        anchor_ok, jnp.take_along_axis(weights, anchors, axis=1), 0.0)
    mass = jnp.sum(anchor_w, axis=1)
    visible_mass = mass >= tau_vis
    advected = pos + flow_fn(t, pos, weights)
    # Anchors whose mean is behind the camera next frame have no position.
    anchor_next = next_uv[t][anchors]  # [Q, k, 2]
    anchor_w_ok = jnp.where(next_valid[t][anchors], anchor_w, 0.0)
    mass_ok = jnp.sum(anchor_w_ok, axis=1)
    pi = anchor_w_ok / (mass_ok + EPS)[:, None]
    proposal = jnp.sum(pi[..., None] * anchor_next, axis=1)
    defined = (mass_ok >= MIN_ANCHOR_MASS)[:, None]
    blended = (1.0 - beta) * advected + beta * jnp.where(defined, proposal,
                                                         advected)
    hidden = jnp.where(defined, proposal, pos)
    new_pos = jnp.where(visible_mass[:, None], blended, hidden)
    new_pos = jnp.where(active[:, None], new_pos, pos)
    visible = visible_mass & rendered_flow.inside_image(pos, height, width)
    return (new_pos, anchors, anchor_ok), (pos, visible)

  init = (query_xy, jnp.zeros((num_queries, top_k), jnp.int32),
          jnp.zeros((num_queries, top_k), bool))
  _, (tracks, visible) = jax.lax.scan(step, init, frames)
  if not forward:
    tracks, visible = tracks[::-1], visible[::-1]
  return jnp.swapaxes(tracks, 0, 1), jnp.swapaxes(visible, 0, 1)


@functools.partial(jax.jit, static_argnames=('top_k', 'flow_source',
                                             'flow_normalize'))
def _track_zero_shot(means, scales, quats, opacities, camera, query_points,
                     tau_vis, beta, *, top_k, flow_source,
                     flow_normalize=False):
  """Jitted core of `track_zero_shot` (inputs already validated)."""
  num_frames = means.shape[0]
  height, width = camera.height, camera.width
  uv, depth = render.project_frames(means, camera)  # [T, N, 2], [T, N]
  d_fwd, d_bwd = rendered_flow.displacements(uv)
  valid = depth >= render.camera.NEAR_PLANE
  next_valid_fwd = jnp.concatenate([valid[1:], valid[-1:]], axis=0)
  next_valid_bwd = jnp.concatenate([valid[:1], valid[:-1]], axis=0)
  query_t = jnp.round(query_points[:, 0]).astype(jnp.int32)
  query_xy = query_points[:, ::-1][:, :2]  # (t, y, x) -> (x, y)

  def weights_fn(t, pos):
    return render.contribution_weights(means[t], scales, quats, opacities,
                                       render.frame_camera(camera, t), pos)

  if flow_source == 'render':
    flows = rendered_flow.flow_fields(means, scales, quats, opacities, camera,
                             normalize=flow_normalize)
    sample = rendered_flow.bilinear_sample
    flow_fwd = lambda t, pos, w: sample(flows[t, ..., :2], pos)
    flow_bwd = lambda t, pos, w: sample(flows[t, ..., 2:], pos)
  else:  # 'weights': F^t(p) = sum_i w_i^t(p) d_i^t, no dense render.
    def scale(w):
      if not flow_normalize:
        return w
      return w / jnp.maximum(jnp.sum(w, -1, keepdims=True),
                             rendered_flow.NORMALIZE_MIN_ALPHA)
    flow_fwd = lambda t, pos, w: scale(w) @ d_fwd[t]
    flow_bwd = lambda t, pos, w: scale(w) @ d_bwd[t]

  common = dict(top_k=top_k, num_frames=num_frames, height=height,
                width=width)
  tracks_f, vis_f = _track_one_direction(
      weights_fn, flow_fwd, uv + d_fwd, next_valid_fwd, query_t, query_xy,
      tau_vis, beta, forward=True, **common)
  tracks_b, vis_b = _track_one_direction(
      weights_fn, flow_bwd, uv + d_bwd, next_valid_bwd, query_t, query_xy,
      tau_vis, beta, forward=False, **common)
  after = (jnp.arange(num_frames)[None, :] >= query_t[:, None])
  tracks = jnp.where(after[..., None], tracks_f, tracks_b)
  visible = jnp.where(after, vis_f, vis_b)
  return tracks, ~visible


def _check_shape(name, array, expected, what):
  """Raises ValueError unless `array.shape` matches `expected` (None = any)."""
  shape = tuple(np.shape(array))
  ok = len(shape) == len(expected) and all(
      e is None or e == s for e, s in zip(expected, shape))
  if not ok:
    raise ValueError(f'{name} must have shape {what}, got {shape}')


def _check_arrays(means, scales, quats, opacities, camera, query_points):
  """Raises ValueError on malformed `track_zero_shot` arrays; returns
  (T, N)."""
  _check_shape('means', means, (None, None, 3), '[T, N, 3]')
  num_frames, num_gaussians = np.shape(means)[:2]
  if num_frames < 1 or num_gaussians < 1:
    raise ValueError(f'means must have T >= 1 frames and N >= 1 Gaussians, '
                     f'got shape {np.shape(means)}')
  _check_shape('scales', scales, (num_gaussians, 3), f'[N, 3] = '
               f'[{num_gaussians}, 3]')
  _check_shape('quats', quats, (num_gaussians, 4), f'[N, 4] = '
               f'[{num_gaussians}, 4]')
  _check_shape('opacities', opacities, (num_gaussians,), f'[N] = '
               f'[{num_gaussians}]')
  _check_shape('query_points', query_points, (None, 3), '[Q, 3] (t, y, x)')
  if not isinstance(camera, render.Camera):
    raise ValueError(f'camera must be a render.Camera, got {type(camera)}')
  if render.is_per_frame(camera) and np.shape(camera.fx) != (num_frames,):
    raise ValueError(f'camera: a per-frame camera needs fields with a leading '
                     f'axis of T = {num_frames} (means), got fx of shape '
                     f'{np.shape(camera.fx)}')
  return num_frames, num_gaussians


def _check_query_frames(query_points, num_frames):
  """Raises ValueError unless every query frame rounds into [0, T - 1]."""
  if not isinstance(query_points, jax.core.Tracer):
    frames = np.round(np.asarray(query_points, np.float64)[:, 0])
    if frames.size and (frames.min() < 0 or frames.max() > num_frames - 1):
      raise ValueError(f'query_points[:, 0] (frame index t) must round into '
                       f'[0, {num_frames - 1}], got range '
                       f'[{frames.min()}, {frames.max()}]')


def _check_settings(num_gaussians, top_k, tau_vis, beta, flow_source):
  """Raises ValueError on out-of-range `track_zero_shot` settings (traced
  tau_vis / beta are not checked)."""
  if not 1 <= int(top_k) <= num_gaussians:
    raise ValueError(f'top_k must be in [1, N] = [1, {num_gaussians}], got '
                     f'{top_k}')
  if flow_source not in FLOW_SOURCES:
    raise ValueError(f'flow_source must be one of {FLOW_SOURCES}, got '
                     f'{flow_source!r}')
  if not isinstance(tau_vis, jax.core.Tracer) and not float(tau_vis) >= 0:
    raise ValueError(f'tau_vis must be >= 0, got {tau_vis}')
  if not isinstance(beta, jax.core.Tracer) and not 0 <= float(beta) <= 1:
    raise ValueError(f'beta must be in [0, 1], got {beta}')
  if (int(top_k) >= num_gaussians and not isinstance(tau_vis, jax.core.Tracer)
      and float(tau_vis) == 0.0 and not isinstance(beta, jax.core.Tracer)
      and float(beta) != 0.0):
    # The paper: "setting k = n and tau_vis = 0 recovers a pure flow-based
    # update that ignores occlusions". Under its update rule that holds only
    # with beta = 0 (the anchor term stays otherwise), so the mode is asked
    # for explicitly instead of silently changing beta.
    raise ValueError(
        f'top_k = N = {num_gaussians} with tau_vis = 0 is the pure '
        f'flow-advection mode, which needs beta = 0; got beta = {beta} '
        '(pass beta=0, or tau_vis > 0 / top_k < N for the anchor update)')


def track_zero_shot(means: Array,
                    scales: Array,
                    quats: Array,
                    opacities: Array,
                    camera: render.Camera,
                    query_points: Array,
                    *,
                    top_k: int = TOP_K,
                    tau_vis: float = TAU_VIS,
                    beta: float = BETA,
                    flow_source: str = 'render',
                    flow_normalize: bool = False) -> tuple[Array, Array]:
  """Tracks query points through one window of predicted Gaussians.

  Args:
    means: [T, N, 3] float, integrated world-space means of every frame.
    scales: [N, 3] float, frame-0 scales (world units; they stay fixed).
    quats: [N, 4] float, frame-0 rotations (w, x, y, z).
    opacities: [N] float in [0, 1].
    camera: the camera the model renders with (`models.vgmae.make_camera`),
      or per-frame cameras (fields with a leading axis of T; a Gaussian's
      image motion is then its projection under frame t + 1's camera minus
      its projection under frame t's); its height and width define the
      image the tracks live in.
    query_points: [Q, 3] float (t, y, x); t is a frame index in [0, T)
      (rounded half to even, as TAP-Vid does), (x, y) raster pixels of the
      camera image.
    top_k: number of anchor Gaussians per query, 1 <= top_k <= N.
    tau_vis: anchor-mass threshold for visibility (>= 0).
    beta: blend of the anchor proposal into flow advection, in [0, 1].
      top_k = N, tau_vis = 0, beta = 0 is the paper's pure flow-advection
      mode; top_k = N and tau_vis = 0 with beta != 0 raises ValueError
      (the paper's reduction needs beta = 0; nothing is changed silently).
    flow_source: 'render' (the paper: bilinear sample of the rendered flow
      field) or 'weights' (F(p) = sum_i w_i(p) d_i from the compositing
      weights at p: the same quantity without the dense render, see
      `docs/tracking.md`).
    flow_normalize: False (the paper): F(p) = sum_i w_i(p) d_i; True:
      divided by sum_i w_i(p) (`rendered_flow.render_displacements`),
      for models trained with `model.flow_normalize`.

  Returns:
    tracks: [Q, T, 2] float32 (x, y) raster pixels; at the query frame the
      query point itself.
    occluded: [Q, T] bool, True where the anchor mass is below tau_vis or the
      track lies outside the image.

  Raises:
    ValueError: on malformed shapes or out-of-range arguments.
  """
  num_frames, num_gaussians = _check_arrays(means, scales, quats, opacities,
                                            camera, query_points)
  _check_settings(num_gaussians, top_k, tau_vis, beta, flow_source)
  _check_query_frames(query_points, num_frames)
  num_queries = np.shape(query_points)[0]
  if num_queries == 0:
    return (jnp.zeros((0, num_frames, 2), jnp.float32),
            jnp.zeros((0, num_frames), bool))
  args = _core_args(means, scales, quats, opacities, camera, query_points,
                    tau_vis, beta)
  return _track_zero_shot(*args, top_k=int(top_k), flow_source=flow_source,
                          flow_normalize=bool(flow_normalize))


def _core_args(means, scales, quats, opacities, camera, query_points,
               tau_vis, beta):
  """The positional arguments of `_track_zero_shot`, as float32 arrays."""
  return (jnp.asarray(means, jnp.float32), jnp.asarray(scales, jnp.float32),
          jnp.asarray(quats, jnp.float32),
          jnp.asarray(opacities, jnp.float32), camera,
          jnp.asarray(query_points, jnp.float32),
          jnp.asarray(tau_vis, jnp.float32), jnp.asarray(beta, jnp.float32))


def lower_track_zero_shot(means: Array, scales: Array, quats: Array,
                          opacities: Array, camera: render.Camera,
                          query_points: Array, *, top_k: int = TOP_K,
                          tau_vis: float = TAU_VIS, beta: float = BETA,
                          flow_source: str = 'render') -> jax.stages.Lowered:
  """The jitted computation `track_zero_shot` runs, lowered, not run.

  For inspecting it (`.compile().memory_analysis()`, `.as_text()`), e.g.
  in `benchmarks/bench_tracking.py`. Arguments as `track_zero_shot`
  (not validated here: check them with a `track_zero_shot` call).
  """
  args = _core_args(means, scales, quats, opacities, camera, query_points,
                    tau_vis, beta)
  return _track_zero_shot.lower(*args, top_k=int(top_k),
                                flow_source=flow_source)
