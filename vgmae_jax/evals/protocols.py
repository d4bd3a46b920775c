"""Tracking evaluation library: model loading, trackers, protocols, scoring.

A tracker is a callable `track_fn(video, query_points) -> (tracks, occluded)`
with video float32 [T, H, W, 3] in [0, 1] at the scoring resolution,
query_points [Q, 3] (t, y, x) and outputs [Q, T, 2] (x, y) / [Q, T] bool in
the same raster pixels. `make_trackers` builds 'zero_shot' (model windows
chained by `tracking.windows`), 'zero_motion' (`tracking.baselines`) and
'lucas_kanade' (classical pyramidal LK, `tracking.lucas_kanade`; needs the
`lk` extra); a readout tracker plugs in the same way.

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

Model loading (`load_model`) and the Gaussian predictor import no
TensorFlow, so `track_video` can use them.
"""
import functools
import inspect
import json
import os
from typing import Any, Callable, Iterable, Mapping, Sequence

from absl import logging
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from vgmae_jax import checkpointing
from vgmae_jax import config_files
from vgmae_jax import evals
from vgmae_jax import models
from vgmae_jax import sharding
from vgmae_jax.data import photo_scenes
from vgmae_jax.evals import tapvid_datasets
from vgmae_jax.models import vgmae
from vgmae_jax.tracking import baselines
from vgmae_jax.tracking import lucas_kanade
from vgmae_jax.tracking import windows
from vgmae_jax.tracking import zero_shot

TrackFn = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
PROTOCOLS = ('tapvid', 'paper')
TRACKERS = ('zero_shot', 'zero_motion', 'lucas_kanade')
DEFAULT_TRACKERS = ('zero_shot', 'zero_motion')
QUERY_MODES = ('first', 'strided', 'random')


# ------------------------------------------------------------- model loading
def load_pretrain_config(spec: str) -> ml_collections.ConfigDict:
  """'configs/pretrain.py:tiny' -> that file's get_config('tiny').

  Raises:
    FileNotFoundError: no such file (`config_files.resolve`).
  """
  return config_files.load_config(spec)


def read_stored_config(stored: Mapping[str, Any]
                       ) -> ml_collections.ConfigDict:
  """A checkpoint's stored pretraining config, in today's fields.

  Configs written before the photo videos had one route chose them with
  data.synthetic_scene = 'photos' (sizes in data.synthetic_*, the
  generator's default ranges); they are read as the same videos under
  data.dataset = 'photos' (data.photo_*). data.synthetic_scene = 'shapes'
  was the synthetic set: the field is dropped.

  Raises:
    ValueError: a data.synthetic_scene other than 'shapes' / 'photos'.
  """
  config = ml_collections.ConfigDict(stored)
  data = config.get('data')
  if data is None or 'synthetic_scene' not in data:
    return config
  scene = data.synthetic_scene
  if scene not in ('shapes', 'photos'):
    raise ValueError(f'stored config: data.synthetic_scene={scene!r} is not '
                     "a generator this code has ('shapes' | 'photos')")
  fields = data.to_dict()
  del fields['synthetic_scene']
  if scene == 'photos' and fields['dataset'] == 'synthetic':
    defaults = inspect.signature(photo_scenes.generate_video).parameters
    fields.update({f'photo_{name}': defaults[name].default
                   for name in photo_scenes.GENERATOR_FIELDS})
    fields.update(
        dataset='photos', photo_resolution=fields['synthetic_resolution'],
        photo_num_frames=fields['synthetic_num_frames'],
        photo_num_points=fields.get('synthetic_num_points', 256),
        photo_num_train=fields['synthetic_num_train'],
        photo_num_eval=fields['synthetic_num_eval'])
  config.data = ml_collections.ConfigDict(fields)
  return config


def load_model(checkpoint: str, *, step: int = -1,
               pretrain_config: str = '') -> tuple[Any, Any, Any]:
  """Restores (pretrain config, model, params) from a checkpoint.

  Args:
    checkpoint: a checkpoint directory (`checkpointing.Checkpointer`), a
      training workdir holding `checkpoints/`, or a flat `.npz` of params
      (`checkpointing.export_npz`).
    step: checkpoint step, -1 = newest (directories only).
    pretrain_config: 'path.py[:arg]' building the pretraining config; needed
      for `.npz` files (unless `<file>.json` holds the config), otherwise it
      overrides the config stored in the checkpoint.

  Returns:
    (config, model, params): the pretraining ConfigDict, the flax module and
    its 'params' collection (host-placed jax arrays).

  Raises:
    FileNotFoundError / ValueError: missing checkpoint or config.
  """
  config = load_pretrain_config(pretrain_config) if pretrain_config else None
  if checkpoint.endswith('.npz'):
    if not os.path.isfile(checkpoint):
      raise FileNotFoundError(f'checkpoint .npz not found: {checkpoint!r}')
    sidecar = checkpoint[:-4] + '.json'
    if config is None and os.path.isfile(sidecar):
      with open(sidecar) as f:
        config = read_stored_config(json.load(f))
    if config is None:
      raise ValueError(f'checkpoint {checkpoint!r} is an .npz without a '
                       f'config: pass pretrain_config (e.g. '
                       f"'configs/pretrain.py:tiny') or write {sidecar!r}")
    params = jax.tree.map(jnp.asarray, checkpointing.load_npz(checkpoint))
  else:
    directory = checkpoint
    if os.path.isdir(os.path.join(checkpoint, 'checkpoints')):
      directory = os.path.join(checkpoint, 'checkpoints')
    with checkpointing.Checkpointer(directory, read_only=True) as ckpt:
      wanted = None if step < 0 else step
      if config is None:
        config = read_stored_config(ckpt.restore_meta(wanted)['config'])
      model = models.create_model(config.model_name, config.model)
      params = ckpt.restore_params(_abstract_params(model, config.model),
                                   wanted)
    return config, model, params
  model = models.create_model(config.model_name, config.model)
  return config, model, params


def _abstract_params(model: Any, model_config: ml_collections.ConfigDict
                     ) -> Any:
  """The model's params as ShapeDtypeStructs, replicated on one device.

  The restore target of `load_model` for checkpoint directories: built from
  the model alone (no optimiser state), so loading needs no trainer.
  """
  m = model_config
  video = jax.ShapeDtypeStruct((1, m.num_frames, m.image_size, m.image_size,
                                3), jnp.float32)

  def init(rng):
    keys = jax.random.split(rng, 3)  # the 'params' and the model's streams
    rngs = {'params': keys[0], 'masking': keys[1], 'dropout': keys[2]}
    return model.init(rngs, jnp.zeros(video.shape, video.dtype),
                      train=False)['params']

  abstract = jax.eval_shape(init, jax.ShapeDtypeStruct((2,), jnp.uint32))
  replicated = sharding.replicated_sharding(
      sharding.make_mesh(jax.devices()[:1]))
  return checkpointing.abstract_with_shardings(
      abstract, jax.tree.map(lambda _: replicated, abstract))


def make_gaussian_predictor(model: Any, params: Any, *,
                            mask_ratio: float = 0.0,
                            seed: int = 0) -> windows.PredictFn:
  """Wraps a Video-GMAE model as `predict_gaussians(clip) -> gaussians`.

  Args:
    model: a `models.vgmae.Model`.
    params: its 'params' collection.
    mask_ratio: token mask ratio at inference (0 = the encoder sees every
      token; the paper does not say what it used).
    seed: masking rng seed (used only when mask_ratio > 0).

  Returns:
    Callable float32 [k, S, S, 3] in [0, 1] -> {'means' [k, N, 3], 'scales'
    [N, 3], 'quats' [N, 4], 'opacities' [N]} (jitted; render is dropped).
  """
  key = jax.random.PRNGKey(seed)

  @jax.jit
  def predict(params, clip):
    _, aux = model.apply({'params': params}, clip[None], train=False,
                         mask_ratio=mask_ratio, rngs={'masking': key})
    g = aux['gaussians']
    return {'means': g['means'][0], 'scales': g['scales'][0],
            'quats': g['quats'][0], 'opacities': g['opacities'][0]}

  return lambda clip: predict(params, jnp.asarray(clip, jnp.float32))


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
            tau_vis=tau_vis, beta=beta, flow_source=flow_source)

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
  metrics = evals.compute_tapvid_metrics(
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
      names = evals.tapvid_metrics.METRIC_NAMES
      means[name] = evals.average_over_videos(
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
