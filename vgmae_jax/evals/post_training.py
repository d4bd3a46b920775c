"""The tracking evaluation after pretraining, and its eval-only rerun.

`evaluate_after_training(config, workdir, params)` is the `after_training`
callback `vgmae_jax.main` hands the trainer (which never imports this
package): zero-shot (and baseline) trackers on held-out videos like the
training data (`config.track_eval`), written under <workdir>/track_eval/.
`evaluate_only(config, workdir)` reruns it on the newest checkpoint of a
finished workdir (`--eval_only`) and merges its metrics into
final_metrics.json. `evaluate_showcase(config, workdir)` (called by
`evaluate_after_training`) tracks with `track_eval.showcase_checkpoint` (the
demo: the shipped checkpoint) on held-out videos like that checkpoint's own
training data, so every demo run also pictures the model that tracks best.
"""
import os
import types
from typing import Any

from absl import logging
import flax
import jax
import ml_collections

from vgmae_jax import config_files
from vgmae_jax import models
from vgmae_jax.data import photo_sets
from vgmae_jax.evals import checkpoint_info
from vgmae_jax.evals import loading
from vgmae_jax.evals import protocols
from vgmae_jax.evals import result_files
from vgmae_jax.evals import tapvid_datasets
from vgmae_jax.train import checkpointing
from vgmae_jax.train import metric_writers
from vgmae_jax.train import run_status

# Every tracking eval here scores at the benchmark's 256 x 256.
RESOLUTION = 256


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
    candidates.append(os.path.join(config_files.REPO_ROOT, path))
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
  `track_eval.pretrained_checkpoint` names a checkpoint (`loading.load_model`:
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
  source = 'synthetic'
  if config.data.dataset == 'photos':  # validation photos: model selection
    source = 'photos'
    examples = photo_sets.photo_eval_videos(
        config.data, 'validation', num_videos=track.num_videos,
        resolution=RESOLUTION)
  else:
    examples = tapvid_datasets.synthetic_eval_videos(
        track.num_videos, num_frames=config.data.synthetic_num_frames,
        resolution=RESOLUTION, camera_pan=config.data.synthetic_camera_pan,
        texture_scale=config.data.synthetic_texture_scale)
  settings = dict(top_k=track.top_k, tau_vis=track.tau_vis, beta=track.beta)
  model = models.create_model(config.model_name, config.model)
  header = {'dataset': f'{source}_eval', 'model_window':
            int(config.model.num_frames), **settings}
  extra = {}
  pretrained = resolve_pretrained(track.pretrained_checkpoint)
  if pretrained:
    p_config, p_model, p_params = loading.load_model(pretrained)
    extra['zero_shot_pretrained'] = protocols.make_trackers(
        ('zero_shot',), predictor=protocols.make_gaussian_predictor(
            p_model, p_params), model_config=p_config.model,
        **settings)['zero_shot']
    header.update(pretrained_checkpoint=pretrained,
                  pretrained_window=int(p_config.model.num_frames))
  evaluation, _ = _track_and_write(
      model, params, config.model, examples, workdir=workdir, source=source,
      header=header, query_mode=track.query_mode,
      trackers=[n.strip() for n in track.trackers.split(',') if n.strip()],
      extra_trackers=extra, **settings)
  logging.info('Zero-shot tracking (%s eval, %s):\n%s', source,
               result_files.output_tag(source, evaluation['header']),
               result_files.format_side_by_side(evaluation['means']))
  metrics = _metric_dict(evaluation['means'])
  metrics.update(evaluate_showcase(config, workdir) or {})
  return metrics


def _track_and_write(model: Any, params: Any, model_config: Any,
                     examples: Any, *, workdir: str, source: str,
                     header: dict[str, Any], query_mode: str,
                     trackers: Any, tag_prefix: str = '',
                     extra_trackers: Any = None, **settings
                     ) -> tuple[dict[str, Any], str]:
  """Scores `examples` ('tapvid' protocol, RESOLUTION^2) and writes
  `<workdir>/track_eval/<tag_prefix><tag>/`: metrics and, for every tracker
  but zero motion, the first video's overlay. Returns (evaluation, outdir)."""
  first_video = []

  def on_video(index, example, results):
    if not first_video:  # keep one video for the overlay
      first_video.append((index, example, results))

  evaluation = protocols.run_zero_shot_eval(
      model, flax.core.unfreeze(params), model_config, examples,
      protocol='tapvid', query_mode=query_mode, resolution=RESOLUTION,
      trackers=trackers, extra_trackers=extra_trackers, on_video=on_video,
      **settings)
  outdir = os.path.join(workdir, 'track_eval', tag_prefix +
                        result_files.output_tag(source, evaluation['header']))
  result_files.write_metrics(outdir, evaluation, header)
  for index, example, results in first_video:
    for name in results:
      if name != 'zero_motion':
        result_files.save_overlay(
            os.path.join(outdir, 'overlays'), f'{index:03d}_{name}', example,
            results[name], video_file=False)
  return evaluation, outdir


def _metric_dict(means: dict[str, Any], prefix: str = '') -> dict[str, float]:
  """{'track_eval/<prefix><tracker>/<metric>': value} of evaluation means."""
  return {f'track_eval/{prefix}{name}/{metric}': value
          for name, tracker_means in means.items()
          for metric, value in tracker_means.items()}


def evaluate_showcase(config: ml_collections.ConfigDict,
                      workdir: str) -> dict[str, float] | None:
  """`track_eval.showcase_checkpoint` on held-out videos of its own data.

  The checkpoint (e.g. the shipped one; '' = skipped) tracks
  `track_eval.showcase_videos` held-out videos like its training data
  (`checkpoint_info.held_out_video`: photo validation videos for a
  photo-trained model, synthetic eval videos otherwise; 24 frames at
  256x256) with its own anchor blend (`checkpoint_info.default_beta`),
  beside zero motion, under the 'tapvid' protocol with
  `track_eval.query_mode`. Writes `<workdir>/track_eval/showcase_<tag>/`
  (metrics and the first video's overlay).

  Returns:
    {'track_eval/showcase_<tracker>/<metric>': value} (fractions), or None
    when no checkpoint is named or found or `showcase_videos` <= 0.
  """
  track = config.track_eval
  path = resolve_pretrained(track.showcase_checkpoint)
  num_videos = int(track.showcase_videos)
  if not path or num_videos <= 0:
    return None
  s_config, s_model, s_params = loading.load_model(path)
  source = str(s_config.data.dataset)
  examples = []
  for i in range(num_videos):
    video = checkpoint_info.held_out_video(s_config, i, num_frames=24,
                                           resolution=RESOLUTION)
    examples.append({**video, 'video_name': f'{source}_held_out/{i}'})
  settings = dict(top_k=track.top_k, tau_vis=track.tau_vis,
                  beta=checkpoint_info.default_beta(s_config))
  header = {'dataset': f'{source}_held_out', 'checkpoint': path,
            'trained_on': checkpoint_info.describe_training(s_config),
            **settings}
  evaluation, outdir = _track_and_write(
      s_model, s_params, s_config.model, examples, workdir=workdir,
      source=source, header=header, query_mode=track.query_mode,
      trackers=['zero_shot', 'zero_motion'], tag_prefix='showcase_',
      **settings)
  means = evaluation['means']
  if jax.process_index() == 0:
    print(f'showcase: {path} on {num_videos} held-out {source} videos '
          f"(beta {settings['beta']:g}, {track.query_mode}): zero-shot AJ "
          f"{100 * means['zero_shot']['average_jaccard']:.2f} vs zero motion "
          f"{100 * means['zero_motion']['average_jaccard']:.2f}; overlay in "
          f'{outdir}', flush=True)
  return _metric_dict(means, 'showcase_')


def evaluate_only(config: ml_collections.ConfigDict, workdir: str, *,
                  after_training: run_status.AfterTrainingFn | None = None
                  ) -> dict[str, Any] | None:
  """Reruns the post-training tracking eval on the newest checkpoint.

  Args:
    config: the run's pretraining config.
    workdir: the training workdir (with checkpoints/).
    after_training: the evaluation (`evaluate_after_training`, as
      `run_status.run_post_training_eval` takes it).

  Returns:
    The tracking metrics (also merged into final_metrics.json), or None.

  Raises:
    ValueError: no checkpoint in `workdir`.
    run_status.TrackEvalError: the evaluation failed.
  """
  directory = os.path.join(workdir, 'checkpoints')
  if not os.path.isdir(directory):
    raise ValueError(f'--workdir: no checkpoints/ in {workdir!r} to '
                     'evaluate (train first)')
  with checkpointing.Checkpointer(directory, read_only=True) as ckpt:
    if not ckpt.all_steps():
      raise ValueError(f'--workdir: no checkpoint in {directory!r} to '
                       'evaluate (train first)')
    step = ckpt.usable_step()  # the newest that passes its integrity check
  _, _, params = loading.load_model(workdir, step=step)
  state = types.SimpleNamespace(params=params, step=step)
  tracking = run_status.run_post_training_eval(config, workdir, state,
                                               after_training)
  if tracking and jax.process_index() == 0:
    final = run_status.read_final(workdir) or {'step': step}
    final = {k: v for k, v in final.items()
             if not k.startswith('track_eval/')}
    final.update(tracking)
    metric_writers.write_json(os.path.join(workdir, run_status.FINAL),
                              final)
  return tracking
