"""The evaluators' result files: metrics tables, predictions, overlays.

For a tracking evaluation (`protocols.evaluate_examples` output) in
`<outdir>` = `<workdir>/<output_tag>`: metrics_<tracker>.csv (one row per
video), metrics.json (header, means, per-video rows; non-finite values as
strings), summary.txt (means side by side, percent),
predictions/<tracker>/<index>.npz and overlays/<stem>.png / .mp4. Written by
`evaluator.evaluate` and `post_training.evaluate_after_training`.
"""
import csv
import json
import os
from typing import Any, Mapping

import numpy as np

from vgmae_jax.evals import protocols
from vgmae_jax.evals import tapvid_metrics
from vgmae_jax.train import metric_writers
from vgmae_jax.viz import draw
from vgmae_jax.viz import media_io
from vgmae_jax.viz import plots


def output_tag(dataset: str, header: Mapping[str, Any]) -> str:
  """E.g. 'synthetic_tapvid_strided_256x256'."""
  return (f"{dataset}_{header['protocol']}_{header['query_mode']}_"
          f"{header['resolution']}")


def write_metrics(outdir: str, evaluation: Mapping[str, Any],
                  extra_header: Mapping[str, Any] | None = None) -> None:
  """Writes metrics_<tracker>.csv, metrics.json and summary.txt."""
  os.makedirs(outdir, exist_ok=True)
  header = {**evaluation['header'], **dict(extra_header or {})}
  for name, rows in evaluation['rows'].items():
    with open(os.path.join(outdir, f'metrics_{name}.csv'), 'w',
              newline='') as f:
      keys = ['protocol', 'query_mode', 'resolution', 'tracker']
      fields = keys + list(rows[0]) if rows else keys
      writer = csv.DictWriter(f, fieldnames=fields)
      writer.writeheader()
      for row in rows:
        writer.writerow({'protocol': header['protocol'],
                         'query_mode': header['query_mode'],
                         'resolution': header['resolution'], 'tracker': name,
                         **row})
  with open(os.path.join(outdir, 'metrics.json'), 'w') as f:
    json.dump(metric_writers.json_safe({
        'header': header, 'means': evaluation['means'],
        'per_video': evaluation['rows']}), f, indent=1)
  title = ' '.join(f'{k}={v}' for k, v in header.items() if v is not None)
  lines = [title, format_side_by_side(evaluation['means'])]
  with open(os.path.join(outdir, 'summary.txt'), 'w') as f:
    f.write('\n'.join(lines) + '\n')


def format_side_by_side(means: Mapping[str, Mapping[str, float]]) -> str:
  """Table of dataset means (percent), one column per tracker."""
  names = list(means)
  metric_names = list(tapvid_metrics.METRIC_NAMES)
  width = max(len(m) for m in metric_names)
  lines = [' ' * width + ''.join(f'  {n:>12}' for n in names)]
  for metric in metric_names:
    lines.append(f'{metric:<{width}}' + ''.join(
        f'  {100 * means[n][metric]:12.2f}' for n in names))
  return '\n'.join(lines)


def save_predictions(path: str, result: Mapping[str, Any],
                     header: Mapping[str, Any], video_name: str) -> None:
  """One video's predictions + ground truth as .npz (re-scorable)."""
  os.makedirs(os.path.dirname(path), exist_ok=True)
  arrays = {k: np.asarray(v) for k, v in result.items()
            if k != 'metric_mode'}
  np.savez_compressed(
      path, **arrays, metric_mode=np.asarray(result['metric_mode']),
      video_name=np.asarray(video_name),
      protocol=np.asarray(header['protocol']),
      query_mode=np.asarray(header['query_mode']),
      resolution=np.asarray(header['resolution']))


def draw_overlay(video: np.ndarray, result: Mapping[str, Any],
                 max_points: int = 32, title: str = ''
                 ) -> tuple[np.ndarray, np.ndarray]:
  """Ground truth (top) vs prediction (bottom) strip, and prediction video.

  The strip names its rows and frames; its title is `title` and the video's
  AJ in percent.

  The one place that draws an evaluator overlay.

  Args:
    video: float [T, H, W, 3] in [0, 1] (for 'paper' results, the frames the
      first window's scored tracks cover).
    result: a protocol result (tracks [Q, T', 2] with T' = len(video)).
    max_points: tracks drawn (evenly subsampled).
    title: the start of the strip's title (e.g. video and tracker).

  Returns:
    (strip uint8 [H', W', 3], frames uint8 [T, H, W, 3]).
  """
  num = len(result['query_points'])
  pick = np.unique(np.linspace(0, max(num - 1, 0), min(num, max_points))
                   .astype(int)) if num else np.zeros((0,), int)
  colors = draw.track_colors(len(pick))
  gt = draw.draw_tracks(video, result['target_points'][pick],
                        result['gt_occluded'][pick], colors=colors)
  pred = draw.draw_tracks(video, result['pred_tracks'][pick],
                          result['pred_occluded'][pick], colors=colors)
  frames = np.unique(np.round(np.linspace(0, len(video) - 1, 6)).astype(int))
  aj = protocols.score(result)['average_jaccard'] if num else float('nan')
  strip = plots.track_overlay_figure(
      gt[frames], pred[frames], frames,
      title=f'{title + ": " if title else ""}AJ {100 * aj:.1f}')
  return strip, pred


def save_overlay(outdir: str, stem: str, example: Mapping[str, Any],
                 result: Mapping[str, Any], max_points: int = 32,
                 video_file: bool = True) -> None:
  """Writes <stem>.png (GT vs prediction strip) and <stem>.mp4."""
  video = protocols.unbatch(example)[0]
  if 'window_start' in result:  # 'paper': the first window's scored frames
    if not len(result['window_start']):
      return
    first = result['window_start'] == result['window_start'][0]
    n = result['pred_tracks'].shape[1]
    start = int(result['window_start'][0])
    video = video[start:start + n]
    result = {k: (v[first] if isinstance(v, np.ndarray) else v)
              for k, v in result.items()}
  strip, frames = draw_overlay(video, result, max_points, title=stem)
  os.makedirs(outdir, exist_ok=True)
  media_io.save_png(strip, os.path.join(outdir, stem + '.png'))
  if video_file:
    media_io.save_video(frames, os.path.join(outdir, stem + '.mp4'), fps=8)
