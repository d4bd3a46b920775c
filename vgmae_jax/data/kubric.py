# Copyright 2026 The vgmae_jax Authors.
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""Kubric MOVi-E (tfds `movi_e/256x256`): pretraining clips and tracked videos.

The data is read from a local tfds `data_dir` that holds a prepared
`movi_e/256x256` (e.g. a copy of gs://kubric-public/tfds); the builder is
restored from the files there, no Kubric code is needed. Two entry points:

* `create_kubric_pretrain_dataset`: tf.data clips {'video': uint8 [T, S, S, 3]}.
* `create_kubric_tracks_dataset`: numpy TAP-Vid-layout dicts with point tracks
  computed from the MOVi-E annotations by `kubric_tracks.compute_tracks`
  (how, and the output layout: that module's docstring).
"""

from typing import Any, Dict, Iterator, Optional

import numpy as np

from vgmae_jax.data import kubric_features
from vgmae_jax.data import kubric_tracks

BUILDER_NAME = 'movi_e/256x256'
NUM_FRAMES = kubric_features.NUM_FRAMES


def load_builder(data_dir: str, builder_name: str = BUILDER_NAME):
  """Returns the tfds builder of `builder_name` restored from `data_dir`.

  Raises:
    FileNotFoundError: no prepared dataset of that name is in `data_dir`.
  """
  import tensorflow_datasets as tfds  # pylint: disable=g-import-not-at-top
  try:
    return tfds.builder(builder_name, data_dir=data_dir)
  except Exception as e:  # tfds raises DatasetNotFoundError and others.
    raise FileNotFoundError(
        f'no prepared tfds dataset {builder_name!r} in data_dir '
        f'{data_dir!r} (expected {data_dir}/{builder_name}/<version>/ with '
        f'dataset_info.json): {e}') from e


def create_kubric_tracks_dataset(
    data_dir: str,
    split: str = 'validation',
    *,
    num_tracks: int = 256,
    num_frames: Optional[int] = None,
    query_frame0: bool = False,
    seed: int = 0,
    max_videos: Optional[int] = None,
    shuffle_files: bool = False,
    builder_name: str = BUILDER_NAME,
    **track_kwargs,
) -> Iterator[Dict[str, Any]]:
  """MOVi-E videos with computed point tracks, as numpy dicts.

  Args:
    data_dir: local tfds data_dir holding `builder_name`.
    split: tfds split ('train', 'validation', 'test').
    num_tracks: tracks per video (256 for eval, 16 for readout training).
    num_frames: keep the first `num_frames` of the 24 frames (None: all).
    query_frame0: sample all queries on frame 0 (tracks visible at frame 0).
    seed: video i uses `np.random.default_rng([seed, i])`.
    max_videos: stop after this many videos (None: the whole split).
    shuffle_files: shuffle the tfds file order (training).
    builder_name: tfds name/config.
    **track_kwargs: `sampling_stride`, `max_sampled_frac`, `use_normals`.

  Yields:
    `kubric_tracks.compute_tracks` outputs.
  """
  import tensorflow_datasets as tfds  # pylint: disable=g-import-not-at-top
  builder = load_builder(data_dir, builder_name)
  features = dict(kubric_tracks.TRACK_FEATURES)
  if not track_kwargs.get('use_normals', True):
    del features['normal']
  ds = builder.as_dataset(split=split, shuffle_files=shuffle_files,
                          decoders=tfds.decode.PartialDecoding(features))
  if max_videos is not None:
    ds = ds.take(max_videos)
  for index, example in enumerate(tfds.as_numpy(ds)):
    yield kubric_tracks.compute_tracks(
        example, num_tracks, np.random.default_rng([seed, index]),
        num_frames=num_frames, query_frame0=query_frame0, **track_kwargs)


def create_kubric_pretrain_dataset(
    data_dir: str,
    split: str = 'train',
    num_frames: int = 16,
    image_size: int = 256,
    *,
    random_start: bool = False,
    shuffle_files: bool = False,
    seed: int = 0,
    builder_name: str = BUILDER_NAME,
):
  """tf.data of MOVi-E clips for pretraining (unbatched, not repeated).

  Only the 'video' feature is read; frames stay PNG-encoded until the chosen
  `num_frames` are sliced out, so unused frames are never decoded.

  Args:
    data_dir: local tfds data_dir holding `builder_name`.
    split: tfds split, or a per-host split (`tfds.split_for_jax_process`).
    num_frames: clip length T (at most the 24 frames of a video).
    image_size: output side S; frames are area-resized when S != 256.
    random_start: random clip start (seeded); else the first `num_frames`.
    shuffle_files: shuffle the tfds file order.
    seed: seed of the file shuffling and of the clip starts.
    builder_name: tfds name/config.

  Returns:
    tf.data.Dataset of {'video': uint8 [T, S, S, 3]}.

  Raises:
    FileNotFoundError: the dataset is not prepared in `data_dir`.
    ValueError: `num_frames` exceeds the video length.
  """
  import tensorflow as tf  # pylint: disable=g-import-not-at-top
  import tensorflow_datasets as tfds  # pylint: disable=g-import-not-at-top
  builder = load_builder(data_dir, builder_name)
  total, src_h, src_w = builder.info.features['video'].shape[:3]
  if total is not None and not 1 <= num_frames <= total:
    raise ValueError(f'num_frames must be in [1, {total}], got {num_frames}.')
  ds = builder.as_dataset(
      split=split, shuffle_files=shuffle_files,
      read_config=tfds.ReadConfig(shuffle_seed=seed),
      decoders=tfds.decode.PartialDecoding(
          {'video': True}, decoders={'video': tfds.decode.SkipDecoding()}))

  def clip(index, example):
    frames = example['video']  # tf.string [24] of PNG bytes
    start = 0
    if random_start:
      start = tf.random.stateless_uniform(
          [], seed=tf.stack([tf.cast(seed, tf.int64), index]), minval=0,
          maxval=tf.shape(frames, out_type=tf.int64)[0] - num_frames + 1,
          dtype=tf.int64)
    frames = frames[start:start + num_frames]
    video = tf.map_fn(lambda f: tf.io.decode_png(f, channels=3), frames,
                      fn_output_signature=tf.TensorSpec([None, None, 3],
                                                        tf.uint8))
    if (src_h, src_w) != (image_size, image_size):
      video = tf.image.resize(video, (image_size, image_size), method='area')
      video = tf.cast(tf.clip_by_value(tf.round(video), 0, 255), tf.uint8)
    video = tf.ensure_shape(video, [num_frames, image_size, image_size, 3])
    return {'video': video}

  return ds.enumerate().map(clip, num_parallel_calls=tf.data.AUTOTUNE)
