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
poll until the finished dataset appears (tfds writes into a temporary directory
and renames it when complete), which requires a data_dir on a filesystem that
all hosts share. With host-local disks, pass `process_index=0` on every host
(each builds its own identical copy; generation is deterministic).

Without a data_dir, `load_synthetic_arrays` and `synthetic_tracks_iterator`
generate in memory; the arrays are bit-identical to the tfds ones.
"""
from __future__ import annotations

import dataclasses
import functools
import logging
import os
import time
from typing import Any, Iterator

import numpy as np
import tensorflow_datasets as tfds
from tensorflow_datasets.core import utils as tfds_utils

from vgmae_jax.data import scenes
from vgmae_jax.data import synthetic

_ZLIB = tfds.features.Encoding.ZLIB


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
  scene: str = 'shapes'


def make_config(*, resolution: int = 64, num_frames: int = 24,
                num_train: int = 256, num_eval: int = 16,
                num_points: int = 256, camera_pan: bool = False,
                texture_scale: float = 1.0,
                scene: str = 'shapes') -> SyntheticVideosConfig:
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
             if float(texture_scale) != 1.0 else '')
          + ('' if scenes.check_scene(scene) == 'shapes' else f'_{scene}'))
  return SyntheticVideosConfig(
      name=name, resolution=int(resolution), num_frames=int(num_frames),
      num_train=int(num_train), num_eval=int(num_eval),
      num_points=int(num_points), camera_pan=bool(camera_pan),
      texture_scale=float(texture_scale), scene=scene,
      description='Videos with ground-truth tracks (scene generator '
      f'{scene!r}, vgmae_jax.data.scenes).')


class SyntheticVideos(tfds.core.GeneratorBasedBuilder,
                      skip_registration=True):
  """Procedural synthetic videos with TAP-Vid-layout ground-truth tracks."""

  VERSION = tfds.core.Version('1.0.0')
  RELEASE_NOTES = {'1.0.0': 'Initial release.'}
  BUILDER_CONFIGS = [make_config()]

  # Nothing is downloaded, so there are no checksum files next to the code.
  # (tfds' default lookup also needs the `importlib_resources` package, which
  # the pinned environment lacks.)
  @tfds_utils.classproperty
  @classmethod
  def code_path(cls):
    return None

  def _info(self) -> tfds.core.DatasetInfo:
    c = self.builder_config
    r, t, n = c.resolution, c.num_frames, c.num_points
    return self.dataset_info_from_configs(
        description=__doc__,
        disable_shuffling=True,  # keep examples in seed order
        features=tfds.features.FeaturesDict({
            'video': tfds.features.Tensor(shape=(t, r, r, 3), dtype=np.uint8,
                                          encoding=_ZLIB),
            'points': tfds.features.Tensor(shape=(n, t, 2), dtype=np.float32,
                                           encoding=_ZLIB),
            'occluded': tfds.features.Tensor(shape=(n, t), dtype=np.bool_,
                                             encoding=_ZLIB),
            'seed': tfds.features.Scalar(dtype=np.int64),
        }),
    )

  def _split_generators(self, dl_manager):
    del dl_manager  # nothing to download
    c = self.builder_config
    return {'train': self._generate_examples('train', c.num_train),
            'eval': self._generate_examples('eval', c.num_eval)}

  def _generate_examples(self, split: str, num_videos: int):
    c = self.builder_config
    videos = scenes.generate_split(
        c.scene, split, num_videos, num_frames=c.num_frames,
        resolution=c.resolution, num_points=c.num_points,
        camera_pan=c.camera_pan, texture_scale=c.texture_scale)
    for i, ex in enumerate(videos):
      ex = {k: ex[k] for k in ('video', 'points', 'occluded')}
      ex['seed'] = synthetic.split_seed(split, i)
      yield i, ex


def _make_builder(data_dir: str,
                  config: SyntheticVideosConfig) -> SyntheticVideos:
  # tfds refuses a custom config object that shares a predefined config's
  # name, so predefined ones are passed by name.
  if config.name in SyntheticVideos.builder_configs:
    return SyntheticVideos(data_dir=data_dir, config=config.name)
  return SyntheticVideos(data_dir=data_dir, config=config)


def _default_process_index() -> int:
  try:
    import jax  # pylint: disable=g-import-not-at-top
    return jax.process_index()
  except Exception:  # pylint: disable=broad-except
    return 0


def prepare_synthetic(data_dir: str, *, process_index: int | None = None,
                      wait_timeout_s: float = 7200.0, poll_s: float = 5.0,
                      **sizes: Any) -> SyntheticVideos:
  """Returns a prepared builder, generating it on process 0 if needed.

  Args:
    data_dir: tfds data directory (shared by all hosts, see module doc).
    process_index: this host's index (default `jax.process_index()`); only
      index 0 generates, the others wait.
    wait_timeout_s: how long non-zero processes wait for process 0.
    poll_s: polling interval in seconds.
    **sizes: keyword arguments of `make_config`.

  Raises:
    TimeoutError: a non-zero process waited longer than `wait_timeout_s`.
  """
  if not data_dir:
    raise ValueError('data_dir must be a directory path, got an empty string')
  config = make_config(**sizes)
  builder = _make_builder(data_dir, config)
  if builder.is_prepared():
    return builder
  if process_index is None:
    process_index = _default_process_index()
  if process_index == 0:
    start = time.time()
    logging.info('Generating synthetic videos %s into %s', config.name,
                 data_dir)
    builder.download_and_prepare()
    logging.info('Generated %s in %.1f s', config.name, time.time() - start)
    return builder
  deadline = time.time() + wait_timeout_s
  while not builder.is_prepared():
    if time.time() > deadline:
      raise TimeoutError(
          f'process {process_index} waited {wait_timeout_s:.0f} s for process 0'
          f' to build {config.name} in {data_dir}; is data_dir shared?')
    time.sleep(poll_s)
    builder = _make_builder(data_dir, config)
  return builder


def load_synthetic(data_dir: str, split: str = 'train', *,
                   resolution: int = 64, num_frames: int = 24,
                   num_train: int = 256, num_eval: int = 16,
                   camera_pan: bool = False, num_points: int = 256,
                   texture_scale: float = 1.0,
                   scene: str = 'shapes',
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
      texture_scale=texture_scale, scene=scene)
  ds = builder.as_dataset(split=split, shuffle_files=shuffle_files)
  return tfds.as_numpy(ds) if as_numpy else ds


@functools.lru_cache(maxsize=4)
def _cached_arrays(data_dir, split, num_videos, resolution, num_frames,
                   num_train, num_eval, camera_pan, num_points, with_tracks,
                   process_index, texture_scale=1.0, scene='shapes'):
  """Whole split as numpy arrays; see `load_synthetic_arrays`."""
  keys = ('video', 'points', 'occluded') if with_tracks else ('video',)
  if data_dir:
    ds = load_synthetic(
        data_dir, split, resolution=resolution, num_frames=num_frames,
        num_train=num_train, num_eval=num_eval, camera_pan=camera_pan,
        num_points=num_points, process_index=process_index,
        texture_scale=texture_scale, scene=scene)
    if not with_tracks:
      ds = ds.map(lambda ex: {'video': ex['video']})
    examples = list(tfds.as_numpy(ds.take(num_videos)))
  else:
    examples = list(scenes.generate_split(
        scene, split, num_videos, num_frames=num_frames,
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
                          texture_scale: float = 1.0,
                          scene: str = 'shapes'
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
      bool(with_tracks), process_index, float(texture_scale),
      scenes.check_scene(scene))


def synthetic_tracks_iterator(*, split: str = 'eval',
                              num_videos: int | None = None,
                              resolution: int = 64, num_frames: int = 24,
                              num_points: int = 256, camera_pan: bool = False,
                              data_dir: str | None = None,
                              num_train: int = 256, num_eval: int = 16,
                              start: int = 0, texture_scale: float = 1.0,
                              scene: str = 'shapes'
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
        texture_scale=texture_scale, scene=scene)
    for ex in tfds.as_numpy(ds):
      yield {k: ex[k] for k in ('video', 'points', 'occluded')}
    return
  yield from scenes.generate_split(
      scene, split, num_videos, start=start, num_frames=num_frames,
      resolution=resolution, num_points=num_points, camera_pan=camera_pan,
      texture_scale=texture_scale)


__all__ = ['SyntheticVideos', 'SyntheticVideosConfig', 'make_config',
           'prepare_synthetic', 'load_synthetic', 'load_synthetic_arrays',
           'synthetic_tracks_iterator']
