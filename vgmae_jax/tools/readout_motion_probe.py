r"""Does a trained tracking readout predict the motion within a window?

The readout's counterpart of `tools.gaussian_motion_probe`: on held-out
videos with exact tracks (the readout config's eval dataset: synthetic or real-photo
videos) it queries every window of k frames (starts 0, k - 1, 2 (k - 1),
...) at its first frame, on points visible at the window's first and last
frames, and fits the predicted first -> last displacement against the true
one (`gaussian_motion_probe.motion_fit`: slope 1 = follows the content,
0 = stands still). The chained TAP-Vid score adds these per-window errors up over a
video, so a readout near slope 0 scores like zero motion.

  python -m vgmae_jax.tools.readout_motion_probe \
      --readout=/tmp/readout_workdir \
      [--num_videos=8] [--split=validation] [--points=64]

Conventions: pixels of the model's S x S input, (x, y) raster coordinates
(docs/conventions.md).
"""
from typing import Any, Iterable, Iterator

from absl import flags
import numpy as np

from vgmae_jax import cli
from vgmae_jax.readout import predict as readout_predict
from vgmae_jax.tools import gaussian_motion_probe
from vgmae_jax.tracking import windows


def visible_windows(examples: Iterable[dict[str, Any]], *, num_frames: int,
                    size: int, max_points: int = 64
                    ) -> Iterator[tuple[np.ndarray, np.ndarray,
                                        list[tuple[int, np.ndarray]]]]:
  """Every window's points visible at both ends, video by video.

  Args:
    examples: videos in the TAP-Vid pickle layout at S x S ('video' uint8
      [T, S, S, 3], 'points' [N, T, 2] in [0, 1], 'occluded' [N, T]).
    num_frames: k, the window length (starts 0, k - 1, 2 (k - 1), ...;
      windows running past the video are left out).
    size: S, the model input.
    max_points: points per window (the first visible ones).

  Yields:
    (video uint8 [T, S, S, 3], points float32 [N, T, 2] pixels,
     [(start, kept point indices)] for the windows with a point kept).
  """
  for example in examples:
    video = np.asarray(example['video'])
    if video.shape[1:3] != (size, size):
      raise ValueError(f'examples: video frames must be {size}x{size} (the '
                       f'model input), got {video.shape[1:3]}')
    points = np.asarray(example['points'], np.float32) * size
    occluded = np.asarray(example['occluded'], bool)
    kept = []
    for start in windows.window_starts(video.shape[0], num_frames):
      last = start + num_frames - 1
      if last >= video.shape[0]:
        continue
      keep = np.flatnonzero(~occluded[:, start] & ~occluded[:, last])
      keep = keep[:max_points]
      if len(keep):
        kept.append((start, keep))
    yield video, points, kept


def window_displacements(model: Any, params: Any,
                         examples: Iterable[dict[str, Any]], *,
                         max_points: int = 64
                         ) -> tuple[np.ndarray, np.ndarray]:
  """Predicted and true first -> last displacements of every window.

  Args:
    model, params: a readout `TrackingModel` and its params (window k,
      size S).
    examples: videos in the TAP-Vid pickle layout at S x S ('video' uint8
      [T, S, S, 3], 'points' [N, T, 2] in [0, 1], 'occluded' [N, T]).
    max_points: queries per window (the first visible ones).

  Returns:
    (predicted, true): float [M, 2] pixel displacements.
  """
  k, size = int(model.config.num_frames), int(model.config.image_size)
  predicted, true = [], []
  for video, points, kept in visible_windows(
      examples, num_frames=k, size=size, max_points=max_points):
    for start, keep in kept:
      last = start + k - 1
      xy = points[keep, start]
      queries = np.stack([np.zeros(len(keep)), xy[:, 1], xy[:, 0]], -1)
      tracks, _ = readout_predict.predict_window(
          model, params, video[start:start + k].astype(np.float32) / 255.0,
          queries)
      predicted.append(tracks[:, -1] - xy)
      true.append(points[keep, last] - xy)
  if not predicted:
    raise ValueError('examples: no window has a point visible at both ends')
  return np.concatenate(predicted), np.concatenate(true)


def probe(model: Any, params: Any, examples: Iterable[dict[str, Any]], *,
          max_points: int = 64) -> dict[str, float]:
  """`motion_fit` of the windows' displacements, plus the zero-motion RMS
  error (`zero_motion_rms_px`) and the number of points (`num_points`)."""
  predicted, true = window_displacements(model, params, examples,
                                         max_points=max_points)
  fit = gaussian_motion_probe.motion_fit(predicted, true)
  fit['zero_motion_rms_px'] = float(np.sqrt(np.mean(np.sum(true**2, -1))))
  fit['num_points'] = int(len(true))
  return fit


def held_out_examples(config: Any, num_videos: int, split: str
                      ) -> list[dict[str, Any]]:
  """`num_videos` held-out videos at the model's size like the readout's
  training data: photo `split` videos, or synthetic eval videos with the
  config's scene settings."""
  size = int(config.model.image_size)
  data = config.data
  if data.dataset == 'photos':
    from vgmae_jax.data import photo_sets  # pylint: disable=g-import-not-at-top
    return list(photo_sets.photo_eval_videos(
        data, split, num_videos=num_videos, resolution=size))
  from vgmae_jax.evals import tapvid_datasets  # pylint: disable=g-import-not-at-top
  return list(tapvid_datasets.synthetic_eval_videos(
      num_videos, num_frames=int(data.synthetic_num_frames), resolution=size,
      camera_pan=bool(data.synthetic_camera_pan),
      texture_scale=float(data.synthetic_texture_scale)))


FLAGS = flags.FLAGS


def main(argv):
  del argv  # cli.run rejects extra arguments
  cli.require_path('readout', FLAGS.readout, 'readout workdir')
  if FLAGS.num_videos < 1:
    raise cli.UsageError(f'--num_videos: expected >= 1, got '
                         f'{FLAGS.num_videos}')
  if FLAGS.points < 1:
    raise cli.UsageError(f'--points: expected >= 1, got {FLAGS.points}')
  config, model, params = readout_predict.load_readout(FLAGS.readout)
  examples = held_out_examples(config, FLAGS.num_videos, FLAGS.split)
  fit = probe(model, params, examples, max_points=FLAGS.points)
  size = int(config.model.image_size)
  print(f"readout {FLAGS.readout}: window motion slope {fit['slope']:.3f} "
        f'(1 = follows the content, 0 = static), rms error '
        f"{fit['rms_error_px']:.3f} px (zero motion "
        f"{fit['zero_motion_rms_px']:.3f} px; true motion "
        f"{fit['mean_gt_motion_px']:.2f} px) over {fit['num_points']} "
        f'points, {FLAGS.num_videos} {config.data.dataset} {FLAGS.split} '
        f'videos at {size}x{size}')


if __name__ == '__main__':
  flags.DEFINE_string('readout', None, 'readout workdir (with checkpoints/)')
  flags.DEFINE_integer('num_videos', 8, 'held-out videos')
  flags.DEFINE_enum('split', 'validation', ['validation', 'test'],
                    "photo split (dataset 'photos'); synthetic: eval seeds")
  flags.DEFINE_integer('points', 64, 'queries per window')
  flags.mark_flag_as_required('readout')
  cli.run(main)
