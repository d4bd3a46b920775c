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

"""TAP-Vid evaluation readers as numpy-dict generators (tapnet layout).

Input layout (one video, "TAP-Vid pickle layout"):
  {'video': uint8 [T, H, W, 3], 'points': float [N, T, 2] in [0, 1] as (x, y),
   'occluded': bool [N, T]}.
TAP-Vid-DAVIS is one pickle {video_name: such a dict}; TAP-Vid-Kinetics is a
set of pickle shards, each a list (or dict) of such dicts whose 'video' is a
list of JPEG-encoded frames (bytes). The pickles come from outside, so they
are read with `safe_pickle.load` (numpy arrays and dtypes, containers,
strings, bytes and numbers only): a pickle naming any other global is refused
with one line naming the file and the global, and nothing from it runs.

Every reader yields, per video (leading batch axis of 1):
  'video':         float32 [1, T, h, w, 3] in [-1, 1] (resized to `resolution`)
  'query_points':  float32 [1, Q, 3] as (t, y, x), pixels of the resized frame
  'target_points': float32 [1, Q, T, 2] as (x, y), same pixels
  'occluded':      bool [1, Q, T]
  'trackgroup':    int64 [1, Q], original track index ('strided' only)
  'video_name':    str
Points are scaled by (w, h) of the resized frame, so at the default 256x256
they are the raster pixels `compute_tapvid_metrics` expects. Query sampling
('first', 'strided' with stride 5) follows the TAP-Vid protocol (tapnet
`evaluation_datasets`).
"""

import glob
import io
import os
from typing import Any, Dict, Iterable, Iterator, Mapping, Optional, Tuple

import mediapy
import numpy as np
from PIL import Image

from vgmae_jax import safe_pickle
from vgmae_jax.data import synthetic

DEFAULT_RESOLUTION = (256, 256)
QUERY_STRIDE = 5

Example = Dict[str, Any]


def sample_queries_first(target_occluded: np.ndarray,
                         target_points: np.ndarray,
                         frames: np.ndarray) -> Example:
  """One query per track at its first visible frame ('first' mode).

  Tracks never visible are dropped; the others keep their order.

  Args:
    target_occluded: bool [N, T].
    target_points: float [N, T, 2] as (x, y) pixels.
    frames: [T, H, W, 3] video (any dtype; passed through).

  Returns:
    Dict with 'video' [1, T, H, W, 3], 'query_points' float32 [1, Q, 3]
    (t, y, x), 'target_points' float32 [1, Q, T, 2], 'occluded' bool [1, Q, T].
  """
  valid = np.any(~target_occluded, axis=1)
  points = target_points[valid].astype(np.float32)
  occluded = target_occluded[valid]
  first = np.argmax(~occluded, axis=1)  # first visible frame per track
  rows = np.arange(points.shape[0])
  query = np.stack([first.astype(np.float32), points[rows, first, 1],
                    points[rows, first, 0]], axis=-1).reshape(-1, 3)
  return {'video': frames[None], 'query_points': query[None],
          'target_points': points[None], 'occluded': occluded[None]}


def sample_queries_strided(target_occluded: np.ndarray,
                           target_points: np.ndarray,
                           frames: np.ndarray,
                           query_stride: int = QUERY_STRIDE) -> Example:
  """Queries on frames 0, stride, 2 * stride, ... ('strided' mode).

  Every track visible on such a frame gets a query there; the output is
  ordered by query frame, then by track index, and 'trackgroup' holds the
  original track index (a track can be queried several times).

  Args:
    target_occluded: bool [N, T].
    target_points: float [N, T, 2] as (x, y) pixels.
    frames: [T, H, W, 3] video (passed through).
    query_stride: frame stride of the queries (5 in TAP-Vid).

  Returns:
    As `sample_queries_first`, plus 'trackgroup' int64 [1, Q].
  """
  points = target_points.astype(np.float32)
  queries, tracks, occs, groups = [], [], [], []
  for t in range(0, target_occluded.shape[1], query_stride):
    idx = np.nonzero(~target_occluded[:, t])[0]
    queries.append(np.stack([np.full(idx.shape, t, np.float32),
                             points[idx, t, 1], points[idx, t, 0]], axis=-1))
    tracks.append(points[idx])
    occs.append(target_occluded[idx])
    groups.append(idx.astype(np.int64))
  num_frames = target_occluded.shape[1]
  return {
      'video': frames[None],
      'query_points': np.concatenate(queries).reshape(1, -1, 3),
      'target_points': np.concatenate(tracks).reshape(1, -1, num_frames, 2),
      'occluded': np.concatenate(occs).reshape(1, -1, num_frames),
      'trackgroup': np.concatenate(groups)[None],
  }


def resize_video(video: np.ndarray, resolution: Tuple[int, int]) -> np.ndarray:
  """Resizes uint8 [T, H, W, 3] frames to `resolution` = (h, w), uint8.

  Uses mediapy (PIL Lanczos), the resampler of the TAP-Vid reference readers.
  """
  if tuple(video.shape[1:3]) == tuple(resolution):
    return video
  return np.asarray(mediapy.resize_video(video, tuple(resolution)))


def decode_jpeg_frames(frames, name: str = 'video') -> np.ndarray:
  """Decodes a list of JPEG-encoded frames (bytes) to uint8 [T, H, W, 3]."""
  decoded = []
  for i, frame in enumerate(frames):
    if not isinstance(frame, (bytes, bytearray, np.bytes_)):
      raise ValueError(
          f'{name}: frame {i} must be JPEG-encoded bytes, got '
          f'{type(frame).__name__}.')
    try:
      with Image.open(io.BytesIO(bytes(frame))) as image:
        decoded.append(np.asarray(image.convert('RGB')))
    except Exception as e:  # PIL raises several types on corrupt data.
      raise ValueError(f'{name}: frame {i} is not a decodable JPEG: {e}') from e
  if not decoded:
    raise ValueError(f'{name}: the video has no frames.')
  shapes = {f.shape for f in decoded}
  if len(shapes) != 1:
    raise ValueError(f'{name}: frames have different sizes {sorted(shapes)}.')
  return np.stack(decoded)


def validate_example(example: Mapping[str, Any], name: str) -> None:
  """Checks one video in the TAP-Vid pickle layout; raises a clear error.

  Args:
    example: {'video': uint8 [T, H, W, 3], 'points': float [N, T, 2],
      'occluded': bool [N, T]}.
    name: video name used in the messages.

  Raises:
    KeyError: a required key is missing.
    ValueError: an array has the wrong type, dtype or shape.
  """
  if not isinstance(example, Mapping):
    raise ValueError(f'{name}: expected a dict with keys video, points, '
                     f'occluded, got {type(example).__name__}.')
  for key in ('video', 'points', 'occluded'):
    if key not in example:
      raise KeyError(f"{name}: missing key {key!r} (expected keys 'video', "
                     f"'points', 'occluded'; got {sorted(example)}).")
  video, points, occ = (example['video'], example['points'],
                        example['occluded'])
  for key, value in (('video', video), ('points', points),
                     ('occluded', occ)):
    if not isinstance(value, np.ndarray):
      raise ValueError(f'{name}: {key!r} must be a numpy array, got '
                       f'{type(value).__name__}.')
  if video.dtype != np.uint8 or video.ndim != 4 or video.shape[-1] != 3:
    raise ValueError(f"{name}: 'video' must be uint8 [T, H, W, 3], got "
                     f'{video.dtype} {video.shape}.')
  num_frames = video.shape[0]
  if (not np.issubdtype(points.dtype, np.floating) or points.ndim != 3
      or points.shape[1:] != (num_frames, 2)):
    raise ValueError(f"{name}: 'points' must be float [N, T={num_frames}, 2] "
                     f'(x, y) in [0, 1], got {points.dtype} {points.shape}.')
  if occ.dtype != np.bool_ or occ.shape != points.shape[:2]:
    raise ValueError(f"{name}: 'occluded' must be bool [N, T] = "
                     f'{points.shape[:2]}, got {occ.dtype} {occ.shape}.')


def convert_example(example: Mapping[str, Any], name: str, query_mode: str,
                    resolution: Optional[Tuple[int, int]] = DEFAULT_RESOLUTION
                    ) -> Example:
  """TAP-Vid pickle-layout video -> evaluation example with sampled queries.

  Args:
    example: one video in the TAP-Vid pickle layout (see module docstring).
    name: the video's name, stored as 'video_name'.
    query_mode: 'first' or 'strided'.
    resolution: (h, w) to resize to, or None to keep the original size.

  Returns:
    The evaluation example (module docstring).
  """
  if query_mode not in ('first', 'strided'):
    raise ValueError(
        f"query_mode must be 'first' or 'strided', got {query_mode!r}.")
  validate_example(example, name)
  frames = example['video']
  if resolution is not None:
    frames = resize_video(frames, resolution)
  frames = frames.astype(np.float32) / 255.0 * 2.0 - 1.0
  scale = np.array([frames.shape[2], frames.shape[1]], np.float32)
  points = example['points'].astype(np.float32) * scale
  if query_mode == 'first':
    converted = sample_queries_first(example['occluded'], points, frames)
  else:
    converted = sample_queries_strided(example['occluded'], points, frames)
  converted['video_name'] = name
  return converted


def _load_pickle(path: str, what: str) -> Any:
  """The pickle at `path`, read with `safe_pickle.load` (numpy's globals).

  Raises:
    FileNotFoundError: no such file.
    safe_pickle.RefusedPickle: it names a global outside numpy's arrays,
      dtypes and scalars (one line naming the file and `module.name`).
    ValueError: not a readable pickle.
  """
  if not os.path.isfile(path):
    raise FileNotFoundError(f'{what} file not found: {path!r}.')
  with open(path, 'rb') as f:
    return safe_pickle.load(f, source=f'{what} file {path!r}')


def create_davis_dataset(
    davis_points_path: str,
    query_mode: str = 'strided',
    resolution: Optional[Tuple[int, int]] = DEFAULT_RESOLUTION,
) -> Iterator[Example]:
  """TAP-Vid-DAVIS reader (one pickle of {video_name: video dict}).

  Args:
    davis_points_path: path of `tapvid_davis.pkl`.
    query_mode: 'first' or 'strided'.
    resolution: (h, w) to resize to (256x256 is the benchmark), or None.

  Yields:
    Evaluation examples (module docstring), in the pickle's key order.

  Raises:
    FileNotFoundError: the file does not exist.
    ValueError / KeyError: the content is not in the DAVIS layout.
  """
  data = _load_pickle(davis_points_path, 'TAP-Vid-DAVIS')
  if not isinstance(data, Mapping):
    raise ValueError(f'TAP-Vid-DAVIS pickle {davis_points_path!r} must hold a '
                     f'dict {{video_name: video dict}}, got '
                     f'{type(data).__name__}.')
  for video_name, example in data.items():
    yield convert_example(example, str(video_name), query_mode, resolution)


def _kinetics_shards(kinetics_path) -> list:
  if isinstance(kinetics_path, (list, tuple)):
    paths = list(kinetics_path)
  elif os.path.isdir(kinetics_path):
    paths = sorted(glob.glob(os.path.join(kinetics_path, '*_of_*.pkl')))
  else:
    paths = sorted(glob.glob(kinetics_path))
  if not paths:
    raise FileNotFoundError(
        f'no TAP-Vid-Kinetics shards found at {kinetics_path!r} (a directory '
        "with '*_of_*.pkl' files, a glob pattern or a list of files).")
  return paths


def create_kinetics_dataset(
    kinetics_path,
    query_mode: str = 'strided',
    resolution: Optional[Tuple[int, int]] = DEFAULT_RESOLUTION,
) -> Iterator[Example]:
  """TAP-Vid-Kinetics reader (pickle shards of JPEG-encoded videos).

  Args:
    kinetics_path: a directory holding '*_of_*.pkl' shards, a glob pattern or
      a list of shard paths. Shards are read in sorted order.
    query_mode: 'first' or 'strided'.
    resolution: (h, w) to resize to, or None.

  Yields:
    Evaluation examples; 'video_name' is the entry's 'video_id' if present,
    else '<shard file name>/<index>'.

  Raises:
    FileNotFoundError: no shard matches, or a listed shard does not exist.
    ValueError / KeyError: a shard or video is malformed.
  """
  for path in _kinetics_shards(kinetics_path):
    data = _load_pickle(path, 'TAP-Vid-Kinetics shard')
    if isinstance(data, Mapping):
      data = list(data.values())
    if not isinstance(data, (list, tuple)):
      raise ValueError(f'TAP-Vid-Kinetics shard {path!r} must hold a list of '
                       f'video dicts, got {type(data).__name__}.')
    for index, example in enumerate(data):
      name = f'{os.path.basename(path)}/{index}'
      if isinstance(example, Mapping) and 'video_id' in example:
        name = str(example['video_id'])
      if not isinstance(example, Mapping) or 'video' not in example:
        validate_example(example, name)  # raises the clear error
      example = dict(example)
      video = example['video']
      if isinstance(video, (list, tuple)) or (
          isinstance(video, np.ndarray) and video.dtype.kind in 'OS'):
        example['video'] = decode_jpeg_frames(video, name)
      yield convert_example(example, name, query_mode, resolution)


def create_synthetic_dataset(
    examples: Iterable[Mapping[str, Any]],
    query_mode: str = 'strided',
    resolution: Optional[Tuple[int, int]] = DEFAULT_RESOLUTION,
) -> Iterator[Example]:
  """Evaluation examples from any iterable of TAP-Vid-layout dicts.

  Meant for `vgmae_jax.data.synthetic` scenes (pass its generator), but any
  source of {'video', 'points', 'occluded'} dicts works.

  Args:
    examples: iterable of TAP-Vid pickle-layout dicts, optionally carrying
      'video_name' (default 'synthetic/<index>').
    query_mode: 'first' or 'strided'.
    resolution: (h, w) to resize to, or None.

  Yields:
    Evaluation examples.
  """
  for index, example in enumerate(examples):
    name = f'synthetic/{index}'
    if isinstance(example, Mapping) and 'video_name' in example:
      name = str(example['video_name'])
    yield convert_example(example, name, query_mode, resolution)


# How many synthetic eval videos a config's `num_videos = -1` ("all") means:
# the generator has no natural end, so "all" is this fixed, small set.
SYNTHETIC_EVAL_ALL = 8


def synthetic_eval_videos(num_videos: int, *, num_frames: int = 24,
                          resolution: int = 256, num_points: int = 256,
                          camera_pan: bool = False,
                          texture_scale: float = 1.0, first_video: int = 0
                          ) -> Iterator[Dict[str, Any]]:
  """The held-out synthetic videos first_video .. first_video + num_videos - 1
  (default 0..num_videos-1), named for the evaluator.

  One definition of "the synthetic eval set" for every evaluation path (the
  trainer's zero-shot hook, `vgmae_jax.evals.evaluator`, the readout scoring):
  `synthetic.generate_split('eval', ...)` (the videos the tfds builder stores
  as its eval split) with these parameters; pass the training data's
  camera_pan and texture_scale so the held-out clips match it. Imports no
  TensorFlow. (The real-photo eval set is `photo_sets.photo_eval_videos`.)

  A later `first_video` gives a disjoint set, e.g. validation videos for
  choosing a checkpoint apart from the videos that are reported.

  Yields:
    {'video': uint8 [T, R, R, 3], 'points': float32 [N, T, 2] in [0, 1],
     'occluded': bool [N, T], 'video_name': 'synthetic_eval/<i>'} (i the
    eval-split index); feed them to `create_synthetic_dataset`.
  """
  if num_videos < 0:
    raise ValueError(f'num_videos: expected >= 0, got {num_videos}')
  if first_video < 0:
    raise ValueError(f'first_video: expected >= 0, got {first_video}')
  videos = synthetic.generate_split(
      'eval', num_videos, start=first_video, resolution=resolution,
      num_frames=num_frames, num_points=num_points, camera_pan=camera_pan,
      texture_scale=texture_scale)
  for i, video in enumerate(videos, start=first_video):
    yield dict(video, video_name=f'synthetic_eval/{i}')


def create_kubric_dataset(
    data_dir: str,
    split: str = 'validation',
    query_mode: str = 'random',
    resolution: Optional[Tuple[int, int]] = DEFAULT_RESOLUTION,
    num_tracks: int = 256,
    seed: int = 0,
    max_videos: Optional[int] = None,
    **track_kwargs,
) -> Iterator[Example]:
  """Kubric MOVi-E evaluation reader (tracks computed by `data.kubric`).

  Args:
    data_dir: tfds data_dir holding `movi_e/256x256`.
    split: tfds split ('validation' is the TAP-Vid Kubric eval split).
    query_mode: 'random' (the reference Kubric eval: the `num_tracks` queries
      sampled with a bias toward objects, each at its own random frame; score
      with metric mode 'strided'), or 'first' / 'strided' to re-sample
      queries from the tracks like the other datasets.
    resolution: (h, w) to resize to, or None.
    num_tracks: tracks sampled per video.
    seed: sampling seed (per-video streams are derived from it).
    max_videos: stop after this many videos (None: the whole split).
    **track_kwargs: passed to `kubric.create_kubric_tracks_dataset`.

  Yields:
    Evaluation examples; with 'random', 'trackgroup' is 0..N-1.
  """
  from vgmae_jax.data import kubric  # pylint: disable=g-import-not-at-top
  if query_mode not in ('random', 'first', 'strided'):
    raise ValueError("query_mode must be 'random', 'first' or 'strided', got "
                     f'{query_mode!r}.')
  videos = kubric.create_kubric_tracks_dataset(
      data_dir, split, num_tracks=num_tracks, seed=seed, max_videos=max_videos,
      **track_kwargs)
  for example in videos:
    name = str(example['video_name'])
    if query_mode != 'random':
      yield convert_example(example, name, query_mode, resolution)
      continue
    validate_example(example, name)
    frames = example['video']
    h, w = frames.shape[1:3]
    if resolution is not None:
      frames = resize_video(frames, resolution)
    new_h, new_w = frames.shape[1:3]
    scale = np.array([new_w, new_h], np.float32)
    query = example['query_points'].astype(np.float32)
    query = query * np.array([1.0, new_h / h, new_w / w], np.float32)
    yield {
        'video': (frames.astype(np.float32) / 255.0 * 2.0 - 1.0)[None],
        'query_points': query[None],
        'target_points': (example['points'].astype(np.float32) * scale)[None],
        'occluded': example['occluded'][None],
        'trackgroup': np.arange(query.shape[0], dtype=np.int64)[None],
        'video_name': name,
    }
