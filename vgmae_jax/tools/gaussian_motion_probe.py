r"""Does a pretrained Video-GMAE move its Gaussians with the content?

The diagnostic behind docs/log/2026-12-24_small_scale_runs.md, "The demo":
on held-out synthetic clips (which carry ground-truth tracks) it compares the
frame-0 -> frame-(k-1) displacement of the projected Gaussian means with the
tracks' displacement,
and reports the per-frame reconstruction PSNR above the mean-colour floor. A
model whose Gaussians follow the camera pan has slope ~1; static Gaussians
have slope 0 (and then the zero-shot tracker cannot beat zero motion).

  python -m vgmae_jax.tools.gaussian_motion_probe --checkpoint=/tmp/tiny \
      [--num_clips=8]
      [--frame_stride=N]   (default: the training clips' stride)

Conventions: pixels of the model's input resolution, (x, y) raster
coordinates (docs/conventions.md).
"""
from typing import Any

from absl import flags
import jax
import jax.numpy as jnp
import numpy as np

from vgmae_jax import cli
from vgmae_jax import render
from vgmae_jax.data import transforms
from vgmae_jax.evals import loading
from vgmae_jax.models import camera_motion
from vgmae_jax.models import vgmae
from vgmae_jax.train import losses


def clip_motion(points: np.ndarray, occluded: np.ndarray) -> np.ndarray:
  """Median ground-truth displacement [2] (x, y) from the first to the last
  frame over the tracks visible in both.

  Args:
    points: float [N, T, 2] track positions (pixels).
    occluded: bool [N, T].
  """
  points, occluded = np.asarray(points), np.asarray(occluded, bool)
  if points.ndim != 3 or points.shape[-1] != 2:
    raise ValueError(f'points: expected [N, T, 2], got {points.shape}')
  if occluded.shape != points.shape[:2]:
    raise ValueError(f'occluded: expected {points.shape[:2]}, got '
                     f'{occluded.shape}')
  ok = ~occluded[:, 0] & ~occluded[:, -1]
  if not np.any(ok):
    return np.full((2,), np.nan)
  return np.median(points[ok, -1] - points[ok, 0], axis=0)


def gaussian_motion(means: jax.Array, opacities: jax.Array,
                    camera: Any) -> np.ndarray:
  """Opacity-weighted mean displacement [2] of the projected means from the
  first to the last frame.

  Args:
    means: float [T, N, 3] world-space means per frame.
    opacities: float [N].
    camera: the model's `render.Camera` (shared, or per-frame: fields [T]).
  """
  if means.ndim != 3 or means.shape[-1] != 3:
    raise ValueError(f'means: expected [T, N, 3], got {means.shape}')
  uv, _ = render.project_frames(means, camera)
  w = opacities / jnp.sum(opacities)
  return np.asarray(jnp.sum(w[:, None] * (uv[-1] - uv[0]), 0))


def camera_share(means: jax.Array, opacities: jax.Array,
                 camera: Any) -> float:
  """How much of the Gaussians' image motion the camera explains.

  Over the Gaussians (opacity-weighted), first to last frame:
  1 - sum w |d - d_cam|^2 / sum w |d|^2, where d is a Gaussian's projected
  displacement and d_cam the one it would have if it stayed at its frame-0
  mean (the camera's motion alone). 1 = all motion is the camera's, 0 = none
  (a shared camera always gives 0); NaN if nothing moves.

  Args:
    means: float [T, N, 3] world-space means per frame.
    opacities: float [N].
    camera: shared or per-frame (fields [T]) `render.Camera`.
  """
  uv, _ = render.project_frames(means, camera)
  static = jnp.broadcast_to(means[:1], means.shape)
  uv_cam, _ = render.project_frames(static, camera)
  d, d_cam = uv[-1] - uv[0], uv_cam[-1] - uv_cam[0]
  w = opacities / jnp.sum(opacities)
  total = float(jnp.sum(w * jnp.sum(d * d, -1)))
  if total <= 0:
    return float('nan')
  return 1.0 - float(jnp.sum(w * jnp.sum((d - d_cam)**2, -1))) / total


def motion_fit(predicted: np.ndarray, target: np.ndarray) -> dict[str, float]:
  """Least-squares slope of predicted on target displacements (through 0)
  and the RMS error, over clips: [C, 2] each; clips with NaN are dropped."""
  predicted, target = np.asarray(predicted), np.asarray(target)
  keep = np.all(np.isfinite(target), -1) & np.all(np.isfinite(predicted), -1)
  predicted, target = predicted[keep], target[keep]
  denom = float(np.sum(target**2))
  return {
      'slope': float(np.sum(predicted * target) / denom) if denom else np.nan,
      'rms_error_px': float(np.sqrt(np.mean(np.sum(
          (predicted - target)**2, -1)))) if len(target) else np.nan,
      'mean_gt_motion_px': float(np.mean(np.linalg.norm(target, axis=-1)))
                           if len(target) else np.nan,
  }


def probe(model: Any, params: Any, config: Any, *, num_clips: int = 8,
          mask_ratios: tuple[float, ...] | None = None,
          frame_stride: int | None = None,
          seed: int = 0) -> dict[str, Any]:
  """Motion fit and per-frame PSNR minus floor on held-out synthetic clips.

  Args:
    model, params, config: from `loading.load_model` (config = pretraining
      config; its `data.synthetic_*` fields define the clips).
    num_clips: eval-split videos (`input_pipeline.create_eval_tracks`,
      generated in memory; frames 0, stride, ..., (num_frames-1) * stride).
    mask_ratios: inference mask ratios to probe (default: 0 and the
      training ratio).
    frame_stride: clip frame stride (default: the training clips',
      `config.data.frame_stride`), so the probed motion is the trained one.
    seed: masking rng.

  Returns:
    {mask_ratio: {'slope', 'rms_error_px', 'mean_gt_motion_px',
    'camera_share' (`camera_share`, mean over clips),
    'psnr_minus_floor_per_frame' [T]}}.
  """
  # TensorFlow (the data pipeline) is only needed here.
  from vgmae_jax.data import input_pipeline  # pylint: disable=g-import-not-at-top
  m = config.model
  t, s = int(m.num_frames), int(m.image_size)
  stride = int(config.data.frame_stride if frame_stride is None
               else frame_stride)
  if stride < 1:
    raise ValueError(f'frame_stride: expected >= 1, got {stride}')
  span = (t - 1) * stride + 1
  if int(config.data.synthetic_num_frames) < span:
    raise ValueError(
        f'config.data.synthetic_num_frames: expected >= (model.num_frames - '
        f'1) * frame_stride + 1 = {span}, got '
        f'{config.data.synthetic_num_frames}')
  clips, targets = [], []
  for ex in input_pipeline.create_eval_tracks(config, num_clips, data_dir=''):
    # Resized to the model size as the training pipeline does; the tracks
    # are in [0, 1] units, so they only need scaling.
    frames = slice(0, span, stride)
    clips.append(transforms.to_float(transforms.resize(ex['video'][frames],
                                                       s)))
    targets.append(clip_motion(ex['points'][:, frames] * s,
                               ex['occluded'][:, frames]))
  clips = jnp.asarray(np.stack(clips))
  floor = np.array([float(losses.mean_color_psnr(c[None])) for c in clips])
  camera = vgmae.make_camera(m)
  if mask_ratios is None:
    mask_ratios = tuple(sorted({0.0, float(m.mask_ratio)}))
  result = {}
  for ratio in mask_ratios:
    out, aux = jax.jit(lambda p, v, r=ratio: model.apply(
        {'params': p}, v, train=False, mask_ratio=r,
        rngs={'masking': jax.random.PRNGKey(seed)}))(params, clips)
    g = aux['gaussians']
    cams = [camera_motion.clip_camera(aux['camera'], c) if 'camera' in aux
            else camera for c in range(num_clips)]
    predicted = np.stack([gaussian_motion(g['means'][c], g['opacities'][c],
                                          cams[c]) for c in range(num_clips)])
    shares = [camera_share(g['means'][c], g['opacities'][c], cams[c])
              for c in range(num_clips)]
    err = jnp.mean((jnp.clip(out['render'], 0, 1) - clips)**2, axis=(2, 3, 4))
    per_frame = np.asarray(-10 * jnp.log10(err)) - floor[:, None]
    result[ratio] = {**motion_fit(predicted, np.stack(targets)),
                     'camera_share': float(np.nanmean(shares)),
                     'psnr_minus_floor_per_frame': per_frame.mean(0)}
  return result


FLAGS = flags.FLAGS


def main(argv):
  del argv  # cli.run rejects extra arguments
  cli.require_path('checkpoint', FLAGS.checkpoint,
                   'training workdir, checkpoint directory or .npz')
  if FLAGS.num_clips < 1:
    raise cli.UsageError(f'--num_clips: expected >= 1, got {FLAGS.num_clips}')
  config, model, params = loading.load_model(FLAGS.checkpoint)
  for ratio, r in probe(model, params, config, num_clips=FLAGS.num_clips,
                        frame_stride=FLAGS.frame_stride).items():
    frames = ' '.join(f'{v:+.2f}' for v in r['psnr_minus_floor_per_frame'])
    print(f'mask {ratio}: motion slope {r["slope"]:.2f} (1 = follows the '
          f'content, 0 = static), rms error {r["rms_error_px"]:.2f} px of '
          f'{r["mean_gt_motion_px"]:.2f} px; camera share of the motion '
          f'{r["camera_share"]:.2f}; PSNR - floor per frame [{frames}] dB')


if __name__ == '__main__':
  flags.DEFINE_string('checkpoint', None, 'training workdir, checkpoint '
                      'directory or .npz (see loading.load_model)')
  flags.DEFINE_integer('num_clips', 8, 'held-out synthetic clips')
  flags.DEFINE_integer('frame_stride', None, 'clip frame stride (default: '
                       "the checkpoint's data.frame_stride)")
  flags.mark_flag_as_required('checkpoint')
  cli.run(main)
