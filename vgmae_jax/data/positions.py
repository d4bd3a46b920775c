"""The position rule of the random-access pretraining datasets.

The global example stream is a sequence of positions g = 0, 1, 2, ...; step
s consumes positions [s * B, (s + 1) * B) (B = config.batch_size) and host p
takes [s * B + p * B_local, s * B + (p + 1) * B_local). Position g maps to
example perm_e[g mod N] of epoch e = g // N, where
perm_e = default_rng([seed, 1, e]).permutation(N), and its clip start
comes from default_rng([seed, 2, g]). Unreadable examples are replaced by
default_rng([seed, 3, g, attempt]) draws (`fallback_index`). Used by
`input_pipeline` (in-memory videos) and `file_batches` (videos in files).
"""
from __future__ import annotations

import functools

import numpy as np

MAX_FALLBACKS = 64  # unreadable examples tried per position before giving up


@functools.lru_cache(maxsize=8)
def _permutation(seed: int, epoch: int, num: int) -> np.ndarray:
  return np.random.default_rng([seed, 1, epoch]).permutation(num)


def example_index(seed: int, position: int, num: int) -> int:
  """Example (of `num`) at global `position`: epoch-wise permutations."""
  epoch, offset = divmod(position, num)
  return int(_permutation(seed, epoch, num)[offset])


def position_rng(seed: int, position: int) -> np.random.Generator:
  """The generator of the clip start of `position`."""
  return np.random.default_rng([seed, 2, position])


def fallback_index(seed: int, position: int, attempt: int, num: int) -> int:
  """Example replacing an unreadable one at `position` (attempt >= 1)."""
  return int(np.random.default_rng([seed, 3, position, attempt]).integers(num))


def clip_span(num_frames: int, stride: int) -> int:
  """Frames a clip of `num_frames` frames every `stride` frames spans."""
  return (num_frames - 1) * stride + 1


def local_batch_size(config, process_count: int) -> int:
  """config.batch_size // process_count (ValueError when not divisible)."""
  if config.batch_size % process_count:
    raise ValueError(
        f'config.batch_size={config.batch_size} must be divisible by the '
        f'process count {process_count}')
  return config.batch_size // process_count


def first_position(config, step: int, process_index: int,
                   process_count: int) -> int:
  """The first position of host `process_index`'s slice of step `step`."""
  return (step * config.batch_size +
          process_index * local_batch_size(config, process_count))
