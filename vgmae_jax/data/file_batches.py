"""Batches decoded from files, by position: 'video_files' and 'clip_shards'.

Both datasets are random access by example index: 'video_files' decodes mp4s
(`video_files.load_clip`, FFmpeg), 'clip_shards' decodes the clip's JPEGs
from pre-decoded ArrayRecord shards (`clip_shards.load_clip`). Batches follow
the position rule of `positions`: the batch of step s is a pure function of
(seed, s, process index, process count), so `start_step=k` resumes exactly
and hosts take disjoint slices of one global batch. An unreadable example is
replaced by deterministic fallback draws (`positions.fallback_index`). The
clips of a batch decode on `decode_workers(config)` threads; each clip is a
pure function of its position, so the threads change the speed only.

Entry points (called by `input_pipeline`):
  batch_fn(config, ...)      step -> {'video': float32 [B_local, T, S, S, 3]}
  eval_clips(config, n)      fixed held-out clips, float32 [n, T, S, S, 3]
  decode_workers(config)     threads per batch (config.data.num_workers)
"""
from __future__ import annotations

import concurrent.futures
import functools
import logging
import os
from typing import Callable

import numpy as np

from vgmae_jax.data import clip_shards
from vgmae_jax.data import positions
from vgmae_jax.data import transforms
from vgmae_jax.data import video_files

DATASETS = ('video_files', 'clip_shards')
logger = logging.getLogger(__name__)

# load(index, start_fraction) -> uint8 [T, S, S, 3] or None (unreadable).
Loader = Callable[[int, float | None], 'np.ndarray | None']


def decode_workers(config) -> int:
  """Threads decoding the clips of one batch ('video_files', 'clip_shards').

  config.data.num_workers: 0 = min(16, os.cpu_count()), 1 = in
  the calling thread (serial), k > 1 = a pool of k threads.
  """
  workers = int(config.data.num_workers)
  if workers < 0:
    raise ValueError(f'config.data.num_workers must be >= 0, got {workers}')
  return workers or min(16, os.cpu_count() or 1)


def _source(config, split: str) -> tuple[str, str]:
  """(config field, value) naming the train or held-out files."""
  train, held_out = {'video_files': ('video_glob', 'eval_video_glob'),
                     'clip_shards': ('clip_shards_dir',
                                     'eval_clip_shards_dir')}[
                                         config.data.dataset]
  if split != 'train' and config.data[held_out]:
    return held_out, config.data[held_out]
  if split != 'train':
    logger.warning('config.data.%s is empty: evaluation clips come from the '
                   'training videos (not held out)', held_out)
  return train, config.data[train]


def _loader(config, split: str) -> tuple[Loader, int]:
  """(load, number of examples) of the config's dataset and split."""
  field, value = _source(config, split)
  kwargs = dict(num_frames=config.model.num_frames,
                image_size=config.model.image_size,
                frame_stride=config.data.frame_stride)
  if config.data.dataset == 'clip_shards':
    shards = clip_shards.ClipShards(value, f'config.data.{field}')

    def load_record(index, start_fraction):
      return clip_shards.load_clip(shards, index,
                                   start_fraction=start_fraction, **kwargs)
    return load_record, len(shards)
  if not value:
    raise ValueError(f'config.data.{field} must name video files for '
                     "dataset 'video_files'")
  files = video_files.list_video_files(value)
  load = functools.partial(video_files.load_clip,
                           frame_counts=video_files.FrameCounts(),
                           **kwargs)  # each file counted once

  def load_file(index, start_fraction):
    return load(files[index], start_fraction=start_fraction)
  return load_file, len(files)


def batch_fn(config, *, split: str, seed: int, process_index: int,
             process_count: int) -> Callable[[int], dict[str, np.ndarray]]:
  """step -> {'video': float32 [B_local, T, S, S, 3] in [0, 1]}.

  Args:
    config: the pretraining config, config.data.dataset in DATASETS.
    split: 'train' or another split name (held-out files; see `_source`).
    seed: non-negative int.
    process_index, process_count: this host.

  Raises:
    ValueError: no files / shards (naming the config field), bad
      num_workers.
  """
  load, num = _loader(config, split)
  b_local = positions.local_batch_size(config, process_count)
  bad = set()  # cache of known failures; never changes what is returned

  def clip(position):
    rng = positions.position_rng(seed, position)
    u = rng.random()
    index = positions.example_index(seed, position, num)
    for attempt in range(positions.MAX_FALLBACKS + 1):
      if attempt:
        index = positions.fallback_index(seed, position, attempt, num)
      out = None if index in bad else load(index, u)
      if out is not None:
        return out
      bad.add(index)
    raise RuntimeError(f'{positions.MAX_FALLBACKS + 1} unreadable videos in '
                       f'a row for position {position}; {len(bad)} of {num} '
                       'bad')

  workers = decode_workers(config)
  # Threads: FFmpeg decodes in its own process, PIL's JPEG decoder and the
  # numpy resize release the GIL. The batches equal the serial ones
  # (tests/test_data_video_files.py, tests/test_clip_shards.py).
  pool = (concurrent.futures.ThreadPoolExecutor(workers) if workers > 1
          else None)
  mapper = pool.map if pool is not None else map

  def fn(step):
    first = positions.first_position(config, step, process_index,
                                     process_count)
    clips = list(mapper(clip, range(first, first + b_local)))
    return {'video': transforms.to_float(np.stack(clips))}

  return fn


def eval_clips(config, num_clips: int) -> np.ndarray:
  """Fixed held-out clips, float32 [num_clips, T, S, S, 3] in [0, 1].

  The central clip of each held-out video in order (unreadable ones
  skipped), then further passes at random starts (default_rng([0, 4])).
  The same on every host and every call.

  Raises:
    ValueError: fewer than `num_clips` readable clips exist.
  """
  load, num = _loader(config, 'eval')
  clips, rng = [], np.random.default_rng([0, 4])
  for pass_index in range(1 + num_clips):
    found = 0
    for index in range(num):
      u = None if pass_index == 0 else float(rng.random())
      clip = load(index, u)
      if clip is not None:
        found += 1
        clips.append(clip)
        if len(clips) == num_clips:
          return transforms.to_float(np.stack(clips))
    if not found:
      break
  raise ValueError(f'only {len(clips)} readable evaluation clips in {num} '
                   f'videos, {num_clips} requested')
