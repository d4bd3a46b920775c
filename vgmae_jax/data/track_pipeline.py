"""Track-supervised batches for the readout (numpy, deterministic, resumable).

Batches (B = config.batch_size // process_count, Q = config.data.num_tracks,
T = config.model.num_frames, S = config.model.image_size):
  'video':           float32 [B, T, S, S, 3] in [0, 1]
  'queries':         float32 [B, Q, 3] (t, y, x) normalised as the readout
                     expects: t / (T - 1), y / S, x / S with (x, y) raster
                     pixels of the S x S frames (`readout.normalize_queries`)
  'target_tracks':   float32 [B, Q, T, 2] (x, y) normalised (x_px / S)
  'target_occluded': bool [B, Q, T]
Every query is visible at its query frame (frame 0, the paper's setting, or a
random visible frame with `config.data.query_frame='random'`).

Per video (`make_track_example`): the first T frames (or, with
`config.data.window_start='random'`, a random T-frame window), the
distorted-box crop (`sample_crop_box`: a random box of area fraction in
[crop_area_min, crop_area_max] of the frame and aspect ratio w / h in
[crop_aspect_min, crop_aspect_max], log-uniform, integer pixel bounds)
resized to S x S with the antialiased bilinear resize of
`transforms.resize` (half-pixel centres), so a point at source raster position u maps to (u - left) * S / w exactly;
points outside the crop become occluded. Then Q tracks visible at the query
frame are drawn without replacement (with replacement if fewer exist; a
video with none is replaced by a deterministic fallback draw).

Determinism (as `input_pipeline`): step s takes stream positions
[s * B_global, (s + 1) * B_global), host p its slice; position g uses video
perm_e[g mod N] (perm_e = default_rng([seed, 11, e]).permutation(N)) and the
generator default_rng([seed, 12, g, attempt]) for the crop and the tracks.
So a batch is a pure function of (seed, step, process index, count), and
`start_step=k` resumes exactly. Kubric streams tfds MOVi-E (tracks computed
by `kubric_tracks.compute_tracks`, visible at frame 0); it resumes by skipping
`start_step * B_local` videos of the seeded stream (re-reading them).
"""
from __future__ import annotations

import functools
from typing import Any, Iterator, Mapping

import numpy as np

from vgmae_jax.data import input_pipeline
from vgmae_jax.data import photo_sets
from vgmae_jax.data import synthetic_builder
from vgmae_jax.data import transforms

_MAX_ATTEMPTS = 32


def sample_crop_box(rng: np.random.Generator, height: int, width: int, *,
                    area_range: tuple[float, float] = (0.3, 1.0),
                    aspect_range: tuple[float, float] = (0.5, 2.0)
                    ) -> tuple[int, int, int, int]:
  """A random crop box (top, left, h, w) in integer raster pixels.

  Area fraction ~ U(area_range), aspect w / h log-uniform in aspect_range;
  the box is clipped to the frame (so extreme aspects lose some area) and
  placed uniformly.

  Args:
    rng: numpy generator.
    height, width: source frame size.
    area_range: (min, max) fraction of the frame area, in (0, 1].
    aspect_range: (min, max) of w / h, positive.

  Returns:
    (top, left, h, w) with 1 <= h <= height, 1 <= w <= width.
  """
  lo, hi = area_range
  if not 0 < lo <= hi <= 1:
    raise ValueError(f'area_range: expected 0 < min <= max <= 1, got '
                     f'{area_range}')
  if not 0 < aspect_range[0] <= aspect_range[1]:
    raise ValueError(f'aspect_range: expected 0 < min <= max, got '
                     f'{aspect_range}')
  area = rng.uniform(lo, hi) * height * width
  aspect = np.exp(rng.uniform(*np.log(aspect_range)))
  h = int(np.clip(np.round(np.sqrt(area / aspect)), 1, height))
  w = int(np.clip(np.round(np.sqrt(area * aspect)), 1, width))
  top = int(rng.integers(0, height - h + 1))
  left = int(rng.integers(0, width - w + 1))
  return top, left, h, w


def crop_and_resize(video: np.ndarray, points: np.ndarray,
                    occluded: np.ndarray, box: tuple[int, int, int, int],
                    size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Crops `box` out of every frame, resizes to size x size, moves tracks.

  Args:
    video: [T, H, W, 3] uint8 or float.
    points: float [N, T, 2] (x, y) normalised by the source (W, H).
    occluded: bool [N, T].
    box: (top, left, h, w) integer pixels of the source.
    size: S, output side.

  Returns:
    (video [T, S, S, 3] same dtype kind, points [N, T, 2] (x, y) normalised
    by S: x' = (x * W - left) / w, y' = (y * H - top) / h; occluded [N, T]
    with every point outside [0, 1) of the crop set occluded).
  """
  t, height, width = video.shape[:3]
  top, left, h, w = (int(v) for v in box)
  if not (0 <= top and top + h <= height and 0 <= left
          and left + w <= width and h >= 1 and w >= 1):
    raise ValueError(f'box: expected (top, left, h, w) inside the {height}x'
                     f'{width} frame, got {box}')
  del t
  out = transforms.resize(video[:, top:top + h, left:left + w], size)
  px = np.asarray(points, np.float64) * np.asarray([width, height])
  new = (px - np.asarray([left, top])) / np.asarray([w, h])
  outside = np.any((new < 0.0) | (new >= 1.0), axis=-1)
  return out, new.astype(np.float32), np.asarray(occluded, bool) | outside


def make_track_example(video: np.ndarray, points: np.ndarray,
                       occluded: np.ndarray, rng: np.random.Generator, *,
                       num_frames: int, image_size: int, num_tracks: int,
                       query_frame: str = 'first', crop: bool = True,
                       window_start: str = 'first',
                       area_range: tuple[float, float] = (0.3, 1.0),
                       aspect_range: tuple[float, float] = (0.5, 2.0)
                       ) -> dict[str, np.ndarray] | None:
  """One training example from a TAP-Vid-layout video (module docstring).

  Args:
    video: uint8 [T_src, H, W, 3].
    points: float [N, T_src, 2] (x, y) in [0, 1]; occluded: bool [N, T_src].
    rng: generator for the crop and the track choice.
    num_frames: T (a T-frame window of the video, see `window_start`).
    image_size: S.
    num_tracks: Q.
    query_frame: 'first' (frame 0) or 'random' (a random visible frame).
    crop: apply the distorted-box crop (else resize the whole frame).
    window_start: 'first' (frames 0..T-1, the paper's setting) or 'random'
      (frames s..s+T-1, s uniform in [0, T_src - T], drawn from `rng` before
      the crop; short windows then see every part of the source video, as
      the chained evaluator queries them).
    area_range, aspect_range: see `sample_crop_box`.

  Returns:
    {'video' float32 [T, S, S, 3] in [0, 1], 'queries' [Q, 3],
     'target_tracks' [Q, T, 2], 'target_occluded' bool [Q, T]}, or None when
    no track is visible at a usable query frame.
  """
  if video.shape[0] < num_frames:
    raise ValueError(f'video: needs >= {num_frames} frames, got '
                     f'{video.shape[0]}')
  if query_frame not in ('first', 'random'):
    raise ValueError(f"query_frame: expected 'first' or 'random', got "
                     f'{query_frame!r}')
  if window_start not in ('first', 'random'):
    raise ValueError(f"window_start: expected 'first' or 'random', got "
                     f'{window_start!r}')
  start = 0
  if window_start == 'random':
    start = int(rng.integers(video.shape[0] - num_frames + 1))
  window = slice(start, start + num_frames)
  video = video[window]
  points, occluded = points[:, window], occluded[:, window]
  height, width = video.shape[1:3]
  box = (0, 0, height, width)
  if crop:
    box = sample_crop_box(rng, height, width, area_range=area_range,
                          aspect_range=aspect_range)
  frames, tracks, occ = crop_and_resize(video, points, occluded, box,
                                        image_size)
  if query_frame == 'first':
    candidates = np.nonzero(~occ[:, 0])[0]
    if not len(candidates):
      return None
    pick = rng.choice(candidates, num_tracks,
                      replace=len(candidates) < num_tracks)
    qt = np.zeros(num_tracks, np.int64)
  else:
    candidates = np.nonzero(np.any(~occ, axis=1))[0]
    if not len(candidates):
      return None
    pick = rng.choice(candidates, num_tracks,
                      replace=len(candidates) < num_tracks)
    # A uniformly random visible frame of each chosen track.
    u = rng.random((num_tracks, num_frames)) * ~occ[pick]
    qt = np.argmax(u, axis=1)
  tracks, occ = tracks[pick], occ[pick]
  xy = tracks[np.arange(num_tracks), qt]
  t_scale = 1.0 / max(num_frames - 1, 1)
  queries = np.stack([qt * t_scale, xy[:, 1], xy[:, 0]], -1)
  return {'video': transforms.to_float(frames).astype(np.float32),
          'queries': queries.astype(np.float32),
          'target_tracks': tracks.astype(np.float32),
          'target_occluded': occ}


def _example_kwargs(config) -> dict[str, Any]:
  d = config.data
  return dict(num_frames=config.model.num_frames,
              image_size=config.model.image_size, num_tracks=d.num_tracks,
              query_frame=d.query_frame, crop=d.crop,
              window_start=d.window_start,
              area_range=(d.crop_area_min, d.crop_area_max),
              aspect_range=(d.crop_aspect_min, d.crop_aspect_max))


def _stack(examples):
  return {k: np.stack([ex[k] for ex in examples]) for k in examples[0]}


@functools.lru_cache(maxsize=8)
def _permutation(seed: int, epoch: int, num: int) -> np.ndarray:
  return np.random.default_rng([seed, 11, epoch]).permutation(num)


def synthetic_track_arrays(config) -> dict[str, np.ndarray]:
  """The synthetic (or 'photos') train split with tracks, in memory (cached).

  Returns:
    {'video': uint8 [V, T_src, R, R, 3], 'points': float32 [V, N, T_src, 2],
     'occluded': bool [V, N, T_src]} with R = data.synthetic_resolution.
  """
  d = config.data
  if d.dataset == 'photos':  # the real-photo train split (photo_sets)
    return photo_sets.load_config_arrays(d, 'train', with_tracks=True)
  return synthetic_builder.load_synthetic_arrays(
      'train', data_dir=None, resolution=d.synthetic_resolution,
      num_frames=d.synthetic_num_frames, num_train=d.synthetic_num_train,
      camera_pan=d.synthetic_camera_pan, num_points=d.synthetic_num_points,
      texture_scale=d.synthetic_texture_scale, with_tracks=True)


def _synthetic_batch_fn(config, *, seed, process_index, process_count):
  arrays = synthetic_track_arrays(config)
  num = arrays['video'].shape[0]
  b_global = config.batch_size
  b_local = b_global // process_count
  kwargs = _example_kwargs(config)

  def example(position):
    epoch, offset = divmod(position, num)
    index = int(_permutation(seed, epoch, num)[offset])
    for attempt in range(_MAX_ATTEMPTS):
      rng = np.random.default_rng([seed, 12, position, attempt])
      i = index if attempt == 0 else int(rng.integers(num))
      ex = make_track_example(arrays['video'][i], arrays['points'][i],
                              arrays['occluded'][i], rng, **kwargs)
      if ex is not None:
        return ex
    raise ValueError(f'no trackable synthetic video after {_MAX_ATTEMPTS} '
                     f'draws at stream position {position}')

  def batch_fn(step):
    first = step * b_global + process_index * b_local
    return _stack([example(g) for g in range(first, first + b_local)])

  return batch_fn


class _KubricIterator:
  """Seeded, repeated MOVi-E stream of track batches (see module doc)."""

  def __init__(self, config, *, seed, process_index, process_count,
               start_step):
    self._config = config
    self._seed = seed
    self._b_local = config.batch_size // process_count
    self._split = (process_index, process_count)
    self.step = int(start_step)
    self._videos = self._stream(skip=self.step * self._b_local)

  def _stream(self, skip: int) -> Iterator[tuple[int, dict[str, Any]]]:
    import tensorflow_datasets as tfds  # pylint: disable=g-import-not-at-top
    from vgmae_jax.data import kubric  # pylint: disable=g-import-not-at-top
    from vgmae_jax.data import kubric_tracks  # pylint: disable=g-import-not-at-top
    import tensorflow as tf  # pylint: disable=g-import-not-at-top
    try:  # TF is only an input library here: keep it off the accelerators.
      tf.config.set_visible_devices([], 'GPU')
    except RuntimeError:  # already initialised
      pass
    d = self._config.data
    builder = kubric.load_builder(d.kubric_data_dir)
    split = tfds.split_for_jax_process(d.kubric_split,
                                       process_index=self._split[0],
                                       process_count=self._split[1])
    ds = builder.as_dataset(
        split=split, shuffle_files=True,
        read_config=tfds.ReadConfig(shuffle_seed=self._seed),
        decoders=tfds.decode.PartialDecoding(
            dict(kubric_tracks.TRACK_FEATURES)))
    # Decoded MOVi-E examples are ~30 MB each: a small buffer on top of the
    # seeded file shuffle.
    ds = ds.shuffle(16, seed=self._seed).repeat().skip(skip)
    for index, ex in enumerate(tfds.as_numpy(ds), start=skip):
      tracks = kubric_tracks.compute_tracks(
          ex, d.kubric_candidate_tracks,
          np.random.default_rng([self._seed, 13, index]),
          num_frames=self._config.model.num_frames, query_frame0=True)
      yield index, tracks

  def __iter__(self):
    return self

  def __next__(self) -> dict[str, np.ndarray]:
    kwargs = _example_kwargs(self._config)
    examples = []
    while len(examples) < self._b_local:
      index, tracks = next(self._videos)
      ex = make_track_example(
          tracks['video'], tracks['points'], tracks['occluded'],
          np.random.default_rng([self._seed, 12, index]), **kwargs)
      if ex is not None:
        examples.append(ex)
    self.step += 1
    return _stack(examples)

  def close(self):
    pass


def create_track_iterator(config, *, seed: int, start_step: int = 0,
                          process_index: int | None = None,
                          process_count: int | None = None
                          ) -> Iterator[dict[str, np.ndarray]]:
  """Iterator of track batches from step `start_step` on (module docstring).

  Args:
    config: the readout config (configs/readout.py).
    seed: data seed.
    start_step: index of the first batch (resume).
    process_index, process_count: this host's slot (default: from JAX).

  Returns:
    An iterator of numpy batch dicts with `.step` (next batch index) and
    `.close()`.
  """
  if process_index is None or process_count is None:
    import jax  # pylint: disable=g-import-not-at-top
    process_index, process_count = jax.process_index(), jax.process_count()
  if not 0 <= process_index < process_count:
    raise ValueError(f'process_index must be in [0, {process_count}), got '
                     f'{process_index}')
  if config.batch_size % process_count:
    raise ValueError(f'config.batch_size={config.batch_size} must be '
                     f'divisible by the process count {process_count}')
  if config.data.dataset in ('synthetic', 'photos'):
    batch_fn = _synthetic_batch_fn(config, seed=seed,
                                   process_index=process_index,
                                   process_count=process_count)
    return input_pipeline.PretrainIterator(batch_fn, start_step,
                                           prefetch=config.data.prefetch)
  if config.data.dataset == 'kubric':
    if not config.data.kubric_data_dir:
      raise ValueError("config.data.kubric_data_dir must name a tfds "
                       "data_dir holding movi_e/256x256 for dataset 'kubric'")
    return _KubricIterator(config, seed=seed, process_index=process_index,
                           process_count=process_count, start_step=start_step)
  raise ValueError(f"config.data.dataset must be 'synthetic', 'photos' or "
                   f"'kubric', got {config.data.dataset!r}")


def batch_at(config, step: int, *, seed: int = 0) -> dict[str, np.ndarray]:
  """The synthetic batch of `step` for one process (tests, notebooks)."""
  return _synthetic_batch_fn(config, seed=seed, process_index=0,
                             process_count=1)(step)


def describe_batch(batch: Mapping[str, np.ndarray]) -> str:
  """'video (8, 8, 64, 64, 3) float32, queries (8, 16, 3) float32, ...'."""
  return ', '.join(f'{k} {tuple(v.shape)} {v.dtype}' for k, v in batch.items())
