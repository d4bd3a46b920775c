"""Readout inference: the model from its config, loading, whole-video tracks
and held-out TAP-Vid scoring.

`create_model(config)` builds the TrackingModel of a readout config and
`load_readout(checkpoint)` restores a trained one (params only, no trainer).
`predict_readout(model, params, video, query_points)` is the tracker the
evaluator calls (`protocols` TrackFn interface: video [T, H, W, 3] at the
scoring resolution, queries (t, y, x) raster pixels of it, tracks (x, y)
pixels and occlusion flags back). `make_readout_tracker(model, params)` binds
it.

Long videos are chained over overlapping model windows exactly as the
zero-shot tracker does (`vgmae_jax.tracking.windows`: the same
`window_starts`, stride k - 1, last window shifted to end at T - 1, the same
home-window / forward / backward hand-over rules and the same query-count
buckets): a query is tracked in its home window (queries may sit on any frame
of a window), its position on the last (first) frame of a window becomes the
query of the next (previous) window, and the hand-over frame keeps the value
of the window that reached it. Each window is resized to the model's S x S
(bilinear, antialiased); (x, y) scale by S / W, S / H and back exactly.
Occluded = occlusion probability > 0.5.
"""
import functools
from typing import Any, Callable, Iterable, Mapping

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from vgmae_jax.data import photo_sets
from vgmae_jax.evals import loading
from vgmae_jax.evals import protocols
from vgmae_jax.evals import tapvid_datasets
from vgmae_jax.models import readout
from vgmae_jax.tracking import windows
from vgmae_jax.train import checkpointing

TrackFn = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def _readout_only(module, tokens, queries):
  return module.readout(tokens, queries)


@functools.lru_cache(maxsize=16)
def _jitted(model: readout.TrackingModel):
  """(encode(params, clip [1,k,S,S,3]), decode(params, tokens, q [1,Q,3]))."""
  encode = jax.jit(lambda p, clip: model.apply({'params': p}, clip,
                                               method='encode'))
  decode = jax.jit(lambda p, tok, q: model.apply({'params': p}, tok, q,
                                                 method=_readout_only))
  return encode, decode


def _decode_window(model: readout.TrackingModel, params: Any, tokens: Any,
                   query_points: np.ndarray, bucket: int
                   ) -> tuple[np.ndarray, np.ndarray]:
  """Readout of one window's tokens for [Q, 3] (t, y, x) pixel queries,
  padded to `bucket` queries (no recompile per Q): tracks [Q, k, 2] pixels,
  occluded [Q, k]."""
  k, size = int(model.config.num_frames), int(model.config.image_size)
  _, decode = _jitted(model)
  q = windows.pad_queries(query_points, bucket, (0.0, size / 2.0, size / 2.0))
  q = readout.normalize_queries(q, k, size, size)
  out = jax.device_get(decode(params, tokens, q[None]))
  n = len(query_points)
  return (np.asarray(out['tracks'][0, :n]) * size,
          np.asarray(out['occlusion_logit'][0, :n]) > 0.0)


def predict_readout(model: readout.TrackingModel, params: Any, video: Any,
                    query_points: Any, *, min_bucket: int = 16
                    ) -> tuple[np.ndarray, np.ndarray]:
  """Readout tracks for a whole video (chained windows, module docstring).

  Args:
    model: a `readout.TrackingModel` (its config gives k and S).
    params: its 'params' collection.
    video: [T, H, W, 3] uint8 or float in [0, 1] (numpy or jax), any size.
    query_points: [Q, 3] (t, y, x): t a frame index, (x, y) raster pixels of
      the H x W frames.
    min_bucket: smallest padded query count (query counts are padded to
      powers of two so a new Q does not recompile).

  Returns:
    tracks: float32 [Q, T, 2] (x, y) raster pixels of the H x W frames.
    occluded: bool [Q, T].

  Raises:
    ValueError: malformed video or queries.
  """
  num_frames, height, width, query_points, query_t = (
      windows.check_video_and_queries(video, query_points))
  k, size = int(model.config.num_frames), int(model.config.image_size)
  to_model = np.asarray([size / width, size / height], np.float32)
  encode, _ = _jitted(model)
  bucket = windows.bucket_size(len(query_points), min_bucket)
  starts = windows.window_starts(num_frames, k)
  cache = {}

  def tokens_of(w):
    if w not in cache:
      clip = np.asarray(video[starts[w]:starts[w] + k])
      clip = (clip.astype(np.float32) / 255.0 if clip.dtype == np.uint8
              else clip.astype(np.float32))
      if len(clip) < k:  # short video: repeat the last frame
        clip = np.concatenate([clip, np.repeat(clip[-1:], k - len(clip), 0)])
      clip = windows.resize_video(jnp.asarray(clip), height=size, width=size)
      cache[w] = encode(params, clip[None])
    return cache[w]

  def run(w, local_t, xy):
    q = np.stack([local_t.astype(np.float32), xy[:, 1], xy[:, 0]], -1)
    return _decode_window(model, params, tokens_of(w), q, bucket)

  tracks, occluded = windows.chain_windows(num_frames, k, query_t,
                                   query_points[:, [2, 1]] * to_model, run)
  return (tracks / to_model).astype(np.float32), occluded


def predict_window(model: readout.TrackingModel, params: Any, clip: Any,
                   query_points: Any, *, min_bucket: int = 16
                   ) -> tuple[np.ndarray, np.ndarray]:
  """The readout on one window at the model's own size (no chaining).

  Args:
    model: a `readout.TrackingModel` (window k, size S).
    params: its 'params' collection.
    clip: float [k, S, S, 3] in [0, 1].
    query_points: [Q, 3] (t, y, x): t a frame of the window, (x, y) raster
      pixels of the S x S frames.
    min_bucket: smallest padded query count (as in `predict_readout`).

  Returns:
    tracks float32 [Q, k, 2] (x, y) pixels, occluded bool [Q, k].
  """
  k, size = int(model.config.num_frames), int(model.config.image_size)
  clip = jnp.asarray(clip, jnp.float32)
  if clip.shape != (k, size, size, 3):
    raise ValueError(f'clip: expected [{k}, {size}, {size}, 3] in [0, 1], got '
                     f'{tuple(clip.shape)}')
  query_points = np.asarray(query_points, np.float32)
  if query_points.ndim != 2 or query_points.shape[1] != 3:
    raise ValueError(f'query_points: expected [Q, 3] (t, y, x), got '
                     f'{query_points.shape}')
  encode, _ = _jitted(model)
  return _decode_window(model, params, encode(params, clip[None]),
                        query_points,
                        windows.bucket_size(len(query_points), min_bucket))


def make_readout_tracker(model: readout.TrackingModel,
                         params: Any) -> TrackFn:
  """`predict_readout` bound to a model: track_fn(video, query_points)."""
  return functools.partial(predict_readout, model, params)


def create_eval_examples(eval_config: ml_collections.ConfigDict
                         ) -> list[dict[str, Any]]:
  """Held-out evaluation examples (tapnet layout) for `config.eval`.

  'synthetic': eval-split videos 0..num_videos-1 generated at
  eval.synthetic_resolution (camera pan and texture scale from
  eval.synthetic_camera_pan / synthetic_texture_scale, as the training data)
  and resized to eval.resolution for scoring (disjoint seeds from training);
  'photos': videos of split eval.photo_split ('validation' | 'extra' |
  'test') with the eval.photo_* fields (`photo_sets.photo_eval_videos`);
  'davis' / 'kinetics': the TAP-Vid pickles (eval.davis_path /
  eval.kinetics_path); 'kubric': tfds MOVi-E from
  eval.kubric_data_dir, split eval.kubric_split (query_mode 'random' is the
  reference Kubric protocol). The list is materialised so several trackers
  and models see the same examples (keep num_videos small for big sets).
  """
  e = eval_config
  res = (e.resolution, e.resolution)
  mode = 'strided' if e.protocol == 'paper' else e.query_mode
  num = None if e.num_videos < 0 else e.num_videos
  if e.dataset == 'photos':
    videos = photo_sets.photo_eval_videos(e, e.photo_split,
                                          num_videos=-1 if num is None else num)
    return list(tapvid_datasets.create_synthetic_dataset(videos, mode, res))
  if e.dataset == 'synthetic':
    videos = tapvid_datasets.synthetic_eval_videos(
        tapvid_datasets.SYNTHETIC_EVAL_ALL if num is None else num,
        num_frames=e.synthetic_num_frames,
        resolution=e.synthetic_resolution, num_points=e.synthetic_num_points,
        camera_pan=e.synthetic_camera_pan,
        texture_scale=e.synthetic_texture_scale)
    return list(tapvid_datasets.create_synthetic_dataset(videos, mode, res))
  if e.dataset == 'davis':
    examples = tapvid_datasets.create_davis_dataset(e.davis_path, mode, res)
  elif e.dataset == 'kinetics':
    examples = tapvid_datasets.create_kinetics_dataset(e.kinetics_path, mode,
                                                       res)
  elif e.dataset == 'kubric':
    examples = tapvid_datasets.create_kubric_dataset(
        e.kubric_data_dir, e.kubric_split, mode, res, max_videos=num)
  else:
    raise ValueError(f'config.eval.dataset: expected synthetic|photos|davis|'
                     f'kinetics|kubric, got {e.dataset!r}')
  return [ex for _, ex in zip(range(num or 10**9), examples)]


def evaluate_trackers(eval_config: ml_collections.ConfigDict,
                      trackers: Mapping[str, TrackFn],
                      examples: Iterable[Mapping[str, Any]], *,
                      window: int) -> dict[str, Any]:
  """`protocols.evaluate_examples` under `config.eval`'s protocol."""
  e = eval_config
  return protocols.evaluate_examples(
      examples, trackers, protocol=e.protocol, query_mode=e.query_mode,
      resolution=e.resolution, window=window,
      score_frames=e.paper_score_frames)


def evaluate_readout(config: ml_collections.ConfigDict, model: Any,
                     params: Any, *, examples: Any = None,
                     with_baseline: bool = True) -> dict[str, Any]:
  """Readout (and zero-motion) metrics on the held-out examples.

  Returns:
    The `protocols.evaluate_examples` dict: 'header', 'rows', 'means'
    ({'readout': {...}, 'zero_motion': {...}}, fractions).
  """
  if examples is None:
    examples = create_eval_examples(config.eval)
  trackers = {'readout': make_readout_tracker(model, params)}
  if with_baseline:
    trackers.update(protocols.make_trackers(['zero_motion']))
  return evaluate_trackers(config.eval, trackers, examples,
                           window=int(config.model.num_frames))


# The fields that fix the encoder's parameters (checked against a
# checkpoint's stored config), and those that only say how it runs.
ENCODER_FIELDS = ('variant', 'image_size', 'patch_size', 'num_frames',
                  'time_embedding', 'encoder_positions')
RUN_FIELDS = ('dropout', 'attention', 'remat', 'scan_layers', 'dtype')


def encoder_config(model_config: Any) -> ml_collections.FrozenConfigDict:
  """The encoder and run fields of a pretraining `config.model`."""
  return ml_collections.FrozenConfigDict(
      {k: model_config[k] for k in ENCODER_FIELDS + RUN_FIELDS})


def create_model(config: ml_collections.ConfigDict) -> readout.TrackingModel:
  """The TrackingModel of `config` (mode, model, readout fields)."""
  if config.mode not in ('frozen', 'finetune'):
    raise ValueError(f"config.mode: expected 'frozen' or 'finetune', got "
                     f'{config.mode!r}')
  r = config.readout
  return readout.TrackingModel(
      encoder_config(config.model), frozen=config.mode == 'frozen',
      num_heads=r.num_heads, fourier_dim=r.fourier_dim,
      fourier_scale=r.fourier_scale, position_head=r.position_head,
      num_blocks=int(r.num_blocks), query_token=bool(r.query_token),
      frame_tokens=bool(r.frame_tokens),
      fourier_form=r.fourier_form, query_time=r.query_time,
      query_hidden=int(r.query_hidden), token_embed=r.token_embed,
      norm_eps=float(r.norm_eps), mlp_residual=bool(r.mlp_residual))


def load_readout(checkpoint: str, *, step: int = -1
                 ) -> tuple[ml_collections.ConfigDict, readout.TrackingModel,
                            Any]:
  """Restores a trained readout for inference (the evaluator's loader).

  Only the params are restored (no optimiser state, no trainer import).

  Args:
    checkpoint: a readout workdir (with checkpoints/), its checkpoint dir,
      or a release `.npz` whose `.json` sidecar holds the readout config
      (e.g. `tools.convert_authors` of the authors' finetuned file).
    step: checkpoint step, -1 = the newest that passes its integrity check
      (directories only).

  Returns:
    (readout config, TrackingModel, params) on one device; use with
    `predict_readout(model, params, video, query_points)`.

  Raises:
    FileNotFoundError / ValueError: a missing file or sidecar.
  """
  if checkpoint.endswith('.npz'):
    config = loading.read_stored_readout_config(
        loading.read_sidecar(checkpoint))
    params = jax.tree.map(jnp.asarray, checkpointing.load_npz(checkpoint))
    return config, create_model(config), params
  with checkpointing.Checkpointer(
      checkpointing.checkpoint_directory(checkpoint), read_only=True) as ckpt:
    wanted = ckpt.usable_step(None if step < 0 else step)  # integrity-checked
    config = loading.read_stored_readout_config(
        ckpt.restore_meta(wanted)['config'])
    model = create_model(config)
    m = config.model
    video = jnp.zeros((1, m.num_frames, m.image_size, m.image_size, 3),
                      jnp.float32)
    queries = jnp.zeros((1, config.data.num_tracks, 3), jnp.float32)
    params = ckpt.restore_params(loading.abstract_params(
        lambda rng: model.init({'params': rng}, video, queries)['params']),
        wanted)
  return config, model, params
