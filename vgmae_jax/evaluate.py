r"""Zero-shot tracking evaluation: TAP-Vid (DAVIS, Kinetics, Kubric), synthetic.

  python -m vgmae_jax.evaluate \
      --config=configs/eval_tapvid.py:dataset=synthetic,protocol=tapvid,query_mode=strided \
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
The library (`vgmae_jax.eval_lib`) holds the logic; the trainer calls
`evaluate_after_training`.
"""
import os

from absl import app
from absl import flags
from absl import logging
import jax
from ml_collections import config_flags

from vgmae_jax import eval_lib

# Re-exported for the trainer and notebooks.
evaluate_after_training = eval_lib.evaluate_after_training
run_zero_shot_eval = eval_lib.run_zero_shot_eval

_CONFIG = config_flags.DEFINE_config_file(
    'config', None, 'Evaluation config (configs/eval_tapvid.py).',
    lock_config=True)
_WORKDIR = flags.DEFINE_string('workdir', None, 'Output directory.')


def create_examples(config):
  """The configured dataset's eval examples (tapnet layout), lazily."""
  from vgmae_jax.evals import tapvid_datasets  # pylint: disable=g-import-not-at-top
  res = (config.resolution, config.resolution)
  mode = config.query_mode
  if config.protocol == 'paper':
    mode = 'strided'  # queries are re-sampled from the ground truth
  if config.dataset == 'synthetic':
    from vgmae_jax.data import synthetic  # pylint: disable=g-import-not-at-top
    num = 8 if config.num_videos < 0 else config.num_videos
    videos = (dict(synthetic.generate_video(
        synthetic.split_seed('eval', i),
        num_frames=config.synthetic_num_frames, resolution=config.resolution,
        num_points=config.synthetic_num_points,
        camera_pan=config.synthetic_camera_pan),
                   video_name=f'synthetic_eval/{i}') for i in range(num))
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
  raise ValueError(f'config.dataset must be synthetic|davis|kinetics|kubric, '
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
      names, predictor=predictor, model_config=model_config,
      top_k=config.top_k, tau_vis=config.tau_vis, beta=config.beta,
      flow_source=config.flow_source)
  tag_holder = {}

  def on_video(index, example, results):
    header = {'protocol': config.protocol,
              'query_mode': ('window_first' if config.protocol == 'paper'
                             else config.query_mode),
              'resolution': f'{config.resolution}x{config.resolution}'}
    outdir = os.path.join(workdir, eval_lib.output_tag(config.dataset, header))
    tag_holder['outdir'] = outdir
    name = str(example.get('video_name', index))
    for tracker, result in results.items():
      eval_lib.save_predictions(
          os.path.join(outdir, 'predictions', tracker, f'{index:04d}.npz'),
          result, header, name)
      if index < config.num_overlays:
        eval_lib.save_overlay(os.path.join(outdir, 'overlays'),
                              f'{index:04d}_{tracker}', example, result,
                              config.overlay_max_points)

  evaluation = eval_lib.evaluate_examples(
      create_examples(config), trackers, protocol=config.protocol,
      query_mode=config.query_mode, resolution=config.resolution,
      window=window, score_frames=config.paper_score_frames,
      max_videos=config.num_videos, on_video=on_video)
  outdir = tag_holder.get('outdir') or os.path.join(
      workdir, eval_lib.output_tag(config.dataset, evaluation['header']))
  eval_lib.write_metrics(outdir, evaluation, extra)
  logging.info('Wrote %s', outdir)
  print(open(os.path.join(outdir, 'summary.txt')).read())
  evaluation['outdir'] = outdir
  return evaluation


def main(argv):
  if len(argv) > 1:
    raise app.UsageError('Too many command-line arguments.')
  logging.info('JAX devices: %s', jax.devices())
  evaluate(_CONFIG.value, _WORKDIR.value)


if __name__ == '__main__':
  flags.mark_flags_as_required(['config', 'workdir'])
  app.run(main)
