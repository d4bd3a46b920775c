"""tfds builder for the real-photo videos (`photo_scenes`), the sibling of
`synthetic_builder`.

`PhotoVideos` is a `tfds.core.GeneratorBasedBuilder` that writes
`photo_scenes.generate_video` outputs into a local data_dir (nothing is
downloaded: the photos ship inside scikit-image / scikit-learn). Splits
'train', 'validation' and 'test' hold videos
`photo_scenes.split_seed(split, i)`, i < num_train / num_validation /
num_test; photo pools and seeds of the splits are disjoint. One example:

  {'video': uint8 [T, R, R, 3], 'points': float32 [N, T, 2] (x, y) in [0, 1],
   'occluded': bool [N, T], 'seed': int64}

Each variant (sizes and generator arguments) is its own BuilderConfig, named
e.g. 'r64_f24_n256_v16_t16_p256' plus a short hash of the generator
arguments given (`make_config`: every argument that changes the videos, the
family's included, as `photo_sets.generator_kwargs` resolves them), so
several coexist in one data_dir. The class is not
added to the global tfds registry. Multi-host: `tfds_builds.prepare`
(process 0 builds, the others wait).
"""
from __future__ import annotations

import dataclasses
import hashlib
import inspect
import json
from typing import Any

import numpy as np
import tensorflow_datasets as tfds

from vgmae_jax.data import photo_scenes
from vgmae_jax.data import tfds_builds



def _ranges_json(ranges: dict[str, Any]) -> str:
  """The key of the generator arguments (floats, int lists, strings).

  The first ranges (`photo_scenes.FIRST_RANGE_FIELDS`) are in it whenever
  given; the arguments added later only when they differ from the
  generator's default, so a build of the original videos keeps its name.
  """
  defaults = inspect.signature(photo_scenes.generate_video).parameters
  out = {}
  for name, value in sorted(ranges.items()):
    default = defaults[name].default
    if isinstance(default, tuple):
      value = [int(v) for v in value]
      default = list(default)
    elif isinstance(default, str):
      value = str(value)
    else:
      value = float(value)
    if name in photo_scenes.FIRST_RANGE_FIELDS or value != default:
      out[name] = value
  return json.dumps(out)


@dataclasses.dataclass(eq=False)
class PhotoVideosConfig(tfds.core.BuilderConfig):
  """One photo dataset variant (see `make_config`)."""
  resolution: int = 64
  num_frames: int = 24
  num_points: int = 256
  num_train: int = 256
  num_validation: int = 16
  num_test: int = 16
  ranges_json: str = '{}'  # generator kwargs (`_ranges_json`)


def make_config(*, resolution: int = 64, num_frames: int = 24,
                num_points: int = 256, num_train: int = 256,
                num_validation: int = 16, num_test: int = 16,
                **ranges: float) -> PhotoVideosConfig:
  """The BuilderConfig for these sizes and generator ranges.

  Args:
    resolution, num_frames, num_points: video sizes.
    num_train, num_validation, num_test: videos per split (>= 1, >= 0, >= 0).
    **ranges: the other `generate_video` kwargs of
      `photo_scenes.GENERATOR_FIELDS` (max_pan, ..., max_view).

  Raises:
    ValueError: on non-positive sizes or unknown range names.
  """
  for name, value in (('resolution', resolution), ('num_frames', num_frames),
                      ('num_points', num_points), ('num_train', num_train)):
    if int(value) < 1:
      raise ValueError(f'{name}: expected >= 1, got {value}')
  if int(num_validation) < 0 or int(num_test) < 0:
    raise ValueError(f'num_validation and num_test: expected >= 0, got '
                     f'{num_validation} and {num_test}')
  names = [n for n in photo_scenes.GENERATOR_FIELDS
           if n not in photo_scenes.SIZE_FIELDS]
  unknown = set(ranges) - set(names)
  if unknown:
    raise ValueError(f'ranges: expected names in {names}, got '
                     f'{sorted(unknown)}')
  ranges_json = _ranges_json(ranges)
  name = (f'r{resolution}_f{num_frames}_n{num_train}_v{num_validation}'
          f'_t{num_test}_p{num_points}')
  if ranges_json != '{}':
    name += '_' + hashlib.sha1(ranges_json.encode()).hexdigest()[:8]
  return PhotoVideosConfig(
      name=name, resolution=int(resolution), num_frames=int(num_frames),
      num_points=int(num_points), num_train=int(num_train),
      num_validation=int(num_validation), num_test=int(num_test),
      ranges_json=ranges_json,
      description=f'Real-photo videos with exact tracks ({ranges_json}).')


class PhotoVideos(tfds_builds.TrackVideosBuilder, skip_registration=True):
  """Real-photo videos with TAP-Vid-layout ground-truth tracks."""

  BUILDER_CONFIGS = [make_config()]

  def _split_generators(self, dl_manager):
    del dl_manager  # nothing to download
    c = self.builder_config
    # tfds cannot write a split without examples: a split of 0 videos is
    # left out of the build (`read_split` reports it as holding 0 videos).
    sizes = {'train': c.num_train, 'validation': c.num_validation,
             'test': c.num_test}
    return {split: self._generate_examples(split, n)
            for split, n in sizes.items() if n > 0}

  def _generate_examples(self, split: str, num_videos: int):
    c = self.builder_config
    kwargs = dict(json.loads(c.ranges_json), resolution=c.resolution,
                  num_frames=c.num_frames, num_points=c.num_points)
    for i, ex in enumerate(photo_scenes.generate_split(split, num_videos,
                                                       **kwargs)):
      ex['seed'] = photo_scenes.split_seed(split, i)
      yield i, ex


def prepare_photos(data_dir: str, *, process_index: int | None = None,
                   wait_timeout_s: float = 7200.0, poll_s: float = 5.0,
                   **sizes: Any) -> PhotoVideos:
  """A prepared builder, generated on process 0 if needed.

  Args:
    data_dir: tfds data directory (shared by all hosts).
    process_index, wait_timeout_s, poll_s: see `tfds_builds.prepare`.
    **sizes: `make_config` keyword arguments.

  Raises:
    ValueError: empty data_dir. TimeoutError: process 0 did not finish.
  """
  return tfds_builds.prepare(
      PhotoVideos, data_dir, make_config(**sizes),
      process_index=process_index, wait_timeout_s=wait_timeout_s,
      poll_s=poll_s)


def read_split(data_dir: str, split: str, num_videos: int, *,
               counts: tuple[int, int, int], process_index: int | None = None,
               **kwargs: Any) -> list[dict[str, np.ndarray]]:
  """Videos 0..num_videos-1 of a split from the tfds build (built if needed).

  Args:
    data_dir: tfds data_dir.
    split: 'train', 'validation' or 'test'.
    num_videos: >= 1, at most the split's count.
    counts: (num_train, num_validation, num_test) of the build.
    process_index: see `prepare_photos`.
    **kwargs: `generate_video` keyword arguments.

  Returns:
    A list of {'video', 'points', 'occluded'} numpy dicts.
  """
  split = photo_scenes.check_split(split)
  sizes = {k: kwargs.pop(k) for k in photo_scenes.SIZE_FIELDS if k in kwargs}
  builder = prepare_photos(
      data_dir, process_index=process_index, num_train=int(counts[0]),
      num_validation=int(counts[1]), num_test=int(counts[2]), **sizes,
      **kwargs)
  splits = builder.info.splits
  available = splits[split].num_examples if split in splits else 0
  if int(num_videos) > available:
    raise ValueError(f'num_videos: split {split!r} of {data_dir} holds '
                     f'{available} videos, {num_videos} requested')
  ds = builder.as_dataset(split=f'{split}[:{int(num_videos)}]')
  return [{k: ex[k] for k in ('video', 'points', 'occluded')}
          for ex in tfds.as_numpy(ds)]
