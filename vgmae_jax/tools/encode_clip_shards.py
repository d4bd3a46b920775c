r"""Pre-decodes videos into JPEG frame shards for `data.dataset='clip_shards'`.

  python -m vgmae_jax.tools.encode_clip_shards \
      --video_glob='/data/k400/train/**/*.mp4' --out_dir=/data/k400_shards/train \
      [--short_side=224] [--jpeg_quality=90] [--num_shards=0] [--max_frames=0] \
      [--num_workers=0]

Every video is decoded once (FFmpeg, `video_files.iter_frames`), each frame's
short side is resized to `--short_side` (antialiased bilinear,
`transforms.resize_short_side`, aspect kept; frames already smaller are kept
as they are, never upscaled) and encoded as JPEG (PIL, `--jpeg_quality`).
Videos are split into `--num_shards` contiguous blocks in sorted path order,
one ArrayRecord record per video (format: `vgmae_jax.data.clip_shards`),
shard files `clips-00000-of-00004.array_record`, ... Then `index.json`
lists the shards (records each), every video (source, shard, record,
frames, stored size), the videos that failed to decode (skipped, with the
error), the settings and the command. The output directory must not hold
shards already.
"""
from __future__ import annotations

import concurrent.futures
import io
import json
import math
import os
import shlex
import sys
import time
from typing import Sequence

from absl import flags
import numpy as np
from PIL import Image

from vgmae_jax import cli
from vgmae_jax.data import clip_shards
from vgmae_jax.data import transforms
from vgmae_jax.data import video_files

VIDEOS_PER_SHARD = 1000  # --num_shards=0
_RESIZE_CHUNK = 16        # frames resized per numpy call


def encode_video(path: str, *, short_side: int, jpeg_quality: int,
                 max_frames: int = 0) -> tuple[list[bytes], int, int]:
  """(JPEG bytes of every frame, stored height, stored width) of one video.

  Args:
    path: video file.
    short_side: frames with a longer short side are resized to it.
    jpeg_quality: PIL JPEG quality, 1..95.
    max_frames: keep only the first max_frames frames (0 = all).

  Raises:
    Exception: FFmpeg's error for an unreadable file; ValueError when it
      decodes no frame.
  """
  jpegs, size = [], None

  def flush(chunk):
    nonlocal size
    frames = np.stack(chunk)
    if min(frames.shape[1:3]) > short_side:
      frames = transforms.resize_short_side(frames, short_side)
    size = frames.shape[1:3]
    for frame in frames:
      buf = io.BytesIO()
      Image.fromarray(frame).save(buf, 'JPEG', quality=jpeg_quality)
      jpegs.append(buf.getvalue())

  chunk = []
  for frame in video_files.iter_frames(path, limit=max_frames or None):
    chunk.append(frame)
    if len(chunk) == _RESIZE_CHUNK:
      flush(chunk)
      chunk = []
  if chunk:
    flush(chunk)
  if not jpegs:
    raise ValueError('decoded no frames')
  return jpegs, int(size[0]), int(size[1])


def _error_line(e: Exception) -> str:
  message = (str(e).strip().splitlines() or [''])[-1]
  return f'{type(e).__name__}: {message}'


def encode_videos(paths: Sequence[str], out_dir: str, *,
                  short_side: int = 224, jpeg_quality: int = 90,
                  num_shards: int = 0, max_frames: int = 0,
                  num_workers: int = 0, command: str = '') -> dict:
  """Writes the shards and index.json of `paths` to `out_dir`.

  Args:
    paths: video files; sorted here (the record order).
    out_dir: created if missing; must hold no shards yet.
    short_side, jpeg_quality, max_frames: see `encode_video`.
    num_shards: shard files (0 = one per VIDEOS_PER_SHARD videos).
    num_workers: videos encoded at once (threads; 0 = min(8, cores)).
    command: the command line recorded in index.json.

  Returns:
    The index (also written to out_dir/index.json).

  Raises:
    ValueError: bad settings, or `out_dir` already holds shards.
  """
  # pylint: disable-next=g-import-not-at-top
  from array_record.python import array_record_module
  paths = sorted(paths)
  if not paths:
    raise ValueError('no videos to encode')
  if num_shards < 0 or num_shards > len(paths):
    raise ValueError(f'num_shards must be in [0, {len(paths)}] (at most one '
                     f'shard per video), got {num_shards}')
  num_shards = num_shards or math.ceil(len(paths) / VIDEOS_PER_SHARD)
  if short_side < 1 or not 1 <= jpeg_quality <= 95 or max_frames < 0:
    raise ValueError(f'expected short_side >= 1, jpeg_quality in [1, 95], '
                     f'max_frames >= 0; got {short_side}, {jpeg_quality}, '
                     f'{max_frames}')
  os.makedirs(out_dir, exist_ok=True)
  existing = [n for n in os.listdir(out_dir) if n.endswith('.array_record')]
  if existing:
    raise ValueError(f'{out_dir!r} already holds {len(existing)} .array_record'
                     ' files (expected a new or empty directory)')
  workers = num_workers or min(8, os.cpu_count() or 1)
  t0 = time.time()

  def encode(path):
    try:
      return encode_video(path, short_side=short_side,
                          jpeg_quality=jpeg_quality, max_frames=max_frames)
    except Exception as e:  # pylint: disable=broad-except
      return e

  shards, videos, failed, total_bytes = [], [], [], 0
  with concurrent.futures.ThreadPoolExecutor(workers) as pool:
    for k in range(num_shards):
      block = paths[k * len(paths) // num_shards:
                    (k + 1) * len(paths) // num_shards]
      name = clip_shards.shard_name(k, num_shards)
      tmp = os.path.join(out_dir, name + '.tmp')
      writer = array_record_module.ArrayRecordWriter(
          tmp, clip_shards.WRITER_OPTIONS)
      records = 0
      # Bounded look-ahead: at most 2 * workers videos in memory.
      for start in range(0, len(block), 2 * workers):
        part = block[start:start + 2 * workers]
        for path, result in zip(part, pool.map(encode, part)):
          if isinstance(result, Exception):
            failed.append({'source': path, 'error': _error_line(result)})
            print(f'skipped {path}: {_error_line(result)}', file=sys.stderr)
            continue
          jpegs, height, width = result
          record = clip_shards.encode_record(jpegs, height=height,
                                             width=width, source=path)
          writer.write(record)
          total_bytes += len(record)
          videos.append({'source': path, 'shard': k, 'record': records,
                         'frames': len(jpegs), 'height': height,
                         'width': width})
          records += 1
      writer.close()
      os.replace(tmp, os.path.join(out_dir, name))
      shards.append({'file': name, 'records': records})
  index = {
      'format': 'vgmae_jax clip shards', 'version': clip_shards.VERSION,
      'short_side': short_side, 'jpeg_quality': jpeg_quality,
      'max_frames': max_frames, 'command': command,
      'num_videos': len(videos), 'num_frames': sum(v['frames'] for v in videos),
      'bytes': total_bytes, 'seconds': round(time.time() - t0, 1),
      'shards': shards, 'videos': videos, 'failed': failed}
  tmp = os.path.join(out_dir, clip_shards.INDEX_FILE + '.tmp')
  with open(tmp, 'w') as f:
    json.dump(index, f, indent=1)
  os.replace(tmp, os.path.join(out_dir, clip_shards.INDEX_FILE))
  return index


def main(argv):
  del argv  # cli.run rejects extra arguments
  f = flags.FLAGS
  if not f.video_glob:
    raise cli.UsageError('--video_glob: not set (expected a directory, glob '
                         'or comma-separated list of videos)')
  try:
    paths = video_files.list_video_files(f.video_glob)
  except ValueError as e:
    raise cli.UsageError(f'--video_glob: {e}') from None
  for name, low, high in (('short_side', 1, None), ('jpeg_quality', 1, 95),
                          ('num_shards', 0, len(paths)),
                          ('max_frames', 0, None), ('num_workers', 0, None)):
    value = getattr(f, name)
    if value < low or (high is not None and value > high):
      bound = f'in [{low}, {high}]' if high is not None else f'>= {low}'
      raise cli.UsageError(f'--{name}: expected {bound}, got {value}')
  if os.path.exists(f.out_dir) and not os.path.isdir(f.out_dir):
    raise cli.UsageError(f'--out_dir: {f.out_dir!r} is not a directory')
  if os.path.isdir(f.out_dir) and any(
      n.endswith('.array_record') for n in os.listdir(f.out_dir)):
    raise cli.UsageError(f'--out_dir: {f.out_dir!r} already holds shards '
                         '(expected a new or empty directory)')
  command = shlex.join(['python', '-m', 'vgmae_jax.tools.encode_clip_shards']
                       + sys.argv[1:])
  index = encode_videos(paths, f.out_dir, short_side=f.short_side,
                        jpeg_quality=f.jpeg_quality, num_shards=f.num_shards,
                        max_frames=f.max_frames, num_workers=f.num_workers,
                        command=command)
  print(f"wrote {len(index['shards'])} shards of {index['num_videos']} videos "
        f"({index['num_frames']} frames, {index['bytes'] / 2**20:.1f} MiB) to "
        f"{f.out_dir}; {len(index['failed'])} skipped (index.json)")


if __name__ == '__main__':
  flags.DEFINE_string('video_glob', None, 'videos: a directory, glob or '
                      'comma-separated list (video_files.list_video_files)')
  flags.DEFINE_string('out_dir', None, 'output directory (new or empty)')
  flags.DEFINE_integer('short_side', 224, 'stored short side (never '
                       'upscaled)')
  flags.DEFINE_integer('jpeg_quality', 90, 'JPEG quality, 1..95')
  flags.DEFINE_integer('num_shards', 0, f'shard files (0 = one per '
                       f'{VIDEOS_PER_SHARD} videos)')
  flags.DEFINE_integer('max_frames', 0, 'frames kept per video (0 = all)')
  flags.DEFINE_integer('num_workers', 0, 'videos encoded at once (0 = '
                       'min(8, cores))')
  flags.mark_flags_as_required(['video_glob', 'out_dir'])
  cli.run(main)
