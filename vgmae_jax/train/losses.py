"""Training losses: `LOSSES[model_name](out, aux, batch) -> (loss, metrics)`.

  * 'vgmae': plain MSE between the render and batch['video'] (both [0, 1]),
    mean over every pixel, channel, frame and clip (no SSIM / LPIPS).
    Metrics: 'loss_rgb' (= the loss) and 'psnr', the mean over clips of each
    clip's PSNR (peak 1, from that clip's MSE over all its frames).
    Optional (not in the paper): `loss_pyramid_levels` > 1 (coarse-to-fine
    MSE) and `flow_loss_weight` > 0 (photometric warping loss on the
    rendered flow, `train/flow_loss.py`; metric 'loss_flow').
  * 'pixel_mae': MSE in target space (ImageNet-normalised, optionally
    per-patch normalised patches), mean over the hidden tokens only.
    Metrics: 'loss_pix'.

`mean_color_psnr(video)` is the reconstruction floor the trainer logs as
`psnr_floor`: every clip replaced by its mean colour over all its pixels and
frames, PSNR averaged over clips the same way as 'psnr'.
"""
import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp

from vgmae_jax.models import vgmae
from vgmae_jax.train import flow_loss

Metrics = dict[str, jax.Array]


def psnr_per_clip(pred: jax.Array, target: jax.Array) -> jax.Array:
  """PSNR (dB, peak 1) of each clip, [B], from [B, ...] arrays in [0, 1]."""
  axes = tuple(range(1, target.ndim))
  mse = jnp.mean((pred - target)**2, axis=axes)
  return -10. * jnp.log10(jnp.maximum(mse, 1e-10))


def mean_color_psnr(video: jax.Array) -> jax.Array:
  """Mean PSNR of the per-clip mean-colour image, the reconstruction floor.

  Args:
    video: float [B, T, H, W, 3] in [0, 1].

  Returns:
    scalar float32 dB: mean over clips of PSNR(clip, its mean RGB).
  """
  video = jnp.asarray(video, jnp.float32)
  if video.ndim != 5 or video.shape[-1] != 3:
    raise ValueError(
        f'video: expected [B, T, H, W, 3] in [0, 1], got {video.shape}')
  mean = jnp.mean(video, axis=(1, 2, 3), keepdims=True)
  return jnp.mean(psnr_per_clip(jnp.broadcast_to(mean, video.shape), video))


def avg_pool_frames(video: jax.Array, factor: int) -> jax.Array:
  """[..., H, W, C] -> [..., H / factor, W / factor, C] box average."""
  if factor == 1:
    return video
  *lead, h, w, c = video.shape
  if h % factor or w % factor:
    raise ValueError(f'video: H and W must be divisible by {factor}, got '
                     f'{video.shape}')
  v = video.reshape(*lead, h // factor, factor, w // factor, factor, c)
  return jnp.mean(v, axis=(-4, -2))


def pyramid_mse(render: jax.Array, video: jax.Array, levels: int) -> jax.Array:
  """Mean over pyramid levels l < levels of MSE(pool_2^l(render),
  pool_2^l(video)); levels = 1 is the plain MSE.

  Coarse levels compare box-averaged images, so a Gaussian that is misplaced
  by more than its own size still gets a gradient toward its content
  (coarse-to-fine). Not in the paper (config `model.loss_pyramid_levels`).
  """
  if levels < 1:
    raise ValueError(f'loss_pyramid_levels: expected >= 1, got {levels}')
  total = 0.
  for level in range(levels):
    f = 2**level
    total = total + jnp.mean(
        (avg_pool_frames(render, f) - avg_pool_frames(video, f))**2)
  return total / levels


def vgmae_loss(out: dict[str, jax.Array], aux: dict[str, Any],
               batch: dict[str, Any], *,
               pyramid_levels: int = 1, flow_weight: float = 0.,
               camera: Any = None, motion_weight: float = 0.,
               flow_options: flow_loss.FlowLossOptions = (
                   flow_loss.FlowLossOptions()),
               tile_size: int = 16) -> tuple[jax.Array, Metrics]:
  """MSE(render, video) over all pixels and frames; see module docstring.

  With pyramid_levels > 1 the loss is `pyramid_mse` (the 'loss_rgb' metric
  stays the full-resolution MSE). With flow_weight > 0 (and the model's
  `camera`), `flow_weight * flow_loss.flow_loss(video, aux['gaussians'])`
  is added (metric 'loss_flow'; not in the paper, see `train/flow_loss.py`);
  a model with per-frame cameras (aux['camera']) uses those. With
  motion_weight > 0, `motion_weight * mean |delta-mean|` (world units per
  frame, Charbonnier) is added (metric 'loss_motion'): a prior that lets the
  per-frame camera, not every Gaussian, take the global motion.
  """
  render = out['render']
  video = jnp.asarray(batch['video'], render.dtype)
  if render.shape != video.shape:
    raise ValueError(
        f"batch['video']: expected shape {render.shape} (the render), got "
        f'{video.shape}')
  mse = jnp.mean((render - video)**2)
  loss = (mse if pyramid_levels == 1
          else pyramid_mse(render, video, pyramid_levels))
  metrics = {'loss_rgb': mse,
             'psnr': jnp.mean(psnr_per_clip(render, video))}
  if flow_weight:
    flow = flow_loss.flow_loss(video, aux['gaussians'],
                               aux.get('camera', camera), tile_size=tile_size,
                               options=flow_options)
    loss = loss + flow_weight * flow
    metrics['loss_flow'] = flow
  if motion_weight:
    motion = jnp.mean(flow_loss.charbonnier(aux['delta_means']))
    loss = loss + motion_weight * motion
    metrics['loss_motion'] = motion
  return loss, metrics


def pixel_mae_loss(out: dict[str, jax.Array], aux: dict[str, Any],
                   batch: dict[str, Any]) -> tuple[jax.Array, Metrics]:
  """Patch MSE averaged over hidden tokens (aux['mask'] True) only."""
  del batch
  pred, target = out['pred'], aux['target']
  mask = aux['mask'].astype(pred.dtype)                  # [B, T*L]
  per_token = jnp.mean((pred - target)**2, axis=-1)
  loss = jnp.sum(per_token * mask) / jnp.maximum(jnp.sum(mask), 1.)
  return loss, {'loss_pix': loss}


LOSSES = {
    'vgmae': vgmae_loss,
    'pixel_mae': pixel_mae_loss,
}


def make_loss_fn(model_name: str, model_config: Any) -> Callable:
  """LOSSES[model_name] with its config options bound (vgmae:
  `model_config.loss_pyramid_levels`, `flow_loss_weight`, its options and
  `gaussian_motion_weight`)."""
  if model_name not in LOSSES:
    raise ValueError(f'model_name: expected one of {sorted(LOSSES)}, got '
                     f'{model_name!r}')
  if model_name == 'vgmae':
    levels = int(model_config.loss_pyramid_levels)
    if levels < 1:
      raise ValueError('config.model.loss_pyramid_levels: expected >= 1, got '
                       f'{levels}')
    weight = float(model_config.flow_loss_weight)
    if not weight >= 0.:
      raise ValueError('config.model.flow_loss_weight: expected >= 0, got '
                       f'{weight}')
    if weight and int(model_config.num_frames) < 2:
      raise ValueError('config.model.flow_loss_weight > 0 needs '
                       'model.num_frames >= 2, got '
                       f'{model_config.num_frames}')
    camera = vgmae.make_camera(model_config) if weight else None
    motion_weight = float(model_config.gaussian_motion_weight)
    if not motion_weight >= 0.:
      raise ValueError('config.model.gaussian_motion_weight: expected >= 0, '
                       f'got {motion_weight}')
    return functools.partial(
        vgmae_loss, pyramid_levels=levels, flow_weight=weight, camera=camera,
        motion_weight=motion_weight,
        flow_options=flow_loss.options_from_config(model_config),
        tile_size=int(model_config.render_tile_size))
  return LOSSES[model_name]
