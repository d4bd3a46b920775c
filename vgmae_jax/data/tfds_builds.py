"""What the two generated-video tfds builders share.

`synthetic_builder.SyntheticVideos` and `photo_builder.PhotoVideos` write
generated videos with exact tracks into a local data_dir; both store one
example as

  {'video': uint8 [T, R, R, 3], 'points': float32 [N, T, 2] (x, y) in [0, 1],
   'occluded': bool [N, T], 'seed': int64}

(`TrackVideosBuilder`) and are built by `prepare`: process 0 generates, the
other processes poll until the finished dataset appears (tfds writes into a
temporary directory and renames it when complete), which needs a data_dir
that all hosts share; with host-local disks pass `process_index=0` on every
host (generation is deterministic, so the copies are identical).
"""
from __future__ import annotations

import logging
import sys
import time
from typing import Any

import numpy as np
import tensorflow_datasets as tfds
from tensorflow_datasets.core import utils as tfds_utils

_ZLIB = tfds.features.Encoding.ZLIB


class TrackVideosBuilder(tfds.core.GeneratorBasedBuilder,
                         skip_registration=True):
  """Base of the generated-video builders: version 1.0.0, nothing to
  download, the example features of the module docstring sized by the
  config's num_frames, resolution and num_points, in seed order. Subclasses
  set BUILDER_CONFIGS and generate their splits."""

  VERSION = tfds.core.Version('1.0.0')
  RELEASE_NOTES = {'1.0.0': 'Initial release.'}

  # Nothing is downloaded, so there are no checksum files next to the code.
  # (tfds' default lookup also needs the `importlib_resources` package, which
  # the pinned environment lacks.)
  @tfds_utils.classproperty
  @classmethod
  def code_path(cls):
    return None

  def _info(self) -> tfds.core.DatasetInfo:
    c = self.builder_config
    t, r, n = int(c.num_frames), int(c.resolution), int(c.num_points)
    return self.dataset_info_from_configs(
        description=sys.modules[type(self).__module__].__doc__,
        disable_shuffling=True,  # keep examples in seed order
        features=tfds.features.FeaturesDict({
            'video': tfds.features.Tensor(shape=(t, r, r, 3), dtype=np.uint8,
                                          encoding=_ZLIB),
            'points': tfds.features.Tensor(shape=(n, t, 2), dtype=np.float32,
                                           encoding=_ZLIB),
            'occluded': tfds.features.Tensor(shape=(n, t), dtype=np.bool_,
                                             encoding=_ZLIB),
            'seed': tfds.features.Scalar(dtype=np.int64),
        }))


def make_builder(builder_class: type, data_dir: str,
                 config: tfds.core.BuilderConfig) -> Any:
  """`builder_class` on `data_dir` for `config`.

  tfds refuses a custom config object that shares a predefined config's
  name, so predefined ones are passed by name.
  """
  if config.name in builder_class.builder_configs:
    return builder_class(data_dir=data_dir, config=config.name)
  return builder_class(data_dir=data_dir, config=config)


def _default_process_index() -> int:
  try:
    import jax  # pylint: disable=g-import-not-at-top
    return jax.process_index()
  except Exception:  # pylint: disable=broad-except
    return 0


def prepare(builder_class: type, data_dir: str,
            config: tfds.core.BuilderConfig, *,
            process_index: int | None = None, wait_timeout_s: float = 7200.0,
            poll_s: float = 5.0) -> Any:
  """A prepared `builder_class` builder, generated on process 0 if needed.

  Args:
    builder_class: `SyntheticVideos` or `PhotoVideos`.
    data_dir: tfds data directory (shared by all hosts, module docstring).
    config: the variant (the builder module's `make_config`).
    process_index: this host (default `jax.process_index()`); only 0 builds,
      the others wait.
    wait_timeout_s, poll_s: how long / how often the others poll.

  Raises:
    ValueError: empty data_dir. TimeoutError: a non-zero process waited
      longer than `wait_timeout_s`.
  """
  if not data_dir:
    raise ValueError('data_dir: expected a directory path, got an empty '
                     'string')
  builder = make_builder(builder_class, data_dir, config)
  if builder.is_prepared():
    return builder
  if process_index is None:
    process_index = _default_process_index()
  if process_index == 0:
    start = time.time()
    logging.info('Generating %s %s into %s', builder_class.__name__,
                 config.name, data_dir)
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
    builder = make_builder(builder_class, data_dir, config)
  return builder
