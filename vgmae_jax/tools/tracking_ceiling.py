r"""What limits zero-shot tracking: the model's motion, or the tracker?

On the real-photo videos (`data/photo_scenes.py`) the scene is known
exactly, so every Gaussian can be given its TRUE motion: the material point
under the projected frame-s mean of a window starting at frame s (the
visible layer there: a sprite or the background photo) is moved by the
scene's forward warps, and the Gaussian's later means in that window are
set so that they project onto it (same depth; Gaussians whose centre lies
outside the image keep their predicted motion). The chained zero-shot
tracker then runs unchanged on these "oracle" Gaussians. Four trackers per
tracker setting, under the standard TAP-Vid protocol at 256x256:

* zero_motion: every point stays at its query;
* model: the checkpoint's predicted Gaussians (what `evaluate` scores);
* oracle: the model's Gaussians (positions, sizes, opacities) with true
  per-Gaussian motion: the ceiling of this representation and tracker;
* oracle_global: every Gaussian moved by the median true motion of the
  background: how far global camera motion alone would go;
* with --fit_steps=N also 'model + flow fit' and 'model + render fit': the
  model's Gaussians with their displacements refitted to each window's
  frames (`tracking.flow_fit`) under the warping loss of the rendered flow
  or under the reconstruction MSE (the paper's training loss). A second
  table gives the later frames' reconstruction MSE of every set of
  Gaussians beside frame 0's own: what the training loss prefers.

  python -m vgmae_jax.tools.tracking_ceiling --checkpoint=pretrained/tiny_2frame.npz \
      [--split=validation] [--num_videos=8] [--query_mode=first] \
      [--betas=0.3,0.0] [--fit_steps=40]

Conventions: query points (t, y, x) and tracks (x, y) in raster pixels of
the 256x256 frames (pixel centres at +0.5, docs/conventions.md); the photo
generator's coordinates are width units (x / W, y / W).
"""
from typing import Any, Callable, Mapping, Sequence

from absl import flags
import jax.numpy as jnp
import numpy as np

from vgmae_jax import cli
from vgmae_jax import render
from vgmae_jax.data import photo_scenes
from vgmae_jax.data import photo_warps
from vgmae_jax.evals import loading
from vgmae_jax.evals import protocols
from vgmae_jax.evals import tapvid_datasets
from vgmae_jax.models import vgmae
from vgmae_jax.tracking import baselines
from vgmae_jax.tracking import flow_fit
from vgmae_jax.tracking import windows

Array = Any
RESOLUTION = 256
ORACLE_MODES = ('local', 'global')


def true_displacements(scene: Mapping[str, Any], layer: np.ndarray,
                       start: int, uv: np.ndarray, image_size: int,
                       num_frames: int) -> tuple[np.ndarray, np.ndarray]:
  """True motion of the material points under projected Gaussian centres.

  Args:
    scene: the photo scene (`generate_video(..., return_aux=True)['aux']
      ['scene']`).
    layer: int8 [T, R, R] visible layer per frame (-1 = background photo).
    start: frame s at which `uv` is taken.
    uv: [N, 2] (x, y) raster pixels of an image_size x image_size image.
    image_size: S, the model's (square) input size.
    num_frames: k; displacements for frames s .. s + k - 1.

  Returns:
    disp: [k, N, 2] displacement from frame s, model pixels (disp[0] = 0).
    inside: [N] bool, centre inside the image (elsewhere disp is 0).
    owner: [N] int, the layer under each centre (-1 background).
  """
  res = layer.shape[1]
  x, y = uv[:, 0] / image_size, uv[:, 1] / image_size
  inside = (x > 0) & (x < 1) & (y > 0) & (y < 1)
  col = np.clip((x * res).astype(int), 0, res - 1)
  row = np.clip((y * res).astype(int), 0, res - 1)
  owner = np.where(inside, layer[start][row, col], -1).astype(int)
  tq = np.full(len(x), start)
  material = photo_warps.material_coords(scene, owner, tq, x, y, 1.0)
  last = min(start + num_frames, layer.shape[0])
  xy, _ = photo_warps.track_material_points(scene, owner, material, last,
                                            1.0)
  disp = np.zeros((num_frames, len(x), 2))
  disp[:last - start] = np.moveaxis(xy[:, start:last] - xy[:, start:start + 1],
                                    1, 0) * image_size
  disp[:, ~inside] = 0.
  return disp, inside, owner


def oracle_gaussians(gaussians: Mapping[str, Array], scene: Mapping[str, Any],
                     layer: np.ndarray, start: int, camera: render.Camera,
                     mode: str = 'local') -> dict[str, Array]:
  """The window's Gaussians with their motion replaced by the true one.

  Args:
    gaussians: {'means' [k, N, 3], 'scales', 'quats', 'opacities'}.
    scene, layer: see `true_displacements`.
    start: the window's first frame.
    camera: the model's camera (square image).
    mode: 'local' (each Gaussian its own material point's motion) or
      'global' (all: the median motion of background centres).

  Returns:
    The same dict with new 'means' (unchanged where the centre is outside).
  """
  if mode not in ORACLE_MODES:
    raise ValueError(f'mode: expected one of {ORACLE_MODES}, got {mode!r}')
  means = np.array(gaussians['means'], np.float32)
  uv, depth = (np.asarray(a) for a in render.project_points(
      jnp.asarray(means[0]), camera))
  disp, inside, owner = true_displacements(
      scene, layer, start, uv, camera.width, means.shape[0])
  if mode == 'global':
    background = inside & (owner < 0)
    pool = background if background.any() else inside
    if pool.any():
      disp = np.broadcast_to(np.median(disp[:, pool], axis=1, keepdims=True),
                             disp.shape).copy()
  # Pinhole with identity rotation: a pixel shift d at depth z is a world
  # shift d * z / f in the image plane.
  world = np.stack([disp[..., 0] * depth / float(camera.fx),
                    disp[..., 1] * depth / float(camera.fy),
                    np.zeros_like(disp[..., 0])], -1)
  means = np.where(inside[None, :, None], means[:1] + world, means)
  return dict(gaussians, means=jnp.asarray(means, jnp.float32))


def window_index(video: np.ndarray, window: int,
                 camera: render.Camera) -> Callable[[Array], int]:
  """Maps a window clip, as `windows.track_long_video` passes it to the
  predictor, back to its first frame (the nearest precomputed clip)."""
  starts = windows.window_starts(video.shape[0], window)
  clips = np.stack([np.asarray(windows.resize_video(
      jnp.asarray(video[s:s + window], jnp.float32), height=camera.height,
      width=camera.width)) for s in starts])

  def start_of(clip):
    clip = np.asarray(clip, np.float32).reshape(clips.shape[1:])
    return starts[int(np.argmin(np.abs(clips - clip).sum(axis=(1, 2, 3, 4))))]

  return start_of


def evaluate_video(index: int, predictor: Callable[[Array], Any],
                   camera: render.Camera, window: int, *, split: str,
                   query_mode: str, betas: Sequence[float],
                   fit_steps: int = 0, background: Array = None
                   ) -> dict[str, dict[str, float]]:
  """Per-tracker TAP-Vid metrics (percent) of one photo video.

  With fit_steps > 0 (and the model's background colour) the fitted
  trackers are added, and the row 'mse' holds the mean reconstruction MSE
  over windows: 'frame 0' and, per set of Gaussians, the later frames'.
  """
  seed = photo_scenes.split_seed(split, index)
  video = photo_scenes.generate_video(seed, split=split,
                                      resolution=RESOLUTION, return_aux=True)
  scene, layer = video['aux']['scene'], video['aux']['layer']
  example = tapvid_datasets.convert_example(
      video, f'photos_{split}/{index}', query_mode, (RESOLUTION, RESOLUTION))
  frames = protocols.unbatch(example)[0]
  start_of = window_index(frames, window, camera)
  predicted = {}  # window start -> the model's Gaussians, shared by trackers

  def predict(clip):
    start = start_of(clip)
    if start not in predicted:
      predicted[start] = predictor(clip)
    return predicted[start]

  def oracle(mode):
    return lambda clip: oracle_gaussians(predict(clip), scene, layer,
                                         start_of(clip), camera, mode)

  fits = {}  # (objective, window start) -> fitted Gaussians

  def fitted(objective):
    def predict_fitted(clip):
      key = (objective, start_of(clip))
      if key not in fits:
        fits[key] = flow_fit.fit_window_motion(
            clip, predict(clip), camera, steps=fit_steps,
            objective=objective, background=background)
      return fits[key]
    return predict_fitted

  def chained(predict, beta):
    return lambda v, q: windows.track_long_video(v, q, predict, camera,
                                                 window=window, beta=beta)

  trackers = {'zero_motion': lambda v, q: baselines.track_zero_motion(
      q, v.shape[0])}
  for beta in betas:
    trackers[f'model, beta={beta:g}'] = chained(predict, beta)
    for mode in ORACLE_MODES:
      name = 'oracle' if mode == 'local' else 'oracle_global'
      trackers[f'{name}, beta={beta:g}'] = chained(oracle(mode), beta)
    if fit_steps:
      for objective in flow_fit.OBJECTIVES:
        trackers[f'model + {objective} fit, beta={beta:g}'] = chained(
            fitted(objective), beta)
  out = {}
  for name, track in trackers.items():
    m = protocols.score(protocols.run_tapvid_protocol(example, track,
                                                      query_mode))
    out[name] = {k: 100. * m[k] for k in ('average_jaccard',
                                          'average_pts_within_thresh',
                                          'occlusion_accuracy')}
  if fit_steps:
    out['mse'] = window_mse(frames, predicted, fits, scene, layer, camera,
                            window, background)
  return out


def window_mse(frames: np.ndarray, predicted: Mapping[int, Any],
               fits: Mapping[tuple[str, int], Any], scene: Mapping[str, Any],
               layer: np.ndarray, camera: render.Camera, window: int,
               background: Array) -> dict[str, float]:
  """Mean over windows of the reconstruction MSE at the model's size:
  frame 0 (shared by all sets), then frames 1 .. k - 1 of each set."""
  rows = {}
  for start, g in sorted(predicted.items()):
    clip = np.asarray(windows.resize_video(
        jnp.asarray(frames[start:start + window], jnp.float32),
        height=camera.height, width=camera.width))
    sets = {'static (frame 0 everywhere)': dict(
        g, means=jnp.broadcast_to(g['means'][:1], g['means'].shape)),
            'model': g,
            'oracle': oracle_gaussians(g, scene, layer, start, camera)}
    for objective in flow_fit.OBJECTIVES:
      if (objective, start) in fits:
        sets[f'model + {objective} fit'] = fits[(objective, start)]
    for name, gs in sets.items():
      img = np.asarray(flow_fit.render_frames(gs, camera, background))
      if name == 'model':
        rows.setdefault('frame 0', []).append(np.mean((img[0] - clip[0])**2))
      rows.setdefault(name, []).append(np.mean((img[1:] - clip[1:])**2))
  return {k: float(np.mean(v)) for k, v in rows.items()}


def mean_se(values: Sequence[float], digits: int) -> str:
  """'mean +- s.e.' over videos (s.e. nan for a single video)."""
  v = np.asarray(values, np.float64)
  se = v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else float('nan')
  return f'{v.mean():.{digits}f} +- {se:.{digits}f}'


def summarise(per_video: Sequence[Mapping[str, Mapping[str, float]]]
              ) -> list[str]:
  """Table lines: tracker, AJ / delta_avg / OA mean +- s.e. over videos."""
  lines = ['| tracker | AJ | delta_avg | OA |', '|---|---|---|---|']
  for name in (n for n in per_video[0] if n != 'mse'):
    cells = []
    for key in ('average_jaccard', 'average_pts_within_thresh',
                'occlusion_accuracy'):
      cells.append(mean_se([r[name][key] for r in per_video], 2))
    lines.append(f'| {name} | ' + ' | '.join(cells) + ' |')
  if 'mse' in per_video[0]:
    lines += ['', '| Gaussians | reconstruction MSE (x 1e-3), mean +- s.e. '
              'over videos |', '|---|---|']
    for name in per_video[0]['mse']:
      cells = mean_se([1e3 * r['mse'][name] for r in per_video], 3)
      lines.append(f'| {name} | {cells} |')
  return lines


FLAGS = flags.FLAGS


def parse_betas(text: str) -> list[float]:
  try:
    betas = [float(b) for b in text.split(',') if b.strip()]
  except ValueError:
    betas = []
  if not betas or not all(0. <= b <= 1. for b in betas):
    raise cli.UsageError(f'--betas: expected a comma list of numbers in '
                         f'[0, 1], got {text!r}')
  return betas


def main(argv):
  del argv  # cli.run rejects extra arguments
  cli.require_path('checkpoint', FLAGS.checkpoint,
                   'training workdir, checkpoint directory or .npz')
  if FLAGS.num_videos < 1:
    raise cli.UsageError(f'--num_videos: expected >= 1, got '
                         f'{FLAGS.num_videos}')
  betas = parse_betas(FLAGS.betas)
  if FLAGS.fit_steps < 0:
    raise cli.UsageError(f'--fit_steps: expected >= 0, got {FLAGS.fit_steps}')
  config, model, params = loading.load_model(FLAGS.checkpoint)
  camera = vgmae.make_camera(config.model)
  if camera.height != camera.width:
    raise cli.UsageError('--checkpoint: the oracle needs a square model '
                         f'image, got {camera.height}x{camera.width}')
  predictor = protocols.make_gaussian_predictor(model, params)
  background = vgmae.background_color()
  per_video = []
  for i in range(FLAGS.num_videos):
    per_video.append(evaluate_video(
        i, predictor, camera, int(config.model.num_frames), split=FLAGS.split,
        query_mode=FLAGS.query_mode, betas=betas,
        fit_steps=FLAGS.fit_steps, background=background))
    aj = ', '.join(f'{k} {v["average_jaccard"]:.1f}'
                   for k, v in per_video[-1].items() if k != 'mse')
    print(f'video {i}: AJ {aj}', flush=True)
  print(f'{FLAGS.num_videos} photo {FLAGS.split} videos, query mode '
        f'{FLAGS.query_mode!r}, {RESOLUTION}x{RESOLUTION}, mean +- s.e.:')
  print('\n'.join(summarise(per_video)))


if __name__ == '__main__':
  flags.DEFINE_string('checkpoint', None, 'training workdir, checkpoint '
                      'directory or .npz (see loading.load_model)')
  flags.DEFINE_enum('split', 'validation', ['validation', 'test'],
                    'photo split (choose on validation, report on test)')
  flags.DEFINE_integer('num_videos', 8, 'videos of the split')
  flags.DEFINE_enum('query_mode', 'first', ['first', 'strided'],
                    'TAP-Vid query mode')
  flags.DEFINE_string('betas', '0.3,0.0', 'comma list of tracker betas '
                      '(0.3 = the paper)')
  flags.DEFINE_integer('fit_steps', 0, '>0: add the model with its motion '
                       'refitted per window (flow and render objectives, '
                       'this many Adam steps) and the MSE table')
  flags.mark_flag_as_required('checkpoint')
  cli.run(main)
