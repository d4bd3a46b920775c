"""Clips from video files (Kinetics / DAVIS mp4s and the like).

Decoding uses FFmpeg through `imageio-ffmpeg`: one decoder thread per clip,
FFmpeg's `select` filter keeps only the clip's frames (those before the clip
are decoded but neither converted to RGB nor piped) and FFmpeg stops after the
clip. Frames are counted by one decode of the whole file, cached per reader by
`FrameCounts`. Not through mediapy, whose `VideoReader` decodes the whole file
to count frames before every read, and whose 1.2.7 release passes ffmpeg's
`-vsync`, which the ffmpeg 9 that imageio-ffmpeg 0.8 bundles rejects.
A clip is `num_frames` frames taken every `frame_stride` frames, its short
side resized to `image_size` (antialiased bilinear) and centre-cropped to
`image_size` x `image_size`, as the authors did at 224 (only the central
square is resized: `transforms.resize_short_side_center_crop`).

Corrupt, unreadable or too-short videos never raise: `load_clip` logs a
warning and returns None, and the generators skip them.

Entry points:
  list_video_files(spec)          directory / glob / comma-separated list
  iter_frames(path)               every decoded frame, uint8 [H, W, 3]
  clip_start(n, span, u)          the clip-start rule of every stored reader
  load_clip(path, ...)            one uint8 clip [k, S, S, 3] or None
  video_clip_generator(files,...) python generator of {'video': uint8 clip}
  create_video_files_dataset(...) the same as a tf.data.Dataset
The training pipeline (`input_pipeline`) calls `load_clip` directly with
clip starts derived from (seed, position), which makes it exactly resumable.
"""
from __future__ import annotations

import collections
import glob
import logging
import os
from typing import Iterator, Sequence

import imageio_ffmpeg
import numpy as np

from vgmae_jax.data import positions
from vgmae_jax.data import transforms

VIDEO_EXTENSIONS = ('.mp4', '.m4v', '.mov', '.avi', '.mkv', '.webm', '.mpg',
                    '.mpeg')
logger = logging.getLogger(__name__)


def list_video_files(spec: str | Sequence[str]) -> list[str]:
  """Expands a file spec into a sorted, de-duplicated list of video paths.

  Args:
    spec: a directory (searched recursively for VIDEO_EXTENSIONS), a glob
      (`**` allowed), a file path, or a comma-separated string / list of any
      of these.

  Returns:
    Sorted list of paths.

  Raises:
    ValueError: when nothing matches.
  """
  items = spec.split(',') if isinstance(spec, str) else list(spec)
  files = set()
  for item in (i.strip() for i in items):
    if not item:
      continue
    if os.path.isdir(item):
      for root, _, names in os.walk(item):
        files.update(os.path.join(root, n) for n in names
                     if n.lower().endswith(VIDEO_EXTENSIONS))
    elif glob.has_magic(item):
      files.update(p for p in glob.glob(item, recursive=True)
                   if os.path.isfile(p))
    elif os.path.isfile(item):
      files.add(item)
    else:
      logger.warning('Video spec item %r matches nothing', item)
  if not files:
    raise ValueError(f'video spec {spec!r} matches no video files')
  return sorted(files)


def count_frames(path: str) -> int:
  """Number of video frames (FFmpeg decodes the whole file once to count)."""
  return int(imageio_ffmpeg.count_frames_and_secs(path)[0])


class FrameCounts:
  """A reader's cache of `count_frames`, keyed by (path, size, mtime).

  Each file is counted once per reader, not once per clip; a file that
  changes on disk is counted again. Failures are not cached (they raise
  every time, so the caller's fallback path sees them). Thread-safe: a race
  only counts a file twice.
  """

  def __init__(self):
    self._counts = {}

  def __call__(self, path: str) -> int:
    stat = os.stat(path)  # raises for a missing file
    key = (path, stat.st_size, stat.st_mtime_ns)
    count = self._counts.get(key)
    if count is None:
      count = self._counts[key] = count_frames(path)
    return count

  def __len__(self) -> int:
    return len(self._counts)


def iter_frames(path: str, *, vf: str | None = None, limit: int | None = None
                ) -> Iterator[np.ndarray]:
  """Yields the decoded frames of `path` one at a time, uint8 [H, W, 3].

  Args:
    path: video file.
    vf: an FFmpeg filter graph applied before the frames are piped (e.g. a
      `select`); None = every frame.
    limit: stop after this many frames (None = to the end of the file).

  Raises:
    Exception: anything FFmpeg or the container raises (corrupt file).
  """
  output = ['-fps_mode', 'passthrough']  # every selected frame, once
  if vf:
    output += ['-vf', vf]
  if limit is not None:
    output += ['-frames:v', str(limit)]
  # One decoder thread: clips decode in parallel already (input_pipeline's
  # pool), and frame threads cost CPU time; FFmpeg's decoders give the same
  # frames with any thread count.
  gen = imageio_ffmpeg.read_frames(path, input_params=['-threads', '1'],
                                   output_params=output)
  try:
    width, height = next(gen)['size']
    for count, frame in enumerate(gen, 1):
      yield np.frombuffer(frame, np.uint8).reshape(height, width, 3)
      if limit is not None and count >= limit:
        break
  finally:
    gen.close()  # stops FFmpeg when the clip ends early in the file


def _decode(path: str, *, vf: str | None = None, limit: int | None = None,
            keep: int | None = None) -> list[np.ndarray]:
  """Frames uint8 [H, W, 3] from FFmpeg: the first `limit` frames (all by
  default), of which the last `keep` are kept."""
  return list(collections.deque(iter_frames(path, vf=vf, limit=limit),
                                maxlen=keep))


def clip_start(total: int, span: int, start_fraction: float | None) -> int:
  """First frame of a clip of `span` frames in a video of `total` frames.

  start = floor(u * (total - span + 1)) for u = start_fraction in [0, 1)
  (clamped to total - span), so every start is equally likely for uniform u;
  None takes the central clip, start = (total - span) // 2. Shared by every
  reader of stored videos (`video_files`, `clip_shards`).

  Raises:
    ValueError: total < span.
  """
  if total < span:
    raise ValueError(f'has {total} frames, fewer than the clip span {span}')
  if start_fraction is None:
    return (total - span) // 2
  return min(int(start_fraction * (total - span + 1)), total - span)


def read_frames(path: str, num_frames: int, *, stride: int = 1,
                start_fraction: float | None = None,
                frame_counts=None) -> np.ndarray:
  """Decodes one clip at the file's resolution.

  FFmpeg's `select` filter keeps frames start, start + stride, ... (by
  decoded frame index), so only those are converted to RGB and piped, and
  FFmpeg stops after the last. A file that decodes fewer frames than it
  counted is decoded whole and its last span frames taken (as before).

  Args:
    path: video file.
    num_frames: k >= 1.
    stride: frame step >= 1; the clip spans (k - 1) * stride + 1 frames.
    start_fraction: u in [0, 1): start = floor(u * (n - span + 1)) for a video
      of n frames; None takes the central clip, start = (n - span) // 2
      (`clip_start`).
    frame_counts: callable path -> n, e.g. a `FrameCounts` cache (default
      `count_frames`).

  Returns:
    uint8 [k, H, W, 3].

  Raises:
    Exception: anything FFmpeg or the container raises (corrupt file), or
      ValueError for a video shorter than the clip span.
  """
  span = positions.clip_span(num_frames, stride)
  total = (count_frames if frame_counts is None else frame_counts)(path)
  start = clip_start(total, span, start_fraction)
  select = (f'select=between(n\\,{start}\\,{start + span - 1})*'
            f'not(mod(n-{start}\\,{stride}))')
  frames = _decode(path, vf=select, limit=num_frames)
  if len(frames) < num_frames:  # fewer decodable frames than counted
    frames = _decode(path, keep=span)
    if len(frames) < span:
      raise ValueError(f'decoded {len(frames)} frames, fewer than the clip '
                       f'span {span}')
    frames = frames[::stride]  # of the last span frames
  return np.stack(frames)


def load_clip(path: str, *, num_frames: int, image_size: int,
              frame_stride: int = 1, start_fraction: float | None = None,
              frame_counts=None) -> np.ndarray | None:
  """Decodes, resizes (short side) and centre-crops one clip; None on failure.

  Args:
    path: video file.
    num_frames: k.
    image_size: S, output side.
    frame_stride: frame step.
    start_fraction: see `read_frames` (None = central clip).
    frame_counts: see `read_frames` (a `FrameCounts` to count once per file).

  Returns:
    uint8 [k, S, S, 3], or None (with a logged warning) when the file is
    corrupt, unreadable or shorter than the clip.
  """
  try:
    clip = read_frames(path, num_frames, stride=frame_stride,
                       start_fraction=start_fraction,
                       frame_counts=frame_counts)
  except Exception as e:  # pylint: disable=broad-except
    message = (str(e).strip().splitlines() or [''])[-1]
    logger.warning('Skipping video %s: %s: %s', path, type(e).__name__,
                   message)
    return None
  # Resizes only the square the crop keeps: the same pixels as
  # center_crop(resize_short_side(clip)), bit for bit.
  return transforms.resize_short_side_center_crop(clip, image_size)


def shard_files(files: Sequence[str], process_index: int,
                process_count: int) -> list[str]:
  """Files of host `process_index`: every process_count-th, disjoint."""
  if not 0 <= process_index < process_count:
    raise ValueError(f'process_index must be in [0, {process_count}), got '
                     f'{process_index}')
  return list(files[process_index::process_count])


def video_clip_generator(files: str | Sequence[str], *, num_frames: int,
                         image_size: int, frame_stride: int = 1,
                         random_start: bool = True, shuffle: bool = True,
                         repeat: bool = False, seed: int = 0,
                         process_index: int = 0, process_count: int = 1
                         ) -> Iterator[dict[str, np.ndarray]]:
  """Yields {'video': uint8 [k, S, S, 3], 'path': str}; skips bad files.

  Args:
    files: file list or spec (see `list_video_files`).
    num_frames, image_size, frame_stride: clip shape, see `load_clip`.
    random_start: random clip start (seeded); else the central clip.
    shuffle: shuffle the file order every epoch (seeded).
    repeat: loop forever (epochs reshuffled); else one pass.
    seed: non-negative int.
    process_index, process_count: this host's shard of the file list.

  Raises:
    ValueError: when a whole pass yields nothing (every file bad) with
      `repeat=True`, instead of looping forever.
  """
  if isinstance(files, str):
    files = list_video_files(files)
  files = shard_files(files, process_index, process_count)
  counts = FrameCounts()
  epoch = 0
  while True:
    order = np.arange(len(files))
    rng = np.random.default_rng([seed, process_index, epoch])
    if shuffle:
      order = rng.permutation(len(files))
    yielded = 0
    for i in order:
      u = float(rng.random()) if random_start else None
      clip = load_clip(files[i], num_frames=num_frames, image_size=image_size,
                       frame_stride=frame_stride, start_fraction=u,
                       frame_counts=counts)
      if clip is not None:
        yielded += 1
        yield {'video': clip, 'path': files[i]}
    if not repeat:
      return
    if not yielded:
      raise ValueError(f'no readable clip in {len(files)} files of shard '
                       f'{process_index}/{process_count}')
    epoch += 1


def create_video_files_dataset(files: str | Sequence[str], *, num_frames: int,
                               image_size: int, frame_stride: int = 1,
                               random_start: bool = True, shuffle: bool = True,
                               repeat: bool = False, seed: int = 0,
                               process_index: int | None = None,
                               process_count: int | None = None):
  """`video_clip_generator` as a tf.data.Dataset of {'video': uint8 clip}.

  Args:
    files, num_frames, image_size, frame_stride, random_start, shuffle,
      repeat, seed: see `video_clip_generator`.
    process_index, process_count: host shard (default: jax.process_index()
      and jax.process_count()).

  Returns:
    tf.data.Dataset of {'video': uint8 [k, S, S, 3]} (unbatched).
  """
  import tensorflow as tf  # pylint: disable=g-import-not-at-top
  if process_index is None or process_count is None:
    import jax  # pylint: disable=g-import-not-at-top
    process_index, process_count = jax.process_index(), jax.process_count()
  if isinstance(files, str):
    files = list_video_files(files)
  files = list(files)

  def gen():
    for ex in video_clip_generator(
        files, num_frames=num_frames, image_size=image_size,
        frame_stride=frame_stride, random_start=random_start, shuffle=shuffle,
        repeat=repeat, seed=seed, process_index=process_index,
        process_count=process_count):
      yield {'video': ex['video']}

  spec = {'video': tf.TensorSpec((num_frames, image_size, image_size, 3),
                                 tf.uint8)}
  return tf.data.Dataset.from_generator(gen, output_signature=spec)
