r"""The TAP-Vid evaluator: DAVIS, Kinetics, Kubric, synthetic and photo videos.

  python -m vgmae_jax.evals.evaluator --config=configs/eval_tapvid.py:\
dataset=synthetic,protocol=tapvid,query_mode=strided \
      --config.checkpoint=/tmp/tiny --workdir=/tmp/tiny_eval

Writes `<workdir>/<dataset>_<protocol>_<query mode>_<resolution>/`
(`result_files`):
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
Trackers, protocols and scoring are `protocols`'; model loading is
`loading`'s; the trainer's hook is `post_training.evaluate_after_training`.
"""
import os

from absl import flags
from absl import logging
import jax
import ml_collections

from vgmae_jax import cli
from vgmae_jax.data import photo_sets
from vgmae_jax.evals import loading
from vgmae_jax.evals import protocols
from vgmae_jax.evals import result_files
from vgmae_jax.evals import tapvid_datasets
from vgmae_jax.readout import predict as readout_predict

# The test-time fit's fields of configs/eval_tapvid.py: the keyword
# arguments of `protocols.make_gaussian_predictor` of the same names.
FIT_FIELDS = ('fit_steps', 'fit_lr', 'fit_solver', 'fit_schedule',
              'fit_coarse_steps', 'fit_weights_every', 'fit_gain',
              'fit_smooth', 'fit_window_group', 'fit_warm_start')
_DATASET_PATHS = {'davis': ('davis_path', 'TAP-Vid DAVIS pickle'),
                  'kinetics': ('kinetics_path', 'TAP-Vid Kinetics shards'),
                  'kubric': ('kubric_data_dir', 'tfds data_dir (MOVi-E)')}


def define_flags() -> None:
  """Defines --config and --workdir (only when run as the CLI, so importing
  this module next to another absl program, e.g. vgmae_jax.main, is safe)."""
  cli.define_config_and_workdir(
      'Evaluation config (configs/eval_tapvid.py).', 'Output directory.')


def tracker_names(config: ml_collections.ConfigDict) -> list[str]:
  """The tracker names of the comma-separated `config.trackers`.

  Raises:
    cli.UsageError: when it names none.
  """
  names = [n.strip() for n in config.trackers.split(',') if n.strip()]
  if not names:
    raise cli.UsageError('--config.trackers: empty (e.g. zero_shot,'
                         'zero_motion)')
  return names


def check_config(config: ml_collections.ConfigDict) -> None:
  """Usage errors found before any model is loaded or compiled.

  Raises:
    cli.UsageError: naming the flag (`--config.<field>`): an unknown
      dataset/protocol, a missing dataset path, checkpoint or readout
      checkpoint, a bad test-time fit option.
  """
  datasets = ('synthetic', 'photos', *_DATASET_PATHS)
  if config.dataset not in datasets:
    raise cli.UsageError(f'--config.dataset: expected one of {datasets}, '
                         f'got {config.dataset!r}')
  if config.dataset in _DATASET_PATHS:
    field, what = _DATASET_PATHS[config.dataset]
    cli.require_path(f'config.{field}', config[field], what)
  names = tracker_names(config)
  if 'zero_shot' in names:
    cli.require_path('config.checkpoint', config.checkpoint,
                     'checkpoint (workdir, checkpoint dir or .npz)')
  if 'readout' in names:
    cli.require_path('config.readout_checkpoint', config.readout_checkpoint,
                     'readout.trainer workdir or checkpoint dir')
  try:
    protocols.check_fit_options(
        prefix='--config.fit_',
        **{name[len('fit_'):]: config[name] for name in FIT_FIELDS})
  except ValueError as e:
    raise cli.UsageError(str(e)) from None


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
        texture_scale=config.synthetic_texture_scale,
        first_video=config.synthetic_first_video)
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
  names = tracker_names(config)
  model_config = predictor = None
  extra = {'dataset': config.dataset, 'checkpoint': config.checkpoint,
           'trackers': names, 'top_k': config.top_k,
           'tau_vis': config.tau_vis, 'beta': config.beta,
           'flow_source': config.flow_source, 'mask_ratio': config.mask_ratio,
           'match_lighting': config.match_lighting,
           **{name: config[name] for name in FIT_FIELDS}}
  window = 16
  if 'zero_shot' in names:
    if not config.checkpoint:
      raise ValueError("tracker 'zero_shot' needs --config.checkpoint (a "
                       'checkpoint dir, workdir or .npz)')
    pretrain, model, params = loading.load_model(
        config.checkpoint, step=config.checkpoint_step,
        pretrain_config=config.pretrain_config)
    if config.dataset == 'photos':
      photo_sets.check_held_out(config.photo_split, pretrain.get('data'),
                                '--config.checkpoint')
    model_config = pretrain.model
    window = int(model_config.num_frames)
    predictor = protocols.make_gaussian_predictor(
        model, params, mask_ratio=config.mask_ratio, seed=config.seed,
        match_lighting=config.match_lighting,
        **{name: config[name] for name in FIT_FIELDS})
    extra.update(model_name=pretrain.model_name,
                 model_resolution=int(model_config.image_size),
                 model_window=window)
  trackers = protocols.make_trackers(
      [n for n in names if n != 'readout'], predictor=predictor,
      model_config=model_config, top_k=config.top_k, tau_vis=config.tau_vis,
      beta=config.beta, flow_source=config.flow_source)
  if 'readout' in names:
    # The frozen / finetuned cross-attention readout, chained over
    # windows exactly like the zero-shot tracker.
    if not config.readout_checkpoint:
      raise ValueError("tracker 'readout' needs --config.readout_checkpoint "
                       '(a readout.trainer workdir or checkpoint dir)')
    ro_config, ro_model, ro_params = readout_predict.load_readout(
        config.readout_checkpoint)
    if config.dataset == 'photos':
      photo_sets.check_held_out(config.photo_split, ro_config.get('data'),
                                '--config.readout_checkpoint')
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
    outdir = os.path.join(workdir,
                          result_files.output_tag(config.dataset, header))
    tag_holder['outdir'] = outdir
    name = str(example.get('video_name', index))
    for tracker, result in results.items():
      result_files.save_predictions(
          os.path.join(outdir, 'predictions', tracker, f'{index:04d}.npz'),
          result, header, name)
      if index < config.num_overlays:
        result_files.save_overlay(os.path.join(outdir, 'overlays'),
                                  f'{index:04d}_{tracker}', example, result,
                                  config.overlay_max_points)

  evaluation = protocols.evaluate_examples(
      create_examples(config), trackers, protocol=config.protocol,
      query_mode=config.query_mode, resolution=config.resolution,
      window=window, score_frames=config.paper_score_frames,
      max_videos=config.num_videos, on_video=on_video)
  outdir = tag_holder.get('outdir') or os.path.join(
      workdir, result_files.output_tag(config.dataset, evaluation['header']))
  result_files.write_metrics(outdir, evaluation, extra)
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


def run() -> None:
  """`python -m vgmae_jax.evals.evaluator`: defines the flags, runs `main`."""
  define_flags()
  cli.run(main)


if __name__ == '__main__':
  run()
