"""'clip_shards' training batches through grain (`config.data.loader='grain'`).

The same batches as the thread-pool loader (`file_batches`), bit for bit,
decoded in grain worker processes instead of threads. The pipeline, in
grain's dataset API (grain 0.2):

  grain.MapDataset.range(start_step * B_local, END)  host example index c
    .map(host_position)     c -> global position g (`positions`)
    .map(PositionClips)     g -> uint8 clip [T, S, S, 3] (example, start,
                            flip and fallbacks of the position rule), read
                            from grain.sources.ArrayRecordDataSource
    .batch(B_local, FloatBatch) element i = the batch of step start_step + i,
                            float32, written into shared memory
    .to_iter_dataset(no read threads)
    .mp_prefetch(num_workers=W)

`mp_prefetch` gives worker w the batches w, w + W, ... (it slices the
batched MapDataset) and interleaves them in order, so a batch is still the
pure function of (seed, step, host) the position rule makes it: W changes
the speed only, `start_step=k` resumes exactly, and the iterator's grain
state (`GrainIterator.get_state` / `set_state`) restores exactly too.

Not grain's `IndexSampler` / `MapDataset.shuffle`: their order (a per-epoch
index shuffle, hosts sharded by contiguous record ranges or by index mod P)
is not the position rule's, so the two loaders would give other batches and
a change of loader would change the data. Hosts still take disjoint slices
of one global batch (`positions.host_position`).

Workers are spawned processes (grain's choice): each imports the modules of
the pipeline (and the main module of the program) once, and gets a pickled
copy of it; ArrayRecord readers reopen lazily in each worker. Batches come
back through shared memory (/dev/shm), written there once
(`file_batches.FloatBatch`).

Entry points (called by `input_pipeline`):
  create_iterator(config, ...)   a `GrainIterator` of float32 batches
  batch_dataset(config, ...)     the grain MapDataset of batches
  ArrayRecordShards(directory)   `ClipShards`' read interface over grain's
                                 ArrayRecordDataSource (picklable)
"""
from __future__ import annotations

import functools
import sys
from typing import Any, Iterator

import numpy as np

from vgmae_jax.data import clip_shards
from vgmae_jax.data import file_batches
from vgmae_jax.data import positions

# Batches each worker computes ahead of the consumer.
PER_WORKER_BUFFER = 2


class ArrayRecordShards:
  """The records of a clip-shard directory through grain's data source.

  `record(index)` and `directory` as `clip_shards.ClipShards` (what
  `clip_shards.load_clip` reads); picklable, without open readers.
  """

  def __init__(self, directory: str, name: str = 'directory'):
    import grain  # pylint: disable=g-import-not-at-top
    self.directory = directory
    paths = clip_shards.list_shards(directory, name)
    self.source = grain.sources.ArrayRecordDataSource(
        paths, reader_options={'max_parallelism': '0'})
    if not len(self.source):
      raise ValueError(f'{name}={directory!r}: its {len(paths)} shards hold '
                       'no records (expected at least one video)')

  def __len__(self) -> int:
    return len(self.source)

  def record(self, index: int) -> clip_shards.Record:
    """Record `index` (0 <= index < len(self)), parsed."""
    if not 0 <= index < len(self):
      raise IndexError(f'record index {index} not in [0, {len(self)})')
    return clip_shards.parse_record(self.source[index])


def batch_dataset(config, *, split: str, seed: int, process_index: int,
                  process_count: int, start_step: int = 0):
  """The grain MapDataset whose element i is the batch of step start_step + i.

  Args:
    config: the pretraining config, config.data.dataset == 'clip_shards'.
    split: 'train' or another split (held-out shards, `file_batches.source`).
    seed: non-negative int.
    process_index, process_count: this host.
    start_step: the step of element 0.

  Returns:
    grain.MapDataset of {'video': float32 [B_local, T, S, S, 3] in [0, 1]}.

  Raises:
    ValueError: no / incomplete shards (naming the config field).
  """
  import grain  # pylint: disable=g-import-not-at-top
  field, value = file_batches.source(config, split)
  shards = ArrayRecordShards(value, f'config.data.{field}')
  load = clip_shards.ClipReader(shards, config.model.num_frames,
                                config.model.image_size,
                                config.data.frame_stride)
  clips = file_batches.PositionClips(load, len(shards), seed=seed,
                                     random_flip=config.data.random_flip)
  b_local = positions.local_batch_size(config, process_count)
  host_position = functools.partial(
      positions.host_position, batch_size=config.batch_size,
      local_batch=b_local, process_index=process_index)
  return (grain.MapDataset.range(start_step * b_local, sys.maxsize)
          .map(host_position).map(clips)
          .batch(b_local, drop_remainder=True,
                 batch_fn=file_batches.FloatBatch()))


class GrainIterator:
  """Iterator of numpy batches over grain; `step` is the step of the next.

  The interface of `input_pipeline.PretrainIterator` (`step`, `close`) and
  grain's checkpointable state: `get_state()` returns {'step', 'grain'}
  (JSON-serialisable), `set_state(state)` makes the next batch the one of
  `state['step']`, as from a fresh iterator started there.
  """

  def __init__(self, dataset, start_step: int, num_workers: int):
    import grain  # pylint: disable=g-import-not-at-top
    if num_workers > 0:  # batches written straight into shared memory
      dataset.enable_shared_memory_output()
    stream = dataset.to_iter_dataset(
        grain.ReadOptions(num_threads=0, prefetch_buffer_size=0))
    if num_workers > 0:
      stream = stream.mp_prefetch(grain.MultiprocessingOptions(
          num_workers=num_workers, per_worker_buffer_size=PER_WORKER_BUFFER))
    self._iterator = iter(stream)
    self.step = int(start_step)
    self._start_step = int(start_step)

  def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
    return self

  def __next__(self) -> dict[str, np.ndarray]:
    batch = next(self._iterator)
    self.step += 1
    return batch

  def get_state(self) -> dict[str, Any]:
    return {'step': self.step, 'start_step': self._start_step,
            'grain': self._iterator.get_state()}

  def set_state(self, state: dict[str, Any]):
    if int(state['start_step']) != self._start_step:
      raise ValueError(f"state['start_step']={state['start_step']} is not "
                       f'this iterator\'s start step {self._start_step} '
                       '(its grain state counts batches from there)')
    self._iterator.set_state(state['grain'])
    self.step = int(state['step'])

  def close(self):
    close = getattr(self._iterator, 'close', None)
    if close is not None:
      close()


def create_iterator(config, *, split: str, seed: int, process_index: int,
                    process_count: int, start_step: int) -> GrainIterator:
  """This host's batches from `start_step` on, decoded by grain workers.

  config.data.num_workers worker processes (`file_batches.decode_workers`:
  0 = min(16, cores)); the batches equal the thread loader's.
  """
  dataset = batch_dataset(config, split=split, seed=seed,
                          process_index=process_index,
                          process_count=process_count, start_step=start_step)
  return GrainIterator(dataset, start_step,
                       file_batches.decode_workers(config))
