"""Pre-decoded videos: every frame stored once as JPEG, in ArrayRecord shards.

Decoding an mp4 clip at a random start decodes every frame before it (about
150 frames for a random start in a 300-frame Kinetics video). Shards written
once by `python -m vgmae_jax.tools.encode_clip_shards` hold each video's
frames as JPEGs at the training short side, so a clip costs its own
`num_frames` JPEG decodes plus a crop (docs/input_pipeline.md).

Directory layout: `clips-00000-of-00004.array_record`, ... (`shard_name`)
and `index.json` (the converter's record of shards, videos and failures).
Each ArrayRecord record is one video, format version 1 (little-endian):

  offset  size        field
  0       4           magic b'VGCS'
  4       2           version (uint16) = 1
  6       2           reserved (uint16) = 0
  8       4           n, number of frames (uint32)
  12      4           height of the stored frames (uint32)
  16      4           width (uint32)
  20      4           L, length of the source path in bytes (uint32)
  24      L           source path, UTF-8
  24 + L  8 (n + 1)   frame offsets (uint64) into the JPEG data, o_0 = 0
  ...     o_n         JPEG data: frame i is bytes [o_i, o_{i+1})

Entry points:
  encode_record(jpegs, ...) / parse_record(record)  the record format
  list_shards(directory)       the shard paths (all of them, or ValueError)
  ClipShards(directory)        random access to the records of every shard
  load_clip(shards, index,...) one uint8 clip [k, S, S, 3] or None
Clip starts follow `video_files.clip_start`, the rule of `video_files`.
"""
from __future__ import annotations

import dataclasses
import glob
import io
import logging
import os
import re
import struct
import threading
from typing import Sequence

import numpy as np
from PIL import Image

from vgmae_jax.data import positions
from vgmae_jax.data import transforms
from vgmae_jax.data import video_files

MAGIC, VERSION = b'VGCS', 1
_HEADER = struct.Struct('<4sHHIIII')
SHARD_GLOB = 'clips-*-of-*.array_record'
_SHARD_RE = re.compile(r'clips-(\d{5})-of-(\d{5})\.array_record$')
INDEX_FILE = 'index.json'
# Random access: no readahead, no background reader threads.
READER_OPTIONS = 'readahead_buffer_size:0,max_parallelism:0'
# One record per chunk (random access reads one video), no compression
# (JPEG data does not compress; zstd would cost CPU on every read).
WRITER_OPTIONS = 'group_size:1,uncompressed'
logger = logging.getLogger(__name__)


def shard_name(index: int, count: int) -> str:
  """'clips-00000-of-00004.array_record' for index 0 of 4."""
  return f'clips-{index:05d}-of-{count:05d}.array_record'


@dataclasses.dataclass(frozen=True)
class Record:
  """A parsed record: the header and the JPEG bytes of each frame."""
  num_frames: int
  height: int
  width: int
  source: str
  offsets: np.ndarray      # uint64 [n + 1]
  data: memoryview         # the JPEG data

  def jpeg(self, i: int) -> memoryview:
    """The JPEG bytes of frame i."""
    return self.data[int(self.offsets[i]):int(self.offsets[i + 1])]


def encode_record(jpegs: Sequence[bytes], *, height: int, width: int,
                  source: str) -> bytes:
  """One video as a version-1 record (layout in the module docstring).

  Args:
    jpegs: the JPEG bytes of each frame, in order (at least one).
    height, width: the stored frame size.
    source: the source video's path (kept for reference).
  """
  if not jpegs:
    raise ValueError(f'a record needs at least one frame, got 0 ({source})')
  path = source.encode('utf-8')
  offsets = np.zeros(len(jpegs) + 1, '<u8')
  offsets[1:] = np.cumsum([len(j) for j in jpegs])
  header = _HEADER.pack(MAGIC, VERSION, 0, len(jpegs), height, width,
                        len(path))
  return b''.join([header, path, offsets.tobytes(), *jpegs])


def parse_record(record: bytes) -> Record:
  """Parses a version-1 record (no JPEG is decoded).

  Raises:
    ValueError: not a clip-shard record, another version, or truncated.
  """
  if len(record) < _HEADER.size:
    raise ValueError(f'record of {len(record)} bytes is shorter than the '
                     f'{_HEADER.size}-byte header')
  magic, version, _, n, height, width, path_len = _HEADER.unpack_from(record)
  if magic != MAGIC:
    raise ValueError(f'record magic {magic!r} is not {MAGIC!r} (not a clip '
                     'shard record)')
  if version != VERSION:
    raise ValueError(f'record format version {version}, this reader reads '
                     f'version {VERSION}')
  view = memoryview(record)
  start = _HEADER.size + path_len
  data_start = start + 8 * (n + 1)
  if data_start > len(record):
    raise ValueError(f'record of {len(record)} bytes is truncated (header '
                     f'of {n} frames needs {data_start})')
  source = bytes(view[_HEADER.size:start]).decode('utf-8')
  offsets = np.frombuffer(record, '<u8', n + 1, start)
  if int(offsets[-1]) != len(record) - data_start:
    raise ValueError(f'record data is {len(record) - data_start} bytes, its '
                     f'offsets say {int(offsets[-1])}')
  return Record(n, height, width, source, offsets, view[data_start:])


def list_shards(directory: str, name: str = 'directory') -> list[str]:
  """Sorted shard paths of `directory`, checked complete.

  Args:
    directory: a converter output directory.
    name: what `directory` is called in error messages (e.g. the config
      field).

  Raises:
    ValueError: no such directory, no shards, or shards missing from the
      set their names announce ('-of-N').
  """
  expected = (f'a directory of {SHARD_GLOB} shards written by python -m '
              'vgmae_jax.tools.encode_clip_shards')
  if not directory:
    raise ValueError(f'{name} is empty (expected {expected})')
  if not os.path.isdir(directory):
    raise ValueError(f'{name}={directory!r}: no such directory (expected '
                     f'{expected})')
  paths = sorted(glob.glob(os.path.join(directory, SHARD_GLOB)))
  if not paths:
    raise ValueError(f'{name}={directory!r} holds no {SHARD_GLOB} files '
                     f'(expected {expected})')
  names = [os.path.basename(p) for p in paths]
  counts = sorted({int(m.group(2)) for m in map(_SHARD_RE.match, names) if m})
  wanted = [shard_name(i, counts[-1]) for i in range(counts[-1])] if (
      counts) else []
  if len(counts) != 1 or names != wanted:
    missing = sorted(set(wanted) - set(names))[:3]
    raise ValueError(f'{name}={directory!r}: {len(names)} shard files do not '
                     'make one complete set clips-XXXXX-of-N (missing '
                     f'{missing or "-"}, shard counts {counts}; expected '
                     f'{expected})')
  return paths


class ClipShards:
  """Random access to the records (videos) of every shard of a directory.

  Record i of the whole set is record i - first[k] of shard k (shards in
  name order). Thread-safe: each shard's reader is used under its own lock
  (reading a record is a copy; the JPEG decodes run unlocked).
  """

  def __init__(self, directory: str, name: str = 'directory'):
    # pylint: disable-next=g-import-not-at-top
    from array_record.python import array_record_module
    self.directory = directory
    self.paths = list_shards(directory, name)
    self._readers = [array_record_module.ArrayRecordReader(p, READER_OPTIONS)
                     for p in self.paths]
    self._locks = [threading.Lock() for _ in self.paths]
    counts = [r.num_records() for r in self._readers]
    self._first = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    if not self._first[-1]:
      raise ValueError(f'{name}={directory!r}: its {len(self.paths)} shards '
                       'hold no records (expected at least one video)')

  def __len__(self) -> int:
    return int(self._first[-1])

  def read(self, index: int) -> bytes:
    """The raw bytes of record `index` (0 <= index < len(self))."""
    if not 0 <= index < len(self):
      raise IndexError(f'record index {index} not in [0, {len(self)})')
    shard = int(np.searchsorted(self._first, index, side='right')) - 1
    with self._locks[shard]:
      return self._readers[shard].read([index - int(self._first[shard])])[0]

  def record(self, index: int) -> Record:
    """Record `index`, parsed."""
    return parse_record(self.read(index))

  def close(self):
    for reader in self._readers:
      reader.close()


def decode_frames(record: Record, frames: Sequence[int],
                  image_size: int | None = None) -> np.ndarray:
  """Decodes the given frames of a record, uint8 [len(frames), h, w, 3].

  With `image_size`, a record stored at a short side of at least
  2 * image_size is decoded at a reduced JPEG scale (1/2, 1/4 or 1/8, PIL's
  `draft`: the IDCT outputs fewer pixels, several times cheaper) whose short
  side is still >= image_size; otherwise at the stored size.
  """
  short = min(record.height, record.width)
  size = None
  if image_size and short >= 2 * image_size:
    # The request's short side is image_size, so PIL's power-of-two scale
    # keeps the decoded short side >= image_size (the long side is the
    # rounded-up ceil(W / scale): within a pixel of the exact geometry).
    size = (max(1, record.width * image_size // short),
            max(1, record.height * image_size // short))
  out = []
  for i in frames:
    with Image.open(io.BytesIO(record.jpeg(i))) as img:
      if size is not None:
        img.draft('RGB', size)
      out.append(np.asarray(img.convert('RGB')))
  return np.stack(out)


def read_frames(record: Record, num_frames: int, *, stride: int = 1,
                start_fraction: float | None = None,
                image_size: int | None = None) -> np.ndarray:
  """The clip's frames at the stored size, uint8 [k, h, w, 3].

  Frames start, start + stride, ... with start = `video_files.clip_start`
  (floor(u * (n - span + 1)), None = central), the rule of
  `video_files.read_frames`. Only these k JPEGs are decoded. `image_size`:
  see `decode_frames` (reduced-scale decode of large frames).

  Raises:
    ValueError: the record has fewer frames than the clip span.
  """
  span = positions.clip_span(num_frames, stride)
  start = video_files.clip_start(record.num_frames, span, start_fraction)
  return decode_frames(record, range(start, start + span, stride),
                       image_size)


def load_clip(shards: ClipShards, index: int, *, num_frames: int,
              image_size: int, frame_stride: int = 1,
              start_fraction: float | None = None) -> np.ndarray | None:
  """One clip of record `index`, resized and centre-cropped; None on failure.

  Args:
    shards: a `ClipShards`.
    index: record (video) index in [0, len(shards)).
    num_frames: k.
    image_size: S, output side.
    frame_stride: frame step.
    start_fraction: u in [0, 1) or None (central clip); see `read_frames`.

  Returns:
    uint8 [k, S, S, 3]: the short side resized to S (antialiased bilinear,
    skipped when the stored short side is S) and the central S x S square;
    or None (with a logged warning) when the record is unreadable or
    shorter than the clip.
  """
  try:
    record = shards.record(index)
    clip = read_frames(record, num_frames, stride=frame_stride,
                       start_fraction=start_fraction, image_size=image_size)
  except Exception as e:  # pylint: disable=broad-except
    message = (str(e).strip().splitlines() or [''])[-1]
    logger.warning('Skipping record %d of %s: %s: %s', index,
                   shards.directory, type(e).__name__, message)
    return None
  return transforms.resize_short_side_center_crop(clip, image_size)
