"""Photometric warping loss on the rendered one-step flow (not in the paper).

The zero-shot tracker (`tracking/zero_shot.py`) moves a point by the flow
F^t(p) = sum_i w_i^t(p) d_i^t rendered from the Gaussians' projected
displacements d_i^t = x_i^{t+1} - x_i^t with frame t's Gaussians. The
paper trains the Gaussians' motion only through the reconstruction MSE. At a
small Gaussian budget (the tiny model's 64 Gaussians at 64x64) that MSE does
not prefer the true motion: per-window test-time fits of the displacements
lower frame t + 1's MSE below frame t's own reconstruction error while
tracking worse, and the true motion scores no lower MSE than the model's
(docs/log/2026-12-24_motion_fit.md). The input frames
themselves say where content moves (brightness constancy, as unsupervised
optical flow is trained), so this loss scores the rendered flow directly:

  L_flow = mean over t, p inside, channels of
           rho(I_{t+1}(p + F_fwd^t(p)) - I_t(p))        (forward)
         + rho(I_t(p + F_bwd^{t+1}(p)) - I_{t+1}(p))     (backward)

averaged over both directions, with the Charbonnier penalty
rho(x) = sqrt(x^2 + eps^2) - eps and I(q) bilinear in the pixel centres.
Pixels whose target p + F lies outside the image are left out. F_bwd^{t+1}
is rendered with frame t + 1's Gaussians and displacements x^t - x^{t+1}, as
the tracker's backward pass uses it. The geometry that weights the render
(means, scales, rotations, opacities of the rendering frame) is held fixed
(stop_gradient): the loss moves the displacements, not the Gaussians' shapes.
It uses only the input video (no labels): config `model.flow_loss_weight`.

Options for real footage (`FlowLossOptions`; the self-supervised optical-flow
literature's choices: UnFlow's forward-backward check, UFlow / SMURF's
census loss; defaults = the plain loss above):

* `occlusion_mask`: a pixel p of frame t whose forward flow is not undone by
  the backward flow where it lands,
      |F_fwd(p) + F_bwd(p + F_fwd(p))|^2 >= OCC_ALPHA1 (|F_fwd(p)|^2 +
      |F_bwd(p + F_fwd(p))|^2) + OCC_ALPHA2   (pixels^2),
  is taken as occluded in frame t + 1 (covered, or out of view) and left out
  of that direction's term (and symmetrically for the backward direction).
  The mask is held fixed (stop_gradient). An occluder entering the frame
  then no longer pulls the background's flow towards itself.
* `photometric = 'census'`: the error is the soft ternary census distance
  of CENSUS_RADIUS-neighbourhoods (each neighbour's intensity difference to
  the centre, d / sqrt(0.81 + d^2) on the 0..255 grey scale; distance
  sum_k s_k^2 / (0.1 + s_k^2) over the (2r + 1)^2 - 1 neighbours, penalty
  (dist + 0.01)^0.4), which depends on local intensity ORDER, not on the
  intensities: a global gain or offset leaves it nearly unchanged (a
  lighting change does not move its optimum). Pixels within r of the border
  of either image are left out. 'charbonnier' (default) is the plain error
  above.

Coordinates: raster pixels of the model's image, pixel (row i, col j) has
its centre at (j + 0.5, i + 0.5) (docs/conventions.md).
"""
import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from vgmae_jax import render
from vgmae_jax.render import rendered_flow

CHARBONNIER_EPS = 1e-3
# Forward-backward occlusion test (UnFlow): relative and absolute slack.
OCC_ALPHA1 = 0.01
OCC_ALPHA2 = 0.5
CENSUS_RADIUS = 3
PHOTOMETRIC = ('charbonnier', 'census')


@dataclasses.dataclass(frozen=True)
class FlowLossOptions:
  """Static options of the warping loss (module docstring); the defaults
  are the plain loss."""
  photometric: str = 'charbonnier'
  occlusion_mask: bool = False
  normalize_flow: bool = False  # F / alpha (render_displacements)

  def __post_init__(self):
    if self.photometric not in PHOTOMETRIC:
      raise ValueError(f'photometric (flow loss): expected one of '
                       f'{PHOTOMETRIC}, got {self.photometric!r}')


def options_from_config(model_config: Any) -> FlowLossOptions:
  """`FlowLossOptions` from `model.flow_photometric`,
  `model.flow_occlusion_mask` and `model.flow_normalize`
  (configs/pretrain.py)."""
  return FlowLossOptions(photometric=str(model_config.flow_photometric),
                         occlusion_mask=bool(model_config.flow_occlusion_mask),
                         normalize_flow=bool(model_config.flow_normalize))


def charbonnier(x: jax.Array, eps: float = CHARBONNIER_EPS) -> jax.Array:
  """sqrt(x^2 + eps^2) - eps, elementwise (0 at 0, ~|x| for |x| >> eps)."""
  return jnp.sqrt(x * x + eps * eps) - eps


def pixel_centres(height: int, width: int) -> jax.Array:
  """[H * W, 2] (x, y) raster centres, row-major."""
  ys, xs = jnp.meshgrid(jnp.arange(height, dtype=jnp.float32) + 0.5,
                        jnp.arange(width, dtype=jnp.float32) + 0.5,
                        indexing='ij')
  return jnp.stack([xs.ravel(), ys.ravel()], axis=-1)


def census_transform(image: jax.Array, radius: int = CENSUS_RADIUS
                     ) -> jax.Array:
  """Soft ternary census [H, W, (2r+1)^2 - 1] of an RGB image [H, W, 3] in
  [0, 1]: per neighbour offset, d / sqrt(0.81 + d^2) with d the grey-level
  difference (0..255 scale) of the neighbour to the centre (edge-padded)."""
  grey = 255. * jnp.mean(image, axis=-1)
  height, width = grey.shape
  padded = jnp.pad(grey, radius, mode='edge')
  diffs = []
  for dy in range(-radius, radius + 1):
    for dx in range(-radius, radius + 1):
      if dx == 0 and dy == 0:
        continue
      shifted = padded[radius + dy:radius + dy + height,
                       radius + dx:radius + dx + width]
      diffs.append(shifted - grey)
  d = jnp.stack(diffs, axis=-1)
  return d / jnp.sqrt(0.81 + d * d)


def census_error(a: jax.Array, b: jax.Array) -> jax.Array:
  """Per-pixel census penalty [...] of two census transforms [..., K]."""
  sq = (a - b)**2
  dist = jnp.sum(sq / (0.1 + sq), axis=-1)
  return (dist + 0.01)**0.4


def border_mask(height: int, width: int, radius: int) -> jax.Array:
  """[H * W] bool, True at least `radius` pixels from the border."""
  ys, xs = jnp.meshgrid(jnp.arange(height), jnp.arange(width), indexing='ij')
  ok = ((xs >= radius) & (xs < width - radius) & (ys >= radius) &
        (ys < height - radius))
  return ok.ravel()


def forward_backward_visible(flow: jax.Array, flow_back: jax.Array,
                             pixels: jax.Array) -> jax.Array:
  """[H * W] bool: flow [H, W, 2] at p is undone by flow_back [H, W, 2] at
  p + flow(p) (module docstring, `occlusion_mask`); held fixed."""
  f = flow.reshape(-1, 2)
  b = rendered_flow.bilinear_sample(flow_back, pixels + f)
  mismatch = jnp.sum((f + b)**2, axis=-1)
  bound = OCC_ALPHA1 * (jnp.sum(f * f, -1) + jnp.sum(b * b, -1)) + OCC_ALPHA2
  return jax.lax.stop_gradient(mismatch < bound)


def warp_error(source: jax.Array, target_frame: jax.Array, flow: jax.Array,
               pixels: jax.Array, *, flow_back: jax.Array | None = None,
               options: FlowLossOptions = FlowLossOptions()
               ) -> tuple[jax.Array, jax.Array]:
  """Summed photometric error of target_frame(p + flow(p)) vs source(p).

  Args:
    source, target_frame: [H, W, 3] frames in [0, 1].
    flow: [H, W, 2] flow from source to target, pixels.
    pixels: [H * W, 2] raster centres (`pixel_centres`).
    flow_back: [H, W, 2] flow from target to source (needed for
      `options.occlusion_mask`).
    options: photometric term and occlusion mask.

  Returns:
    (sum over counted pixels (and channels for 'charbonnier'), the number
    of counted pixel-channels): pixels whose target lies outside the image,
    and with the options occluded or border pixels, are not counted.
  """
  height, width, channels = source.shape
  where = pixels + flow.reshape(-1, 2)
  keep = rendered_flow.inside_image(where, height, width)
  if options.occlusion_mask:
    if flow_back is None:
      raise ValueError('flow_back: the occlusion mask needs the backward '
                       'flow [H, W, 2], got None')
    keep = keep & forward_backward_visible(flow, flow_back, pixels)
  if options.photometric == 'census':
    warped = rendered_flow.bilinear_sample(target_frame, where).reshape(
        height, width, channels)
    err = census_error(census_transform(warped),
                       census_transform(source)).reshape(-1)
    keep = keep & border_mask(height, width, CENSUS_RADIUS)
    err = jnp.where(keep, err, 0.)
    return jnp.sum(err), jnp.sum(keep.astype(jnp.float32))
  warped = rendered_flow.bilinear_sample(target_frame, where)
  err = charbonnier(warped - source.reshape(-1, channels))
  err = jnp.where(keep[:, None], err, 0.)
  return jnp.sum(err), jnp.sum(keep.astype(jnp.float32)) * channels


def clip_flow_loss(video: jax.Array, gaussians: dict[str, jax.Array],
                   camera: render.Camera, *, tile_size: int = 16,
                   options: FlowLossOptions = FlowLossOptions()
                   ) -> jax.Array:
  """L_flow of one clip (module docstring).

  Args:
    video: float [T, H, W, 3] in [0, 1], the model's input frames
      (H, W = the camera's size), T >= 2.
    gaussians: {'means' [T, N, 3], 'scales' [N, 3], 'quats' [N, 4],
      'opacities' [N]} (docs/conventions.md layout without the batch axis).
    camera: the model's camera: shared, or per-frame (fields [T]; frame t's
      Gaussians are projected and rendered with frame t's camera).
    tile_size: renderer tile edge (performance only).
    options: `FlowLossOptions` (default: the plain Charbonnier loss).

  Returns:
    scalar float32: mean error per counted pixel (and channel, for
    'charbonnier') over both directions and all T - 1 frame pairs.
  """
  means = gaussians['means']
  if video.shape[0] != means.shape[0] or video.shape[0] < 2:
    raise ValueError(f'video: expected [T, H, W, 3] with T = '
                     f'{means.shape[0]} >= 2 frames (the Gaussians), got '
                     f'{video.shape}')
  uv, _ = render.project_frames(means, camera)  # [T, N, 2]
  d_fwd, d_bwd = rendered_flow.displacements(uv)
  geometry = jax.lax.stop_gradient(
      (means, gaussians['scales'], gaussians['quats'], gaussians['opacities']))
  flows = rendered_flow.render_displacements(
      *geometry, d_fwd, d_bwd, camera, tile_size=tile_size,
      normalize=options.normalize_flow)  # [T, H, W, 4]
  return warp_loss(video, flows, options=options)


def warp_loss(video: jax.Array, flows: jax.Array, *,
              options: FlowLossOptions = FlowLossOptions()) -> jax.Array:
  """L_flow of one clip from its flow fields (the second half of
  `clip_flow_loss`, for callers that render the flow another way).

  Args:
    video: float [T, H, W, 3] in [0, 1], T >= 2.
    flows: float [T, H, W, 4] pixels: channels 0-1 F_fwd^t, 2-3 F_bwd^t
      (`rendered_flow.render_displacements` layout).
    options: photometric term and occlusion mask (`options.normalize_flow`
      is the caller's: it shapes how `flows` were rendered).

  Returns:
    scalar float32, as `clip_flow_loss`.
  """
  pixels = pixel_centres(video.shape[1], video.shape[2])

  def pair(args):
    i0, i1, fwd, bwd = args  # frames t, t + 1; F_fwd^t, F_bwd^{t+1}
    e_f, n_f = warp_error(i0, i1, fwd, pixels, flow_back=bwd,
                          options=options)
    e_b, n_b = warp_error(i1, i0, bwd, pixels, flow_back=fwd,
                          options=options)
    return e_f + e_b, n_f + n_b

  errors, counts = jax.lax.map(
      pair, (video[:-1], video[1:], flows[:-1, ..., :2], flows[1:, ..., 2:]))
  return jnp.sum(errors) / jnp.maximum(jnp.sum(counts), 1.)


def flow_loss(video: jax.Array, gaussians: dict[str, Any],
              camera: render.Camera, *, tile_size: int = 16,
              options: FlowLossOptions = FlowLossOptions()) -> jax.Array:
  """Mean `clip_flow_loss` over a batch: video [B, T, H, W, 3], gaussians
  in the docs/conventions.md layout ('means' [B, T, N, 3], 'scales'
  [B, N, 3], ...), camera shared or per-frame per clip (fields [B, T])."""
  keys = ('means', 'scales', 'quats', 'opacities')
  cam_axis = 0 if render.is_per_frame(camera) else None
  per_clip = jax.vmap(
      lambda v, g, c: clip_flow_loss(v, g, c, tile_size=tile_size,
                                     options=options),
      in_axes=(0, 0, cam_axis))
  return jnp.mean(per_clip(video, {k: gaussians[k] for k in keys}, camera))
