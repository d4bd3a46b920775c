"""tfds builder and loaders for the procedural synthetic videos.

`SyntheticVideos` is a `tfds.core.GeneratorBasedBuilder` that writes
`generate_video` outputs into a local data_dir (no download): split 'train'
holds seeds `split_seed('train', i)`, i < num_train, and split 'eval' seeds
`split_seed('eval', i)`, i < num_eval; the two seed sets are disjoint. One
example:

  {'video': uint8 [T, R, R, 3], 'points': float32 [N, T, 2] (x, y) in [0, 1],
   'occluded': bool [N, T], 'seed': int64}

Each (resolution, frames, counts, points, pan) combination is its own
BuilderConfig (named e.g. 'r64_f24_n256_e16_p256'), so several coexist in one
data_dir. The class is not added to the global tfds registry: construct it
directly (`SyntheticVideos(data_dir=..., config=make_config(...))`).

Multi-host: `prepare_synthetic` builds on process 0 only; the other processes
wait for it (`tfds_builds.prepare`: a data_dir that all hosts share, or
`process_index=0` on every host with host-local disks).

Without a data_dir, `load_synthetic_arrays` and `synthetic_tracks_iterator`
generate in memory; the arrays are bit-identical to the tfds ones.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any, Iterator

import numpy as np
import tensorflow_datasets as tfds

from vgmae_jax.data import synthetic
from vgmae_jax.data import tfds_builds


@dataclasses.dataclass(eq=False)
class SyntheticVideosConfig(tfds.core.BuilderConfig):
  """Sizes of one synthetic dataset variant (see `make_config`)."""
  resolution: int = 64
  num_frames: int = 24
  num_train: int = 256
  num_eval: int = 16
  num_points: int = 256
  camera_pan: bool = False
  texture_scale: float = 1.0


def make_config(*, resolution: int = 64, num_frames: int = 24,
                num_train: int = 256, num_eval: int = 16,
                num_points: int = 256, camera_pan: bool = False,
                texture_scale: float = 1.0) -> SyntheticVideosConfig:
  """Returns the BuilderConfig for these sizes (the name encodes them)."""
  for name, value in (('resolution', resolution), ('num_frames', num_frames),
                      ('num_train', num_train), ('num_points', num_points)):
    if int(value) < 1:
      raise ValueError(f'{name} must be >= 1, got {value}')
  if int(num_eval) < 0:
    raise ValueError(f'num_eval must be >= 0, got {num_eval}')
  if not float(texture_scale) > 0:
    raise ValueError(f'texture_scale must be > 0, got {texture_scale}')
  name = (f'r{resolution}_f{num_frames}_n{num_train}_e{num_eval}'
          f'_p{num_points}' + ('_pan' if camera_pan else '')
          + (f'_ts{float(texture_scale):g}'.replace('.', 'p')
             if float(texture_scale) != 1.0 else ''))
  return SyntheticVideosConfig(
      name=name, resolution=int(resolution), num_frames=int(num_frames),
      num_train=int(num_train), num_eval=int(num_eval),
      num_points=int(num_points), camera_pan=bool(camera_pan),
      texture_scale=float(texture_scale),
      description='Procedural videos with ground-truth tracks '
      '(vgmae_jax.data.synthetic).')


class SyntheticVideos(tfds_builds.TrackVideosBuilder,
                      skip_registration=True):
  """Procedural synthetic videos with TAP-Vid-layout ground-truth tracks."""

  BUILDER_CONFIGS = [make_config()]

  def _split_generators(self, dl_manager):
    del dl_manager  # nothing to download
    c = self.builder_config
    return {'train': self._generate_examples('train', c.num_train),
            'eval': self._generate_examples('eval', c.num_eval)}

  def _generate_examples(self, split: str, num_videos: int):
    c = self.builder_config
    videos = synthetic.generate_split(
        split, num_videos, num_frames=c.num_frames,
        resolution=c.resolution, num_points=c.num_points,
        camera_pan=c.camera_pan, texture_scale=c.texture_scale)
    for i, ex in enumerate(videos):
      ex = {k: ex[k] for k in ('video', 'points', 'occluded')}
      ex['seed'] = synthetic.split_seed(split, i)
      yield i, ex


def prepare_synthetic(data_dir: str, *, process_index: int | None = None,
                      wait_timeout_s: float = 7200.0, poll_s: float = 5.0,
                      **sizes: Any) -> SyntheticVideos:
  """Returns a prepared builder, generating it on process 0 if needed.

  Args:
    data_dir: tfds data directory (shared by all hosts, see module doc).
    process_index, wait_timeout_s, poll_s: see `tfds_builds.prepare`.
    **sizes: keyword arguments of `make_config`.

  Raises:
    TimeoutError: a non-zero process waited longer than `wait_timeout_s`.
  """
  return tfds_builds.prepare(
      SyntheticVideos, data_dir, make_config(**sizes),
      process_index=process_index, wait_timeout_s=wait_timeout_s,
      poll_s=poll_s)


def load_synthetic(data_dir: str, split: str = 'train', *,
                   resolution: int = 64, num_frames: int = 24,
                   num_train: int = 256, num_eval: int = 16,
                   camera_pan: bool = False, num_points: int = 256,
                   texture_scale: float = 1.0,
                   process_index: int | None = None,
                   shuffle_files: bool = False,
                   as_numpy: bool = False):
  """Builds the dataset if needed and returns split `split`.

  Args:
    data_dir: tfds data directory.
    split: 'train' or 'eval' (any tfds split expression, e.g. 'train[:10]').
    resolution, num_frames, num_train, num_eval, camera_pan, num_points,
      texture_scale: the
      dataset variant (see `make_config`).
    process_index: see `prepare_synthetic`.
    shuffle_files: passed to `as_dataset`.
    as_numpy: return `tfds.as_numpy(ds)` (an iterable of numpy dicts).

  Returns:
    A `tf.data.Dataset` of the example dicts described in the module doc (or
    its numpy iterable).
  """
  builder = prepare_synthetic(
      data_dir, process_index=process_index, resolution=resolution,
      num_frames=num_frames, num_train=num_train, num_eval=num_eval,
      num_points=num_points, camera_pan=camera_pan,
      texture_scale=texture_scale)
  ds = builder.as_dataset(split=split, shuffle_files=shuffle_files)
  return tfds.as_numpy(ds) if as_numpy else ds


@functools.lru_cache(maxsize=4)
def _cached_arrays(data_dir, split, num_videos, resolution, num_frames,
                   num_train, num_eval, camera_pan, num_points, with_tracks,
                   process_index, texture_scale=1.0):
  """Whole split as numpy arrays; see `load_synthetic_arrays`."""
  keys = ('video', 'points', 'occluded') if with_tracks else ('video',)
  if data_dir:
    ds = load_synthetic(
        data_dir, split, resolution=resolution, num_frames=num_frames,
        num_train=num_train, num_eval=num_eval, camera_pan=camera_pan,
        num_points=num_points, process_index=process_index,
        texture_scale=texture_scale)
    if not with_tracks:
      ds = ds.map(lambda ex: {'video': ex['video']})
    examples = list(tfds.as_numpy(ds.take(num_videos)))
  else:
    examples = list(synthetic.generate_split(
        split, num_videos, num_frames=num_frames,
        resolution=resolution, num_points=num_points, camera_pan=camera_pan,
        texture_scale=texture_scale))
  out = {k: np.stack([ex[k] for ex in examples]) for k in keys}
  for v in out.values():
    v.setflags(write=False)  # shared through the cache
  return out


def load_synthetic_arrays(split: str = 'train', *, data_dir: str | None = None,
                          resolution: int = 64, num_frames: int = 24,
                          num_train: int = 256, num_eval: int = 16,
                          camera_pan: bool = False, num_points: int = 256,
                          with_tracks: bool = False,
                          process_index: int | None = None,
                          texture_scale: float = 1.0
                          ) -> dict[str, np.ndarray]:
  """Returns a whole split in memory, read from tfds or generated directly.

  The result is cached (per arguments) and read-only.

  Args:
    split: 'train' (num_train videos) or 'eval' (num_eval videos).
    data_dir: tfds data directory; None or '' generates in memory instead
      (identical arrays, nothing written to disk).
    resolution, num_frames, num_train, num_eval, camera_pan, num_points,
      texture_scale: the
      dataset variant.
    with_tracks: also return 'points' and 'occluded'.
    process_index: see `prepare_synthetic`.

  Returns:
    {'video': uint8 [V, T, R, R, 3]} (+ 'points' float32 [V, N, T, 2],
    'occluded' bool [V, N, T] with `with_tracks`).
  """
  if split not in ('train', 'eval'):
    raise ValueError(f"split must be 'train' or 'eval', got {split!r}")
  num_videos = num_train if split == 'train' else num_eval
  if num_videos < 1:
    raise ValueError(f'split {split!r} has {num_videos} videos; need >= 1')
  return _cached_arrays(
      data_dir or '', split, int(num_videos), int(resolution), int(num_frames),
      int(num_train), int(num_eval), bool(camera_pan), int(num_points),
      bool(with_tracks), process_index, float(texture_scale))


def synthetic_tracks_iterator(*, split: str = 'eval',
                              num_videos: int | None = None,
                              resolution: int = 64, num_frames: int = 24,
                              num_points: int = 256, camera_pan: bool = False,
                              data_dir: str | None = None,
                              num_train: int = 256, num_eval: int = 16,
                              start: int = 0, texture_scale: float = 1.0
                              ) -> Iterator[dict[str, Any]]:
  """Yields synthetic videos in the TAP-Vid pickle layout, for evaluation.

  Args:
    split: 'eval' (held-out seeds, default) or 'train'.
    num_videos: how many (default: num_eval / num_train of the split when
      reading from data_dir, else num_eval).
    resolution, num_frames, num_points, camera_pan, texture_scale: generation
      parameters.
    data_dir: read from this tfds data_dir (building it if needed); None
      generates on the fly (identical videos).
    num_train, num_eval: dataset variant, only used with data_dir.
    start: index of the first video.

  Yields:
    {'video': uint8 [T, R, R, 3], 'points': float32 [N, T, 2] (x, y) in
     [0, 1], 'occluded': bool [N, T]}.
  """
  if num_videos is None:
    num_videos = (num_train if split == 'train' else num_eval) - start
  if data_dir:
    ds = load_synthetic(
        data_dir, f'{split}[{start}:{start + num_videos}]',
        resolution=resolution, num_frames=num_frames, num_train=num_train,
        num_eval=num_eval, camera_pan=camera_pan, num_points=num_points,
        texture_scale=texture_scale)
    for ex in tfds.as_numpy(ds):
      yield {k: ex[k] for k in ('video', 'points', 'occluded')}
    return
  yield from synthetic.generate_split(
      split, num_videos, start=start, num_frames=num_frames,
      resolution=resolution, num_points=num_points, camera_pan=camera_pan,
      texture_scale=texture_scale)


__all__ = ['SyntheticVideos', 'SyntheticVideosConfig', 'make_config',
           'prepare_synthetic', 'load_synthetic', 'load_synthetic_arrays',
           'synthetic_tracks_iterator']
