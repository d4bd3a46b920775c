"""Explicit video ops for numpy arrays and TensorFlow tensors.

Every op takes a video [T, H, W, C] (uint8 or float) and returns one; numpy
input gives numpy output, `tf.Tensor` input (eager or inside `tf.data.map`)
gives a tensor. The deterministic ops agree across the two backends (resize to
float tolerance); the random ops take an explicit seed (a pair of ints): in TF
they use stateless random ops, in numpy `np.random.default_rng(seed)`, so each
backend is deterministic but the two draw different values.

Ops compose explicitly, e.g. (big_vision's decode|crop|value_range,
without a string language):

  clip = temporal_sample(video, num_frames=16, start=s, stride=2)
  clip = to_float(center_crop(resize_short_side(clip, 224), 224))

TensorFlow is imported lazily, only when a tensor is passed.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

Video = Any  # np.ndarray or tf.Tensor [T, H, W, C]


def _is_numpy(video: Video) -> bool:
  return isinstance(video, np.ndarray)


def _tf():
  import tensorflow as tf  # pylint: disable=g-import-not-at-top
  return tf


def _pair(size: int | Sequence[int], name: str = 'size') -> tuple[int, int]:
  if isinstance(size, (int, np.integer)):
    size = (int(size), int(size))
  if len(size) != 2 or min(size) < 1:
    raise ValueError(f'{name} must be a positive int or (height, width), got '
                     f'{size!r}')
  return int(size[0]), int(size[1])


def _check_video(video: Video):
  if len(video.shape) != 4:
    raise ValueError(f'video must be [T, H, W, C], got shape {video.shape}')


# -------------------------------------------------------------- temporal ops
def temporal_sample(video: Video, num_frames: int, start: Any = 0,
                    stride: int = 1) -> Video:
  """Returns frames start, start + stride, ..., [num_frames, H, W, C].

  Args:
    video: [T, H, W, C].
    num_frames: k >= 1.
    start: first frame (int or scalar tensor); start + (k - 1) * stride < T.
    stride: frame step >= 1.

  Raises:
    ValueError: (numpy) when the clip does not fit in the video.
  """
  _check_video(video)
  if num_frames < 1 or stride < 1:
    raise ValueError(f'num_frames and stride must be >= 1, got {num_frames} '
                     f'and {stride}')
  span = (num_frames - 1) * stride + 1
  if _is_numpy(video):
    start = int(start)
    if start < 0 or start + span > video.shape[0]:
      raise ValueError(f'clip of {num_frames} frames with stride {stride} from '
                       f'start {start} does not fit in {video.shape[0]} frames')
    return video[start:start + span:stride]
  tf = _tf()
  start = tf.cast(start, tf.int32)
  clip = video[start:start + span:stride]
  return tf.ensure_shape(clip, [num_frames] + list(video.shape[1:]))


def random_temporal_start(num_available: Any, num_frames: int, stride: int,
                          seed: Sequence[int]) -> Any:
  """Uniform random start in [0, T - span] (int, or int32 tensor in TF mode).

  TF mode is used when `num_available` or `seed` is a tensor.
  """
  span = (num_frames - 1) * stride + 1
  if isinstance(num_available, (int, np.integer)) and not _is_tensor(seed):
    if num_available < span:
      raise ValueError(f'video of {num_available} frames is shorter than the '
                       f'clip span {span}')
    return int(np.random.default_rng(list(seed)).integers(
        num_available - span + 1))
  tf = _tf()
  high = tf.cast(num_available, tf.int32) - span + 1
  return tf.random.stateless_uniform(
      [], seed=tf.cast(seed, tf.int32), minval=0, maxval=tf.maximum(high, 1),
      dtype=tf.int32)


def random_temporal_sample(video: Video, num_frames: int, stride: int,
                           seed: Sequence[int]) -> Video:
  """`temporal_sample` from a uniformly random valid start."""
  n = video.shape[0] if _is_numpy(video) else _tf().shape(video)[0]
  if not _is_numpy(video):
    seed = _tf().convert_to_tensor(seed)
  start = random_temporal_start(n, num_frames, stride, seed)
  return temporal_sample(video, num_frames, start, stride)


def _is_tensor(x: Any) -> bool:
  return not isinstance(x, (int, np.integer, list, tuple, np.ndarray))


# ---------------------------------------------------------------- resizing
def _resize_weights(in_size: int, out_size: int) -> np.ndarray:
  """[out, in] weights of TF's antialiased bilinear (triangle) resize.

  The same weights as `jax.image.resize(..., 'linear', antialias=True)`;
  kept in numpy for the host input pipeline (see `resize`).
  """
  inv_scale = in_size / out_size
  kernel_scale = max(inv_scale, 1.0)  # widen the kernel when downsampling
  sample = (np.arange(out_size) + 0.5) * inv_scale
  pos = (np.arange(in_size)[None, :] + 0.5 - sample[:, None]) / kernel_scale
  weights = np.maximum(0.0, 1.0 - np.abs(pos))
  return weights / weights.sum(axis=1, keepdims=True)


def _taps(weights: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
  """The banded [out, in] `weights` as (input index, float32 weight) per tap."""
  out_size, in_size = weights.shape
  taps = int((weights > 0).sum(axis=1).max())
  first = np.argmax(weights > 0, axis=1)  # first nonzero input per output
  result = []
  for k in range(taps):
    index = np.minimum(first + k, in_size - 1)
    w = np.where(first + k < in_size, weights[np.arange(out_size), index],
                 0.0).astype(np.float32)
    result.append((index, w))
  return result


def _resize_axis(x: np.ndarray, axis: int, out_size: int,
                 weights: np.ndarray | None = None) -> np.ndarray:
  """Resizes float32 `x` along `axis` with the sparse form of the weights.

  `weights` ([out, x.shape[axis]]) defaults to `_resize_weights`; a row
  subset of them gives the matching window of the full resize, bit for bit
  (the same float32 products summed in the same order).
  """
  if weights is None:
    if x.shape[axis] == out_size:
      return x
    weights = _resize_weights(x.shape[axis], out_size)
  pre = int(np.prod(x.shape[:axis]))
  post = int(np.prod(x.shape[axis + 1:]))
  flat = post <= 8  # a narrow inner axis (channels): gather whole rows
  x3 = x.reshape(pre, x.shape[axis] * post) if flat else x
  out = buf = None
  for index, w in _taps(weights):
    if flat:
      index = (index[:, None] * post + np.arange(post)).ravel()
      w = np.repeat(w, post)
      term = np.take(x3, index, axis=1, out=buf)
    else:
      shape = [1] * x.ndim
      shape[axis] = weights.shape[0]
      w = w.reshape(shape)
      term = np.take(x3, index, axis=axis, out=buf)
    term *= w
    if out is None:
      out = term
    else:
      out += term
      buf = term
  shape = list(x.shape)
  shape[axis] = weights.shape[0]
  return out.reshape(shape)


def _restore_dtype(resized: Video, like: Video) -> Video:
  if _is_numpy(resized):
    if like.dtype == np.uint8:
      return np.clip(np.round(resized), 0, 255).astype(np.uint8)
    return resized.astype(np.float32)
  tf = _tf()
  if like.dtype == tf.uint8:
    return tf.cast(tf.clip_by_value(tf.round(resized), 0, 255), tf.uint8)
  return resized


def resize(video: Video, size: int | Sequence[int]) -> Video:
  """Antialiased bilinear resize of every frame to `size` = (h, w).

  Matches `tf.image.resize(..., 'bilinear', antialias=True)` and
  `jax.image.resize(..., 'linear', antialias=True)` (half-pixel centres,
  triangle kernel widened by the scale when downsampling). uint8 in gives
  uint8 out (rounded), anything else float32.

  Numpy input is resized in numpy (`_resize_axis`), not by `jax.image.resize`:
  this runs in the input pipeline's host threads (`video_files.load_clip`,
  `input_pipeline`, `track_pipeline`, `photo_sets`), where a JAX call would
  put work on the accelerator and synchronise with the training step, and it
  mirrors the TF path used inside tf.data. tests/test_data_transforms.py
  checks it against `jax.image.resize(antialias=True)` to 1e-5 (float
  [0, 1] frames, downscales and upscales).
  """
  _check_video(video)
  h, w = _pair(size)
  if _is_numpy(video):
    if video.shape[1:3] == (h, w):
      return video
    x = _resize_axis(video.astype(np.float32), 1, h)
    x = _resize_axis(x, 2, w)
    return _restore_dtype(x, video)
  tf = _tf()
  x = tf.image.resize(tf.cast(video, tf.float32), (h, w), method='bilinear',
                      antialias=True)
  return _restore_dtype(x, video)


def _short_side_shape(height, width, size: int):
  """(new_h, new_w) with the short side = size; the long side is rounded."""
  if isinstance(height, (int, np.integer)):
    if height <= width:
      return size, int(np.floor(width * size / height + 0.5))
    return int(np.floor(height * size / width + 0.5)), size
  tf = _tf()
  h, w = tf.cast(height, tf.float64), tf.cast(width, tf.float64)
  long_h = tf.cast(tf.floor(h * size / w + 0.5), tf.int32)
  long_w = tf.cast(tf.floor(w * size / h + 0.5), tf.int32)
  return (tf.where(h <= w, size, long_h), tf.where(h <= w, long_w, size))


def resize_short_side(video: Video, size: int) -> Video:
  """Resizes so that min(H, W) == size, keeping the aspect ratio."""
  _check_video(video)
  if size < 1:
    raise ValueError(f'size must be >= 1, got {size}')
  if _is_numpy(video):
    return resize(video, _short_side_shape(video.shape[1], video.shape[2],
                                           size))
  tf = _tf()
  shape = tf.shape(video)
  new_h, new_w = _short_side_shape(shape[1], shape[2], size)
  x = tf.image.resize(tf.cast(video, tf.float32), tf.stack([new_h, new_w]),
                      method='bilinear', antialias=True)
  return _restore_dtype(x, video)


def _crop_window(in_size: int, resized: int, size: int):
  """(input slice, weights or None) of the central `size` of a resize."""
  offset = (resized - size) // 2
  if in_size == resized:  # no resize on this axis: a plain crop
    return slice(offset, offset + size), None
  weights = _resize_weights(in_size, resized)[offset:offset + size]
  used = np.flatnonzero(weights.max(axis=0) > 0)
  lo, hi = int(used[0]), int(used[-1]) + 1
  return slice(lo, hi), weights[:, lo:hi]


def resize_short_side_center_crop(video: np.ndarray, size: int) -> np.ndarray:
  """`center_crop(resize_short_side(video, size), size)`, bit for bit, numpy.

  Resizes only the central size x size square that the crop keeps (and
  reads only the input pixels it needs): the same weights as the full
  resize, summed in the same order (tests/test_data_transforms.py).
  """
  _check_video(video)
  if size < 1:
    raise ValueError(f'size must be >= 1, got {size}')
  new_h, new_w = _short_side_shape(video.shape[1], video.shape[2], size)
  rows, weights_h = _crop_window(video.shape[1], new_h, size)
  cols, weights_w = _crop_window(video.shape[2], new_w, size)
  x = video[:, rows, cols]
  if weights_h is None and weights_w is None:
    return np.ascontiguousarray(x)
  x = x.astype(np.float32)
  if weights_h is not None:
    x = _resize_axis(x, 1, size, weights_h)
  if weights_w is not None:
    x = _resize_axis(x, 2, size, weights_w)
  return _restore_dtype(x, video)


# -------------------------------------------------------------- spatial ops
def crop(video: Video, top: Any, left: Any, height: int, width: int) -> Video:
  """Returns video[:, top:top + height, left:left + width]."""
  _check_video(video)
  if _is_numpy(video):
    top, left = int(top), int(left)
    if (top < 0 or left < 0 or top + height > video.shape[1] or
        left + width > video.shape[2]):
      raise ValueError(f'crop {height}x{width} at ({top}, {left}) does not fit'
                       f' in frames of {video.shape[1]}x{video.shape[2]}')
    return video[:, top:top + height, left:left + width]
  tf = _tf()
  top, left = tf.cast(top, tf.int32), tf.cast(left, tf.int32)
  out = video[:, top:top + height, left:left + width]
  return tf.ensure_shape(out, [video.shape[0], height, width, video.shape[3]])


def center_crop(video: Video, size: int | Sequence[int]) -> Video:
  """Central (h, w) crop; offsets are floor((H - h) / 2), floor((W - w) / 2)."""
  h, w = _pair(size)
  if _is_numpy(video):
    return crop(video, (video.shape[1] - h) // 2, (video.shape[2] - w) // 2,
                h, w)
  shape = _tf().shape(video)
  return crop(video, (shape[1] - h) // 2, (shape[2] - w) // 2, h, w)


def random_crop(video: Video, size: int | Sequence[int],
                seed: Sequence[int]) -> Video:
  """Uniformly random (h, w) crop, the same for all frames."""
  h, w = _pair(size)
  if _is_numpy(video):
    rng = np.random.default_rng(list(seed))
    if video.shape[1] < h or video.shape[2] < w:
      raise ValueError(f'random_crop of {h}x{w} does not fit in frames of '
                       f'{video.shape[1]}x{video.shape[2]}')
    top = int(rng.integers(video.shape[1] - h + 1))
    left = int(rng.integers(video.shape[2] - w + 1))
    return crop(video, top, left, h, w)
  tf = _tf()
  shape = tf.shape(video)
  seeds = tf.random.experimental.stateless_split(tf.cast(seed, tf.int32), 2)
  top = tf.random.stateless_uniform([], seeds[0], 0, shape[1] - h + 1,
                                    dtype=tf.int32)
  left = tf.random.stateless_uniform([], seeds[1], 0, shape[2] - w + 1,
                                     dtype=tf.int32)
  return crop(video, top, left, h, w)


def to_float(video: Video) -> Video:
  """uint8 [0, 255] -> float32 [0, 1]; float input is cast to float32."""
  if _is_numpy(video):
    if video.dtype == np.uint8:
      return video.astype(np.float32) * np.float32(1 / 255)
    return video.astype(np.float32)
  tf = _tf()
  if video.dtype == tf.uint8:
    return tf.cast(video, tf.float32) * (1 / 255)
  return tf.cast(video, tf.float32)


def gaussian_taps(sigma: float) -> np.ndarray:
  """Normalised 1-D Gaussian taps of `gaussian_blur`: float32 [2 r + 1]
  with r = ceil(3 sigma), summing to 1.

  Raises:
    ValueError: unless sigma > 0.
  """
  sigma = float(sigma)
  if not sigma > 0:
    raise ValueError(f'sigma: expected > 0, got {sigma}')
  radius = math.ceil(3.0 * sigma)
  taps = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma)**2)
  return (taps / taps.sum()).astype(np.float32)


def gaussian_blur(frames: Any, sigma: float, *, xp: Any = np) -> Any:
  """[..., H, W, C] float frames blurred along H and W by a separable
  Gaussian of `sigma` pixels (`gaussian_taps`), edge pixels repeated
  beyond the border. `xp` is the array module (numpy, or jax.numpy inside
  a traced function); sigma is a Python number."""
  taps = gaussian_taps(sigma)
  radius = len(taps) // 2
  for axis in (frames.ndim - 3, frames.ndim - 2):
    size = frames.shape[axis]
    pad = [(0, 0)] * frames.ndim
    pad[axis] = (radius, radius)
    padded = xp.pad(frames, pad, mode='edge')
    window = lambda i: padded[(slice(None),) * axis + (slice(i, i + size),)]
    frames = sum(taps[i] * window(i) for i in range(len(taps)))
  return frames


def match_lighting(clips: Any, *, xp: Any = np, min_std: float = 1e-3) -> Any:
  """Each frame of a window mapped onto the lighting of the window's first.

  [..., k, H, W, C] float clips in [0, 1]: every channel of frame t is
  mapped affinely, x -> (x - m_t) * s_0 / max(s_t, min_std) + m_0, with m_t,
  s_t its mean and standard deviation over H x W, then clipped to [0, 1].
  A frame that differs from the first by a per-channel gain and offset
  (a global contrast, brightness or colour-balance change) becomes the
  first frame exactly; content that moves changes the statistics only
  slightly. `xp` is the array module (numpy or jax.numpy).
  """
  axes = (clips.ndim - 3, clips.ndim - 2)
  mean = clips.mean(axis=axes, keepdims=True)
  std = clips.std(axis=axes, keepdims=True)
  first = (slice(None),) * (clips.ndim - 4) + (slice(0, 1),)
  scale = std[first] / xp.maximum(std, min_std)
  return xp.clip((clips - mean) * scale + mean[first], 0.0, 1.0)
