r"""Zero-shot tracking evaluation: TAP-Vid (DAVIS, Kinetics, Kubric), synthetic.

  python -m vgmae_jax.evaluate --config=configs/eval_tapvid.py:\
dataset=synthetic,protocol=tapvid,query_mode=strided \
      --config.checkpoint=/tmp/tiny --workdir=/tmp/tiny_eval

Writes `<workdir>/<dataset>_<protocol>_<query mode>_<resolution>/`:
  metrics_<tracker>.csv   one row per video (protocol, query mode,
                          resolution and tracker on every row)
  metrics.json            header (protocol, query mode, resolution, model,
                          tracker settings), dataset means, per-video rows
  summary.txt             dataset means side by side (percent)
  predictions/<tracker>/<index>.npz
                          query_points, target_points, gt_occluded,
                          pred_tracks, pred_occluded (+ protocol strings), so
                          the numbers can be re-scored
  overlays/<index>_<tracker>.png/.mp4
                          ground truth vs prediction for the first videos
Trackers, protocols and scoring live in `vgmae_jax.eval_lib`; this module
writes the outputs and holds the trainer's hook `evaluate_after_training`.
"""
import csv
import json
import os
from typing import Any, Mapping

from absl import flags
from absl import logging
import flax
import jax
import ml_collections
import numpy as np

from vgmae_jax import cli
from vgmae_jax import eval_lib
from vgmae_jax import evals
from vgmae_jax import models
from vgmae_jax import readout_predict
from vgmae_jax import viz
from vgmae_jax import viz_figures
from vgmae_jax.data import photo_sets
from vgmae_jax.evals import tapvid_datasets

_DATASET_PATHS = {'davis': ('davis_path', 'TAP-Vid DAVIS pickle'),
                  'kinetics': ('kinetics_path', 'TAP-Vid Kinetics shards'),
                  'kubric': ('kubric_data_dir', 'tfds data_dir (MOVi-E)')}


def define_flags() -> None:
  """Defines --config and --workdir (only when run as the CLI, so importing
  this module next to another absl program, e.g. vgmae_jax.main, is safe)."""
  cli.define_config_and_workdir(
      'Evaluation config (configs/eval_tapvid.py).', 'Output directory.')


def check_config(config: ml_collections.ConfigDict) -> None:
  """Usage errors found before any model is loaded or compiled.

  Raises:
    cli.UsageError: naming the flag (`--config.<field>`): an unknown
      dataset/protocol, a missing dataset path, checkpoint or readout
      checkpoint.
  """
  datasets = ('synthetic', *_DATASET_PATHS)
  if config.dataset not in datasets:
    raise cli.UsageError(f'--config.dataset: expected one of {datasets}, '
                         f'got {config.dataset!r}')
  if config.dataset in _DATASET_PATHS:
    field, what = _DATASET_PATHS[config.dataset]
    cli.require_path(f'config.{field}', config[field], what)
  names = [n.strip() for n in config.trackers.split(',') if n.strip()]
  if not names:
    raise cli.UsageError('--config.trackers: empty (e.g. zero_shot,'
                         'zero_motion)')
  if 'zero_shot' in names:
    cli.require_path('config.checkpoint', config.checkpoint,
                     'checkpoint (workdir, checkpoint dir or .npz)')
  if 'readout' in names:
    cli.require_path('config.readout_checkpoint', config.readout_checkpoint,
                     'readout_train workdir or checkpoint dir')


# ------------------------------------------------------------------ outputs
def output_tag(dataset: str, header: Mapping[str, Any]) -> str:
  """E.g. 'synthetic_tapvid_strided_256x256'."""
  return (f"{dataset}_{header['protocol']}_{header['query_mode']}_"
          f"{header['resolution']}")


def _clean(value):
  if isinstance(value, dict):
    return {k: _clean(v) for k, v in value.items()}
  if isinstance(value, (list, tuple)):
    return [_clean(v) for v in value]
  if isinstance(value, (float, np.floating)) and not np.isfinite(value):
    return str(float(value))
  if isinstance(value, np.generic):
    return value.item()
  return value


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
    json.dump(_clean({'header': header, 'means': evaluation['means'],
                      'per_video': evaluation['rows']}), f, indent=1)
  title = ' '.join(f'{k}={v}' for k, v in header.items() if v is not None)
  lines = [title, format_side_by_side(evaluation['means'])]
  with open(os.path.join(outdir, 'summary.txt'), 'w') as f:
    f.write('\n'.join(lines) + '\n')


def format_side_by_side(means: Mapping[str, Mapping[str, float]]) -> str:
  """Table of dataset means (percent), one column per tracker."""
  names = list(means)
  metric_names = list(evals.tapvid_metrics.METRIC_NAMES)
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

  The one place that draws; swap in other `viz` calls here.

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
  colors = viz.track_colors(len(pick))
  gt = viz.draw_tracks(video, result['target_points'][pick],
                       result['gt_occluded'][pick], colors=colors)
  pred = viz.draw_tracks(video, result['pred_tracks'][pick],
                         result['pred_occluded'][pick], colors=colors)
  frames = np.unique(np.round(np.linspace(0, len(video) - 1, 6)).astype(int))
  aj = eval_lib.score(result)['average_jaccard'] if num else float('nan')
  strip = viz_figures.track_overlay_figure(
      gt[frames], pred[frames], frames,
      title=f'{title + ": " if title else ""}AJ {100 * aj:.1f}')
  return strip, pred


def save_overlay(outdir: str, stem: str, example: Mapping[str, Any],
                 result: Mapping[str, Any], max_points: int = 32,
                 video_file: bool = True) -> None:
  """Writes <stem>.png (GT vs prediction strip) and <stem>.mp4."""
  video = eval_lib.unbatch(example)[0]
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
  viz.save_png(strip, os.path.join(outdir, stem + '.png'))
  if video_file:
    viz.save_video(frames, os.path.join(outdir, stem + '.mp4'), fps=8)


# ------------------------------------------------- after-pretraining hook
def resolve_pretrained(path: str) -> str | None:
  """A `track_eval.pretrained_checkpoint` path, or None if there is none.

  Relative paths are tried from the working directory, then from the
  repository root (where the shipped `pretrained/` files live), so the demo
  finds its checkpoint from any directory.
  """
  if not path:
    return None
  candidates = [path]
  if not os.path.isabs(path):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    candidates.append(os.path.join(root, path))
  for candidate in candidates:
    if os.path.exists(candidate):
      return candidate
  logging.warning('track_eval.pretrained_checkpoint %r not found (tried %s); '
                  'its zero-shot column is skipped.', path, candidates)
  return None


def evaluate_after_training(config: ml_collections.ConfigDict, workdir: str,
                            params: Any) -> dict[str, float] | None:
  """The trainer's post-pretraining zero-shot eval on held-out synthetic data.

  Uses `config.track_eval` (num_videos, query_mode, top_k, tau_vis, beta)
  and the eval split of the synthetic generator (dataset 'photos': the
  photo validation split, `photo_sets`), scored under the 'tapvid'
  protocol at 256 x 256. Trackers, side by side on the same videos: those
  of `track_eval.trackers` ('zero_shot' = the model just trained,
  'zero_motion', 'lucas_kanade') and, when
  `track_eval.pretrained_checkpoint` names a checkpoint (`eval_lib.load_model`:
  workdir, checkpoint dir or .npz with its .json config),
  'zero_shot_pretrained' (that model, with its own window). Writes
  `<workdir>/track_eval/<tag>/`.

  Returns:
    {'track_eval/<tracker>/<metric>': value} (fractions), or None for
    models without Gaussians.
  """
  if config.model_name != 'vgmae':
    logging.info('Zero-shot tracking needs Gaussians; skipped for %s.',
                 config.model_name)
    return None
  track = config.track_eval
  resolution = 256
  source = 'synthetic'
  if config.data.dataset == 'photos':  # validation photos: model selection
    source = 'photos'
    examples = photo_sets.photo_eval_videos(
        config.data, 'validation', num_videos=track.num_videos,
        resolution=resolution)
  else:
    examples = tapvid_datasets.synthetic_eval_videos(
        track.num_videos, num_frames=config.data.synthetic_num_frames,
        resolution=resolution, camera_pan=config.data.synthetic_camera_pan,
        texture_scale=config.data.get('synthetic_texture_scale', 1.0))
  settings = dict(top_k=track.top_k, tau_vis=track.tau_vis, beta=track.beta)
  model = models.create_model(config.model_name, config.model)
  header = {'dataset': f'{source}_eval', 'model_window':
            int(config.model.num_frames), **settings}
  extra = {}
  pretrained = resolve_pretrained(track.get('pretrained_checkpoint', ''))
  if pretrained:
    p_config, p_model, p_params = eval_lib.load_model(pretrained)
    extra['zero_shot_pretrained'] = eval_lib.make_trackers(
        ('zero_shot',), predictor=eval_lib.make_gaussian_predictor(
            p_model, p_params), model_config=p_config.model,
        **settings)['zero_shot']
    header.update(pretrained_checkpoint=pretrained,
                  pretrained_window=int(p_config.model.num_frames))
  first_video = []

  def on_video(index, example, results):
    if not first_video:  # keep one video for the overlay
      first_video.append((index, example, results))

  evaluation = eval_lib.run_zero_shot_eval(
      model, flax.core.unfreeze(params), config.model, examples,
      protocol='tapvid', query_mode=track.query_mode, resolution=resolution,
      trackers=[n.strip() for n in track.trackers.split(',') if n.strip()],
      extra_trackers=extra, on_video=on_video, **settings)
  outdir = os.path.join(workdir, 'track_eval',
                        output_tag(source, evaluation['header']))
  write_metrics(outdir, evaluation, header)
  for index, example, results in first_video:
    for name in results:
      if name != 'zero_motion':
        save_overlay(os.path.join(outdir, 'overlays'), f'{index:03d}_{name}',
                     example, results[name], video_file=False)
  logging.info('Zero-shot tracking (%s eval, %s):\n%s', source,
               output_tag(source, evaluation['header']),
               format_side_by_side(evaluation['means']))
  return {f'track_eval/{name}/{metric}': value
          for name, means in evaluation['means'].items()
          for metric, value in means.items()}


# ---------------------------------------------------------------- the CLI
def create_examples(config):
  """The configured dataset's eval examples (tapnet layout), lazily."""
  res = (config.resolution, config.resolution)
  mode = config.query_mode
  if config.protocol == 'paper':
    mode = 'strided'  # queries are re-sampled from the ground truth
  if config.dataset == 'photos':
    videos = photo_sets.photo_eval_videos(config, config.photo_split,
                                          num_videos=config.num_videos)
    return tapvid_datasets.create_synthetic_dataset(videos, mode, res)
  if config.dataset == 'synthetic':
    videos = tapvid_datasets.synthetic_eval_videos(
        (tapvid_datasets.SYNTHETIC_EVAL_ALL if config.num_videos < 0
         else config.num_videos),
        num_frames=config.synthetic_num_frames, resolution=config.resolution,
        num_points=config.synthetic_num_points,
        camera_pan=config.synthetic_camera_pan,
        texture_scale=config.get('synthetic_texture_scale', 1.0),
        first_video=config.get('synthetic_first_video', 0),
        split=config.get('synthetic_split', 'eval'))
    return tapvid_datasets.create_synthetic_dataset(videos, mode, res)
  if config.dataset == 'davis':
    return tapvid_datasets.create_davis_dataset(config.davis_path, mode, res)
  if config.dataset == 'kinetics':
    return tapvid_datasets.create_kinetics_dataset(config.kinetics_path, mode,
                                                   res)
  if config.dataset == 'kubric':
    return tapvid_datasets.create_kubric_dataset(
        config.kubric_data_dir, config.kubric_split, mode, res,
        max_videos=None if config.num_videos < 0 else config.num_videos)
  raise ValueError(f'config.dataset must be synthetic|photos|davis|kinetics|kubric, '
                   f'got {config.dataset!r}')


def evaluate(config, workdir: str) -> dict:
  """Runs the configured evaluation and writes its outputs (module doc)."""
  names = [n.strip() for n in config.trackers.split(',') if n.strip()]
  model_config = predictor = None
  extra = {'dataset': config.dataset, 'checkpoint': config.checkpoint,
           'trackers': names, 'top_k': config.top_k,
           'tau_vis': config.tau_vis, 'beta': config.beta,
           'flow_source': config.flow_source, 'mask_ratio': config.mask_ratio}
  window = 16
  if 'zero_shot' in names:
    if not config.checkpoint:
      raise ValueError("tracker 'zero_shot' needs --config.checkpoint (a "
                       'checkpoint dir, workdir or .npz)')
    pretrain, model, params = eval_lib.load_model(
        config.checkpoint, step=config.checkpoint_step,
        pretrain_config=config.pretrain_config)
    model_config = pretrain.model
    window = int(model_config.num_frames)
    predictor = eval_lib.make_gaussian_predictor(
        model, params, mask_ratio=config.mask_ratio, seed=config.seed)
    extra.update(model_name=pretrain.model_name,
                 model_resolution=int(model_config.image_size),
                 model_window=window)
  trackers = eval_lib.make_trackers(
      [n for n in names if n != 'readout'], predictor=predictor,
      model_config=model_config, top_k=config.top_k, tau_vis=config.tau_vis,
      beta=config.beta, flow_source=config.flow_source)
  if 'readout' in names:
    # The frozen / finetuned cross-attention readout (issue 5), chained over
    # windows exactly like the zero-shot tracker.
    if not config.readout_checkpoint:
      raise ValueError("tracker 'readout' needs --config.readout_checkpoint "
                       '(a readout_train workdir or checkpoint dir)')
    _, ro_model, ro_params = readout_predict.load_readout(
        config.readout_checkpoint)
    trackers['readout'] = readout_predict.make_readout_tracker(
        ro_model, ro_params)
    extra['readout_checkpoint'] = config.readout_checkpoint
    trackers = {n: trackers[n] for n in names}
  tag_holder = {}

  def on_video(index, example, results):
    header = {'protocol': config.protocol,
              'query_mode': ('window_first' if config.protocol == 'paper'
                             else config.query_mode),
              'resolution': f'{config.resolution}x{config.resolution}'}
    outdir = os.path.join(workdir, output_tag(config.dataset, header))
    tag_holder['outdir'] = outdir
    name = str(example.get('video_name', index))
    for tracker, result in results.items():
      save_predictions(
          os.path.join(outdir, 'predictions', tracker, f'{index:04d}.npz'),
          result, header, name)
      if index < config.num_overlays:
        save_overlay(os.path.join(outdir, 'overlays'),
                              f'{index:04d}_{tracker}', example, result,
                              config.overlay_max_points)

  evaluation = eval_lib.evaluate_examples(
      create_examples(config), trackers, protocol=config.protocol,
      query_mode=config.query_mode, resolution=config.resolution,
      window=window, score_frames=config.paper_score_frames,
      max_videos=config.num_videos, on_video=on_video)
  outdir = tag_holder.get('outdir') or os.path.join(
      workdir, output_tag(config.dataset, evaluation['header']))
  write_metrics(outdir, evaluation, extra)
  logging.info('Wrote %s', outdir)
  print(open(os.path.join(outdir, 'summary.txt')).read())
  evaluation['outdir'] = outdir
  return evaluation


def main(argv):
  del argv  # cli.run rejects extra arguments
  config, workdir = flags.FLAGS.config, flags.FLAGS.workdir
  check_config(config)
  logging.info('JAX devices: %s', jax.devices())
  evaluation = evaluate(config, workdir)
  print(f"outputs in {os.path.abspath(evaluation['outdir'])}: metrics.json, "
        'metrics_<tracker>.csv, summary.txt, predictions/, overlays/',
        flush=True)


if __name__ == '__main__':
  define_flags()
  cli.run(main)
