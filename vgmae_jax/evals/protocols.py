"""Tracking evaluation: trackers, protocols and scoring.

A tracker is a callable `track_fn(video, query_points) -> (tracks, occluded)`
with video float32 [T, H, W, 3] in [0, 1] at the scoring resolution,
query_points [Q, 3] (t, y, x) and outputs [Q, T, 2] (x, y) / [Q, T] bool in
the same raster pixels. `make_trackers` builds 'zero_shot' (model windows
chained by `tracking.windows`), 'zero_motion' (`tracking.baselines`) and
'lucas_kanade' (classical pyramidal LK, `tracking.lucas_kanade`; needs the
`lk` extra); a readout tracker plugs in the same way
(`readout.predict.make_readout_tracker`).

Protocols (docs/tracking.md):
  'tapvid': each example is tracked whole and scored with
    `compute_tapvid_metrics` in its query mode ('random' Kubric queries are
    scored 'strided', as the reference does).
  'paper': the authors' protocol: the video is cut into non-overlapping
    k-frame windows (only complete ones; a video shorter than k is one
    window), each window is re-queried from ground truth at its first frame
    (every track visible there), tracked, and its first `score_frames`
    frames are scored. All windows of a video are pooled into one metric
    row (their queries stacked, T = score_frames, query mode 'first').
Scores are at the example's resolution (256 x 256 for TAP-Vid readers).

The Gaussian predictor (and `loading.load_model`) import no TensorFlow, so
`track_video` can use them.
"""
import functools
from typing import Any, Callable, Iterable, Mapping, Sequence

from absl import logging
import jax
import jax.numpy as jnp
import numpy as np

from vgmae_jax.data import transforms
from vgmae_jax.evals import tapvid_datasets
from vgmae_jax.evals import tapvid_metrics
from vgmae_jax.models import vgmae
from vgmae_jax.tracking import baselines
from vgmae_jax.tracking import fit_windows
from vgmae_jax.tracking import flow_fit
from vgmae_jax.tracking import lucas_kanade
from vgmae_jax.tracking import windows
from vgmae_jax.tracking import zero_shot

TrackFn = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
# The fast test-time fit chosen on validation photo videos (docs/log/
# 2026-12-24_motion_fit.md): 5 Gauss-Newton steps per window, weights
# computed once per window, warm starts, 32 windows per call (about 25x
# faster than 80 Adam steps at the same AJ), a per-pair gain and frames
# blurred by sigma = 1 model pixel (docs/log/2026-12-24_real_footage_levers.md).
# `track_video`'s default.
FAST_FIT = {'fit_steps': 5, 'fit_solver': 'gauss_newton',
            'fit_schedule': 'constant', 'fit_coarse_steps': 0,
            'fit_weights_every': 5, 'fit_window_group': 32,
            'fit_warm_start': True, 'fit_gain': True, 'fit_smooth': 1.0}
PROTOCOLS = ('tapvid', 'paper')
TRACKERS = ('zero_shot', 'zero_motion', 'lucas_kanade')
DEFAULT_TRACKERS = ('zero_shot', 'zero_motion')
QUERY_MODES = ('first', 'strided', 'random')


def check_fit_options(*, prefix: str = 'fit_', window_group: int = 1,
                      warm_start: bool = False, camera: Any = None,
                      **settings: Any) -> None:
  """One-line ValueError naming the first bad test-time fit option.

  Args:
    prefix: prepended to each option's name in the message ('fit_' for
      the keyword arguments of `make_gaussian_predictor`, '--config.fit_'
      or '--fit_' for the command lines).
    window_group, warm_start: the grouping options.
    camera: the model's camera (checks the coarse level divides it).
    **settings: steps, lr, solver, schedule, coarse_steps, weights_every,
      gain, smooth (`flow_fit.check_settings`).
  """
  flow_fit.check_settings(prefix=prefix, camera=camera, **settings)
  if (isinstance(window_group, bool) or int(window_group) != window_group
      or int(window_group) < 1):
    raise ValueError(f'{prefix}window_group: expected an integer >= 1, got '
                     f'{window_group!r}')
  if not isinstance(warm_start, (bool, np.bool_)):
    raise ValueError(f'{prefix}warm_start: expected True or False, got '
                     f'{warm_start!r}')


def make_gaussian_predictor(model: Any, params: Any, *,
                            mask_ratio: float = 0.0,
                            seed: int = 0, fit_steps: int = 0,
                            fit_lr: float = flow_fit.DEFAULT_LR,
                            fit_solver: str = 'adam',
                            fit_schedule: str = 'constant',
                            fit_coarse_steps: int = 0,
                            fit_weights_every: int = 0,
                            fit_gain: bool = False,
                            fit_smooth: float = 0.0,
                            fit_window_group: int = 1,
                            fit_warm_start: bool = False,
                            match_lighting: bool = False
                            ) -> windows.PredictFn:
  """Wraps a Video-GMAE model as `predict_gaussians(clip) -> gaussians`.

  Args:
    model: a `models.vgmae.Model`.
    params: its 'params' collection.
    mask_ratio: token mask ratio at inference (0 = the encoder sees every
      token; the paper does not say what it used).
    seed: masking rng seed (used only when mask_ratio > 0; a group call
      draws one mask per window of the batch, so with mask_ratio > 0 its
      masks differ from one-window calls').
    fit_steps: > 0: refit each window's displacements to its frames with
      this many steps (`tracking.flow_fit`; not in the paper).
    fit_lr: that fit's Adam rate (pixels per step).
    fit_solver, fit_schedule, fit_coarse_steps, fit_weights_every,
      fit_gain, fit_smooth: the fit's `flow_fit.FitSettings` (defaults:
      plain Adam).
    fit_window_group: > 1: predict and fit up to this many consecutive
      windows per call (`windows.WindowGroupPredictor`,
      `fit_windows.fit_windows_motion`); 1 = one window at a time.
    fit_warm_start: start each window's fit from its predecessor's fitted
      motion (`fit_windows.warm_start_offsets`; uses the group path, also
      with fit_window_group = 1; no effect without a fit).
    match_lighting: the model sees each window with every frame mapped
      onto the first frame's per-channel mean and spread
      (`transforms.match_lighting`; not in the paper); the fit still
      compares the frames as given.

  Returns:
    Callable float32 [k, S, S, 3] in [0, 1] -> {'means' [k, N, 3], 'scales'
    [N, 3], 'quats' [N, 4], 'opacities' [N], 'colors' [k, N, 3]} (jitted;
    render is dropped), plus 'camera' (per-frame cameras, fields [k]) for a
    model with `camera_motion = 'pose'`; a `windows.WindowGroupPredictor`
    (also callable on one window) when fit_window_group > 1 or a fit is
    warm-started.

  Raises:
    ValueError: on a bad fit option (one line naming its argument), or a
      fit asked of a model with a per-frame camera (the fit moves the
      Gaussians under one shared camera).
  """
  key = jax.random.PRNGKey(seed)
  camera = vgmae.make_camera(model.config)
  fit = dict(steps=fit_steps, lr=fit_lr, solver=fit_solver,
             schedule=fit_schedule, coarse_steps=fit_coarse_steps,
             weights_every=fit_weights_every, gain=fit_gain,
             smooth=fit_smooth)
  check_fit_options(camera=camera, window_group=fit_window_group,
                    warm_start=fit_warm_start, **fit)
  fitting = bool(int(fit_steps) or int(fit_coarse_steps))
  tile_size = int(model.config.render_tile_size)

  if not isinstance(match_lighting, (bool, np.bool_)):
    raise ValueError(f'match_lighting: expected True or False, got '
                     f'{match_lighting!r}')

  @jax.jit
  def predict(params, clips):
    if match_lighting:
      clips = transforms.match_lighting(clips, xp=jnp)
    _, aux = model.apply({'params': params}, clips, train=False,
                         mask_ratio=mask_ratio, rngs={'masking': key})
    g = aux['gaussians']
    out = {k: g[k] for k in ('means', 'scales', 'quats', 'opacities',
                             'colors')}
    if 'camera' in aux:  # per-frame cameras of each window (fields [B, k])
      out['camera'] = aux['camera']
    return out

  if fitting and model.config.camera_motion != 'none':
    raise ValueError(
        f'fit_steps={fit_steps}, fit_coarse_steps={fit_coarse_steps}: the '
        'test-time fit moves the Gaussians under one shared camera; this '
        f"model has model.camera_motion={model.config.camera_motion!r} "
        '(per-frame cameras): track it with fit_steps=0 and '
        'fit_coarse_steps=0')

  if int(fit_window_group) > 1 or (fitting and fit_warm_start):
    def predict_group(clips, shared, carry):
      out = predict(params, jnp.asarray(clips, jnp.float32))
      if not fitting:
        return out, carry
      return fit_windows.fit_windows_motion(
          clips, out, camera, warm_start=bool(fit_warm_start),
          shared=shared, carry=carry, tile_size=tile_size, **fit)

    return windows.WindowGroupPredictor(predict_group, int(fit_window_group))

  def predict_one(clip):
    out = predict(params, jnp.asarray(clip, jnp.float32)[None])
    return jax.tree.map(lambda x: x[0], out)

  if not fitting:
    return predict_one

  def predict_and_fit(clip):
    clip = jnp.asarray(clip, jnp.float32)
    fit_kwargs = dict(fit)
    return flow_fit.fit_window_motion(clip, predict_one(clip), camera,
                                      steps=int(fit_kwargs.pop('steps')),
                                      tile_size=tile_size, **fit_kwargs)

  return predict_and_fit


def make_trackers(names: Sequence[str], *, predictor: Any = None,
                  model_config: Any = None,
                  top_k: int = zero_shot.TOP_K,
                  tau_vis: float = zero_shot.TAU_VIS,
                  beta: float = zero_shot.BETA,
                  flow_source: str = 'render',
                  lk_settings: Mapping[str, Any] | None = None
                  ) -> dict[str, TrackFn]:
  """Builds the named trackers (see module docstring for the interface).

  `lk_settings` are keyword arguments of
  `lucas_kanade.track_lucas_kanade` (window, pyramid, forward-backward
  threshold) for the 'lucas_kanade' tracker.
  """
  trackers = {}
  for name in names:
    if name == 'zero_motion':
      trackers[name] = lambda video, q: baselines.track_zero_motion(
          q, video.shape[0])
    elif name == 'lucas_kanade':
      lucas_kanade.import_cv2()  # fail before any video, with the extra
      trackers[name] = functools.partial(lucas_kanade.track_lucas_kanade,
                                         **dict(lk_settings or {}))
    elif name == 'zero_shot':
      if predictor is None or model_config is None:
        raise ValueError("tracker 'zero_shot' needs a model: pass predictor "
                         'and model_config (a checkpoint)')
      camera = vgmae.make_camera(model_config)
      window = int(model_config.num_frames)

      def zero_shot(video, q, camera=camera, window=window):
        return windows.track_long_video(
            video, q, predictor, camera, window=window, top_k=top_k,
            tau_vis=tau_vis, beta=beta, flow_source=flow_source,
            flow_normalize=bool(model_config.flow_normalize))

      trackers[name] = zero_shot
    else:
      raise ValueError(f'tracker must be one of {TRACKERS}, got {name!r}')
  return trackers


# --------------------------------------------------------------- protocols
def as_eval_example(example: Mapping[str, Any], query_mode: str,
                    resolution: int, index: int = 0) -> dict[str, Any]:
  """Accepts tapnet-layout examples or TAP-Vid pickle-layout videos."""
  if 'query_points' in example:
    return dict(example)
  mode = 'strided' if query_mode == 'random' else query_mode
  name = str(example.get('video_name', f'video/{index}'))
  return tapvid_datasets.convert_example(example, name, mode,
                                         (resolution, resolution))


def unbatch(example):
  """tapnet example -> (video [T,H,W,3] in [0,1], queries, gt tracks, gt occ)."""
  video = (np.asarray(example['video'][0], np.float32) + 1.0) / 2.0
  return (np.clip(video, 0.0, 1.0), np.asarray(example['query_points'][0]),
          np.asarray(example['target_points'][0]),
          np.asarray(example['occluded'][0], bool))


def run_tapvid_protocol(example, track_fn, query_mode):
  """Whole-video tracking; returns the arrays to score (no batch axis)."""
  video, queries, gt_tracks, gt_occ = unbatch(example)
  tracks, occluded = track_fn(video, queries)
  return {'query_points': queries, 'target_points': gt_tracks,
          'gt_occluded': gt_occ, 'pred_tracks': np.asarray(tracks, np.float32),
          'pred_occluded': np.asarray(occluded, bool),
          'metric_mode': 'strided' if query_mode == 'random' else query_mode}


def run_paper_protocol(example, track_fn, window, score_frames):
  """The authors' windowed protocol (module docstring)."""
  video, _, gt_tracks, gt_occ = unbatch(example)
  num_frames = video.shape[0]
  starts = list(range(0, max(num_frames - window, 0) + 1, window))
  out = {k: [] for k in ('query_points', 'target_points', 'gt_occluded',
                         'pred_tracks', 'pred_occluded', 'window_start')}
  for start in starts:
    stop = min(start + window, num_frames)
    keep = ~gt_occ[:, start]
    if not keep.any():
      continue
    xy = gt_tracks[keep, start]
    queries = np.stack([np.zeros(len(xy)), xy[:, 1], xy[:, 0]], -1)
    tracks, occluded = track_fn(video[start:stop], queries.astype(np.float32))
    n = min(score_frames, stop - start)
    out['query_points'].append(queries)
    out['target_points'].append(gt_tracks[keep, start:start + n])
    out['gt_occluded'].append(gt_occ[keep, start:start + n])
    out['pred_tracks'].append(np.asarray(tracks)[:, :n])
    out['pred_occluded'].append(np.asarray(occluded, bool)[:, :n])
    out['window_start'].append(np.full(len(xy), start))
  if not out['query_points']:
    n = min(score_frames, num_frames)
    return {'query_points': np.zeros((0, 3), np.float32),
            'target_points': np.zeros((0, n, 2), np.float32),
            'gt_occluded': np.zeros((0, n), bool),
            'pred_tracks': np.zeros((0, n, 2), np.float32),
            'pred_occluded': np.zeros((0, n), bool),
            'window_start': np.zeros((0,), np.int64), 'metric_mode': 'first'}
  result = {k: np.concatenate(v, axis=0) for k, v in out.items()}
  result['metric_mode'] = 'first'
  return result


def score(result: Mapping[str, Any]) -> dict[str, float]:
  """Per-video TAP-Vid metrics (fractions) of one protocol result."""
  metrics = tapvid_metrics.compute_tapvid_metrics(
      result['query_points'][None], result['gt_occluded'][None],
      result['target_points'][None], result['pred_occluded'][None],
      result['pred_tracks'][None], str(result['metric_mode']))
  return {k: float(v[0]) for k, v in metrics.items()}


def evaluate_examples(examples: Iterable[Mapping[str, Any]],
                      trackers: Mapping[str, TrackFn], *,
                      protocol: str = 'tapvid', query_mode: str = 'strided',
                      resolution: int = 256, window: int = 16,
                      score_frames: int = 5, max_videos: int = -1,
                      on_video: Callable[..., None] | None = None
                      ) -> dict[str, Any]:
  """Runs every tracker on every example under one protocol.

  Args:
    examples: tapnet-layout eval examples (or TAP-Vid pickle-layout videos,
      converted with `query_mode` at `resolution`).
    trackers: name -> TrackFn.
    protocol: 'tapvid' or 'paper'.
    query_mode: 'first', 'strided' or 'random' (Kubric).
    resolution: scoring resolution for pickle-layout inputs.
    window: model window k ('paper' protocol).
    score_frames: frames scored per window ('paper').
    max_videos: stop after this many (-1 = all).
    on_video: optional callback(index, example, {tracker: result}).

  Returns:
    {'header': {...protocol, query_mode, resolution...}, 'rows': {tracker:
    [per-video metric dicts with 'video_name', 'num_queries']}, 'means':
    {tracker: dataset means}}.
  """
  if protocol not in PROTOCOLS:
    raise ValueError(f'protocol must be one of {PROTOCOLS}, got {protocol!r}')
  if query_mode not in QUERY_MODES:
    raise ValueError(f'query_mode must be one of {QUERY_MODES}, got '
                     f'{query_mode!r}')
  rows = {name: [] for name in trackers}
  height = None
  for index, example in enumerate(examples):
    if 0 <= max_videos <= index:
      break
    example = as_eval_example(example, query_mode, resolution, index)
    height = example['video'].shape[2:4]
    results = {}
    for name, track_fn in trackers.items():
      if protocol == 'tapvid':
        result = run_tapvid_protocol(example, track_fn, query_mode)
      else:
        result = run_paper_protocol(example, track_fn, window, score_frames)
      row = {'video_name': str(example.get('video_name', index)),
             'num_queries': int(len(result['query_points'])),
             'num_frames': int(example['video'].shape[1]), **score(result)}
      rows[name].append(row)
      results[name] = result
      logging.info('%s %s AJ %.3f', row['video_name'], name,
                   row['average_jaccard'])
    if on_video is not None:
      on_video(index, example, results)
  means = {}
  for name, name_rows in rows.items():
    if name_rows:
      names = tapvid_metrics.METRIC_NAMES
      means[name] = tapvid_metrics.average_over_videos(
          [{k: v for k, v in r.items() if k in names} for r in name_rows])
  size = 'x'.join(str(int(s)) for s in height) if height is not None else (
      f'{resolution}x{resolution}')
  header = {'protocol': protocol,
            'query_mode': 'window_first' if protocol == 'paper' else
                          query_mode,
            'resolution': size, 'num_videos': len(next(iter(rows.values()),
                                                       [])),
            'window': window if protocol == 'paper' else None,
            'score_frames': score_frames if protocol == 'paper' else None}
  return {'header': header, 'rows': rows, 'means': means}


def run_zero_shot_eval(model: Any, params: Any, model_config: Any,
                       examples: Iterable[Mapping[str, Any]], *,
                       protocol: str = 'tapvid', query_mode: str = 'strided',
                       resolution: int = 256,
                       top_k: int = zero_shot.TOP_K,
                       tau_vis: float = zero_shot.TAU_VIS,
                       beta: float = zero_shot.BETA,
                       flow_source: str = 'render', mask_ratio: float = 0.0,
                       trackers: Sequence[str] = DEFAULT_TRACKERS,
                       extra_trackers: Mapping[str, TrackFn] | None = None,
                       max_videos: int = -1,
                       on_video: Callable[..., None] | None = None
                       ) -> dict[str, Any]:
  """Zero-shot tracker and zero-motion baseline side by side.

  Args:
    model, params, model_config: a Video-GMAE module, its params and its
      `config.model`.
    examples: eval examples (see `evaluate_examples`).
    protocol, query_mode, resolution, max_videos, on_video: see
      `evaluate_examples`.
    top_k, tau_vis, beta, flow_source: tracker settings.
    mask_ratio: inference mask ratio (0 = full video).
    trackers: which trackers to run.
    extra_trackers: more name -> TrackFn scored on the same videos (e.g.
      another model's zero-shot tracker).

  Returns:
    `evaluate_examples` output; `means['zero_shot']` and
    `means['zero_motion']` hold the dataset-mean metrics (fractions).
  """
  predictor = None
  if 'zero_shot' in trackers:
    predictor = make_gaussian_predictor(model, params, mask_ratio=mask_ratio)
  fns = make_trackers(trackers, predictor=predictor, model_config=model_config,
                      top_k=top_k, tau_vis=tau_vis, beta=beta,
                      flow_source=flow_source)
  fns.update(extra_trackers or {})
  return evaluate_examples(
      examples, fns, protocol=protocol, query_mode=query_mode,
      resolution=resolution, window=int(model_config.num_frames),
      max_videos=max_videos, on_video=on_video)
