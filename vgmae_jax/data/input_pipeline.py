"""Pretraining input pipeline: numpy batches, deterministic, exactly resumable.

`create_pretrain_iterator(config, seed=..., start_step=k)` yields
{'video': float32 [B_local, T, H, W, 3] in [0, 1]} with B_local =
config.batch_size // process_count, T = config.model.num_frames and
H = W = config.model.image_size. TensorFlow never reaches the caller.

Sampling ('synthetic', 'photos', 'video_files' and 'clip_shards': random
access by position; 'photos' are the real-photo videos of `photo_sets`,
held-out clips from their validation split). The global example stream is a
sequence of positions g = 0, 1, 2, ...; step s consumes positions
[s * B, (s + 1) * B) of it (B = config.batch_size) and host p takes its slice
of B_local; position g maps to an example of a seeded per-epoch permutation
and draws its clip start from its own generator (the rule is
`positions`). So the batch of step s is a pure function of (seed, s, process
index, process count): `start_step=k` yields exactly the batches the
uninterrupted iterator yields from step k on (the checkpoint only needs the
step), hosts of one step never share an example (while B <= N), and every
example is seen once per epoch. This is big_vision's "cache raw, shuffle,
repeat, map, batch" with the shuffle and the repeat done by the epoch
permutations: raw uint8 videos are cached in memory (synthetic, photos) or
decoded per clip from files (`file_batches`: mp4s through FFmpeg, or the
clip's JPEGs from pre-decoded ArrayRecord shards), then mapped (clip, resize,
to float) and batched. A video that cannot be read is replaced by a
deterministic fallback draw, so batches stay full.

'kubric' streams tfds MOVi-E through tf.data (per-host split by
`tfds.split_for_jax_process`, seeded shuffle, repeat, map, batch); it resumes
exactly by skipping start_step * B_local examples of the seeded stream, which
re-reads (but does not map) the skipped examples.
"""
from __future__ import annotations

import functools
import logging
import queue
import threading
from typing import Any, Callable, Iterator

import numpy as np

from vgmae_jax.data import file_batches
from vgmae_jax.data import photo_sets
from vgmae_jax.data import positions
from vgmae_jax.data import synthetic_builder
from vgmae_jax.data import transforms

DATASETS = ('synthetic', 'photos', 'video_files', 'clip_shards', 'kubric')
logger = logging.getLogger(__name__)


# ------------------------------------------------------------------ helpers
def _process(process_index, process_count) -> tuple[int, int]:
  if process_index is None or process_count is None:
    import jax  # pylint: disable=g-import-not-at-top
    process_index = jax.process_index() if process_index is None else (
        process_index)
    process_count = jax.process_count() if process_count is None else (
        process_count)
  if not 0 <= process_index < process_count:
    raise ValueError(f'process_index must be in [0, {process_count}), got '
                     f'{process_index}')
  return int(process_index), int(process_count)


def _check_dataset(config):
  if config.data.dataset not in DATASETS:
    raise ValueError(f'config.data.dataset must be one of {DATASETS}, got '
                     f'{config.data.dataset!r}')


def _hide_gpus_from_tf():
  """TF is only an input library here: keep it off the accelerators."""
  import tensorflow as tf  # pylint: disable=g-import-not-at-top
  try:
    tf.config.set_visible_devices([], 'GPU')
  except RuntimeError:  # already initialised
    pass
  return tf


def _produce(batch_fn, step, out: queue.Queue, stop: threading.Event):
  """Background producer: puts (step, batch, error) in step order."""
  while not stop.is_set():
    try:
      item = (step, batch_fn(step), None)
    except Exception as e:  # pylint: disable=broad-except
      item = (step, None, e)
    while not stop.is_set():
      try:
        out.put(item, timeout=0.5)
        break
      except queue.Full:
        continue
    if item[2] is not None:
      return
    step += 1


class PretrainIterator:
  """Iterator of numpy batches; `step` is the step of the next batch.

  Batches are computed by `batch_fn(step)` in a background thread, up to
  `prefetch` steps ahead, strictly in step order (`prefetch=0`: computed in
  `__next__`). `close()` (or dropping the iterator) stops the thread.
  """

  def __init__(self, batch_fn: Callable[[int], dict[str, np.ndarray]],
               start_step: int, prefetch: int = 2):
    self._batch_fn = batch_fn
    self.step = int(start_step)
    self._queue = queue.Queue(maxsize=max(prefetch, 1))
    self._stop = threading.Event()
    self._thread = None
    if prefetch > 0:
      # The thread must not reference `self`, so that dropping the iterator
      # runs __del__ and stops it.
      self._thread = threading.Thread(
          target=_produce, args=(batch_fn, self.step, self._queue, self._stop),
          daemon=True)
      self._thread.start()

  def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
    return self

  def __next__(self) -> dict[str, np.ndarray]:
    if self._thread is None:
      batch = self._batch_fn(self.step)
    else:
      step, batch, error = self._queue.get()
      assert step == self.step, (step, self.step)
      if error is not None:
        raise error
    self.step += 1
    return batch

  def close(self):
    self._stop.set()

  def __del__(self):
    self._stop.set()


# ---------------------------------------------------------------- synthetic
def _synthetic_kwargs(config) -> dict[str, Any]:
  d = config.data
  return dict(resolution=d.synthetic_resolution,
              num_frames=d.synthetic_num_frames,
              num_train=d.synthetic_num_train, num_eval=d.synthetic_num_eval,
              camera_pan=d.synthetic_camera_pan,
              texture_scale=d.synthetic_texture_scale)


@functools.lru_cache(maxsize=4)
def _synthetic_videos(split: str, data_dir: str, image_size: int,
                      process_index: int | None, **kwargs) -> np.ndarray:
  """uint8 [V, T_gen, S, S, 3]: the split in memory, resized to S once."""
  videos = synthetic_builder.load_synthetic_arrays(
      split, data_dir=data_dir or None, process_index=process_index,
      **kwargs)['video']
  if videos.shape[2:4] != (image_size, image_size):
    videos = np.stack([transforms.resize(v, image_size) for v in videos])
    videos.setflags(write=False)
  logger.info('Synthetic %s split in memory: %s, %.1f MB', split,
              videos.shape, videos.nbytes / 2**20)
  return videos


def _memory_videos(config, split, data_dir, image_size, process_index):
  """uint8 [V, T_gen, S, S, 3] of dataset 'synthetic' or 'photos' (split
  'train' or 'eval': the held-out split, for photos 'validation')."""
  if config.data.dataset == 'photos':
    photo_split = 'validation' if split == 'eval' else split
    return photo_sets.training_videos(config.data, photo_split, image_size,
                                      data_dir=data_dir,
                                      process_index=process_index)
  return _synthetic_videos(split, data_dir, image_size, process_index,
                           **_synthetic_kwargs(config))


def _synthetic_batch_fn(config, *, split, seed, process_index, process_count,
                        data_dir):
  videos = _memory_videos(config, split, data_dir, config.model.image_size,
                          process_index)
  num, total = videos.shape[0], videos.shape[1]
  t, stride = config.model.num_frames, config.data.frame_stride
  if positions.clip_span(t, stride) > total:
    raise ValueError(
        f'config.model.num_frames={t} with frame_stride={stride} needs '
        f'{positions.clip_span(t, stride)} frames; {config.data.dataset} videos have '
        f'{total}')
  b_local = positions.local_batch_size(config, process_count)

  def clip(position):
    rng = positions.position_rng(seed, position)
    video = videos[positions.example_index(seed, position, num)]
    start = int(rng.integers(total - positions.clip_span(t, stride) + 1))
    return transforms.temporal_sample(video, t, start, stride)

  def batch_fn(step):
    first = positions.first_position(config, step, process_index,
                                     process_count)
    clips = [clip(g) for g in range(first, first + b_local)]
    return {'video': transforms.to_float(np.stack(clips))}

  return batch_fn


# ------------------------------------------------------------------- kubric
def _kubric_dataset(config, *, split, seed, process_index, process_count,
                    train):
  from vgmae_jax.data import kubric  # pylint: disable=g-import-not-at-top
  import tensorflow_datasets as tfds  # pylint: disable=g-import-not-at-top
  if not config.data.data_dir:
    raise ValueError("config.data.data_dir must hold movi_e for dataset "
                     "'kubric'")
  host_split = tfds.split_for_jax_process(
      split, process_index=process_index, process_count=process_count)
  return kubric.create_kubric_pretrain_dataset(
      config.data.data_dir, split=host_split,
      num_frames=config.model.num_frames, image_size=config.model.image_size,
      random_start=train, shuffle_files=train, seed=seed)


def _kubric_iterator(config, *, split, seed, process_index, process_count,
                     start_step):
  tf = _hide_gpus_from_tf()
  b_local = positions.local_batch_size(config, process_count)
  ds = _kubric_dataset(config, split=split, seed=seed,
                       process_index=process_index,
                       process_count=process_count, train=True)
  ds = ds.shuffle(config.data.shuffle_buffer, seed=seed).repeat()
  ds = ds.enumerate().skip(start_step * b_local)

  def prepare(unused_position, example):
    return {'video': transforms.to_float(example['video'])}

  ds = ds.map(prepare, num_parallel_calls=tf.data.AUTOTUNE,
              deterministic=True)
  ds = ds.batch(b_local, drop_remainder=True).prefetch(2)
  numpy_iter = iter(ds.as_numpy_iterator())
  return PretrainIterator(lambda step: next(numpy_iter), start_step,
                          prefetch=0)


# --------------------------------------------------------------- public API
def create_pretrain_iterator(config, *, split: str = 'train', seed: int,
                             process_index: int | None = None,
                             process_count: int | None = None,
                             start_step: int = 0,
                             data_dir: str | None = None,
                             prefetch: int = 2) -> PretrainIterator:
  """Returns the (infinite) iterator of this host's training batches.

  Args:
    config: the pretraining config (`configs/pretrain.py`); reads batch_size,
      model.num_frames, model.image_size and config.data.
    split: 'train' (or 'eval' to iterate held-out data the same way: the
      held-out files, synthetic split 'eval', photo split 'validation').
    seed: non-negative int; the whole stream is a function of it.
    process_index, process_count: this host (default jax.process_index() /
      jax.process_count()).
    start_step: first step to yield (resume from a checkpoint at this step).
    data_dir: overrides config.data.data_dir. For 'synthetic', an empty data
      dir generates the videos in memory (identical to the tfds build);
      otherwise the tfds dataset is built there (process 0) and read.
    prefetch: batches computed ahead in a background thread (0 = none).

  Returns:
    A `PretrainIterator` yielding {'video': float32 [B_local, T, H, W, 3] in
    [0, 1]}; its `.step` is the step of the next batch.

  Raises:
    ValueError: bad dataset name, batch size not divisible by the process
      count, negative seed / start_step, or clips longer than the videos.
  """
  _check_dataset(config)
  if int(seed) < 0 or int(start_step) < 0:
    raise ValueError(f'seed and start_step must be >= 0, got {seed} and '
                     f'{start_step}')
  seed, start_step = int(seed), int(start_step)
  process_index, process_count = _process(process_index, process_count)
  positions.local_batch_size(config, process_count)
  kwargs = dict(split=split, seed=seed, process_index=process_index,
                process_count=process_count)
  dataset = config.data.dataset
  if dataset == 'kubric':
    return _kubric_iterator(config, start_step=start_step, **kwargs)
  if dataset in ('synthetic', 'photos'):
    data_dir = config.data.data_dir if data_dir is None else data_dir
    batch_fn = _synthetic_batch_fn(config, data_dir=data_dir, **kwargs)
  else:  # file_batches.DATASETS
    batch_fn = file_batches.batch_fn(config, **kwargs)
  return PretrainIterator(batch_fn, start_step, prefetch=prefetch)


def create_eval_clips(config, num_clips: int, *,
                      data_dir: str | None = None) -> np.ndarray:
  """Returns fixed held-out clips, float32 [num_clips, T, H, W, 3] in [0, 1].

  The same on every host and every call. 'synthetic': eval-split video i mod
  V (disjoint seeds from training), frames 0..T-1 on the first pass over the
  V videos, a fixed random start on later passes. 'video_files' /
  'clip_shards': the central clip of each video of config.data.eval_video_glob
  / eval_clip_shards_dir (unreadable ones skipped; `file_batches.eval_clips`).
  'kubric': the first clips of split 'validation'.

  Args:
    config: the pretraining config.
    num_clips: >= 1.
    data_dir: as in `create_pretrain_iterator`.
  """
  _check_dataset(config)
  if num_clips < 1:
    raise ValueError(f'num_clips must be >= 1, got {num_clips}')
  t, size = config.model.num_frames, config.model.image_size
  stride = config.data.frame_stride
  dataset = config.data.dataset
  if dataset in ('synthetic', 'photos'):
    data_dir = config.data.data_dir if data_dir is None else data_dir
    videos = _memory_videos(config, 'eval', data_dir or '', size, None)
    total, span = videos.shape[1], positions.clip_span(t, stride)
    if span > total:
      raise ValueError(f'config.model.num_frames={t} (stride {stride}) '
                       f'exceeds the {total} {dataset} frames')
    rng = np.random.default_rng([0, 4])
    clips = []
    for i in range(num_clips):
      start = 0 if i < len(videos) else int(rng.integers(total - span + 1))
      clips.append(transforms.temporal_sample(videos[i % len(videos)], t,
                                              start, stride))
    return transforms.to_float(np.stack(clips))
  if dataset in file_batches.DATASETS:
    return file_batches.eval_clips(config, num_clips)
  _hide_gpus_from_tf()
  ds = _kubric_dataset(config, split='validation', seed=0, process_index=0,
                       process_count=1, train=False)
  clips = [ex['video'] for ex in ds.take(num_clips).as_numpy_iterator()]
  if len(clips) < num_clips:
    raise ValueError(f'kubric validation has {len(clips)} clips, '
                     f'{num_clips} requested')
  return transforms.to_float(np.stack(clips))


def create_eval_tracks(config, num_videos: int, *,
                       data_dir: str | None = None) -> list[dict[str, Any]]:
  """Held-out synthetic (or photo) videos with tracks (TAP-Vid layout).

  'photos': validation-split videos 0..num_videos-1 of config.data.photo_*.

  Videos are eval-split videos 0..num_videos-1 at
  config.data.synthetic_resolution with all synthetic_num_frames frames:
  {'video': uint8 [T, R, R, 3], 'points': float32 [N, T, 2] (x, y) in [0, 1],
   'occluded': bool [N, T]}.
  """
  data_dir = config.data.data_dir if data_dir is None else data_dir
  if config.data.dataset == 'photos':  # validation-split videos
    arrays = photo_sets.load_config_arrays(config.data, 'validation',
                                           data_dir=data_dir,
                                           with_tracks=True)
    if num_videos > len(arrays['video']):
      raise ValueError(f'num_videos={num_videos} exceeds '
                       f'photo_num_eval={len(arrays["video"])}')
    return [{k: v[i] for k, v in arrays.items()} for i in range(num_videos)]
  if config.data.dataset != 'synthetic':
    raise ValueError("create_eval_tracks needs config.data.dataset="
                     f"'synthetic' or 'photos', got {config.data.dataset!r}")
  kwargs = _synthetic_kwargs(config)
  if num_videos > kwargs['num_eval'] and data_dir:
    raise ValueError(f'num_videos={num_videos} exceeds '
                     f"synthetic_num_eval={kwargs['num_eval']}")
  return list(synthetic_builder.synthetic_tracks_iterator(
      split='eval', num_videos=num_videos, data_dir=data_dir or None,
      resolution=kwargs['resolution'], num_frames=kwargs['num_frames'],
      camera_pan=kwargs['camera_pan'], num_train=kwargs['num_train'],
      num_eval=kwargs['num_eval'], texture_scale=kwargs['texture_scale']))
