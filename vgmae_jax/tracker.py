"""Point tracking from Python in one call: `load_tracker` and `Tracker`.

  tracker = vgmae_jax.load_tracker()              # the shipped checkpoint
  tracks, occluded = tracker(video, query_points)
  tracks, occluded = tracker(video, grid=10)      # 10 x 10 points, frame 0

`python -m vgmae_jax.tools.track_video` is this tracker on a video file, so the
two give the same tracks for the same frames and options.

Conventions (TAP-Vid raster, as `evals.tapvid_metrics`):
  video         [T, H, W, 3], uint8 in [0, 255] or float in [0, 1], any T, H,
                W: a numpy or JAX array, or any object with `.shape` and
                contiguous slicing `video[a:b]` (e.g. a lazy reader; only a
                window of frames is read at a time).
  query_points  [Q, 3] (t, y, x): t a frame index (rounded), (x, y) pixels
                of the given video; pixel (row i, column j) covers
                [j, j + 1) x [i, i + 1), its centre is (j + 0.5, i + 0.5),
                (0, 0) is the top-left image corner.
  tracks        float32 [Q, T, 2] (x, y) in the same pixels.
  occluded      bool [Q, T].

Mapping to the model: the model sees k-frame windows at its square S x S
input (`config.model.image_size`). Each window is resized to S x S
(bilinear, antialiased, `tracking.windows.resize_video`); a non-square frame
is squeezed (its aspect is not kept). Query (x, y) are scaled by
(S / W, S / H) and tracks mapped back by (W / S, H / S), exactly, with no
half-pixel shift (the image corner is (0, 0) at every size). Windows
overlap by one frame and are chained (`tracking.windows`).

Options are those of `evals.protocols.make_gaussian_predictor` (e.g.
fit_steps, fit_lr, mask_ratio) and of `evals.protocols.make_trackers`
(beta, top_k, tau_vis, flow_source), passed through by name; beta=None takes
the checkpoint's own blend (`checkpoint_info.default_beta`).
"""
from __future__ import annotations

import dataclasses
import inspect
from typing import Any

from absl import logging
import jax
import numpy as np

from vgmae_jax.evals import checkpoint_info
from vgmae_jax.evals import loading
from vgmae_jax.evals import protocols

# Arguments load_tracker fills itself, not options.
_OWN_ARGUMENTS = ('model', 'params', 'names', 'predictor', 'model_config',
                  'lk_settings')


def option_names() -> tuple[tuple[str, ...], tuple[str, ...]]:
  """(predictor options, tracker options): the keyword parameters of
  `protocols.make_gaussian_predictor` and `protocols.make_trackers`."""
  def keywords(fn):
    return tuple(name for name, p in inspect.signature(fn).parameters.items()
                 if name not in _OWN_ARGUMENTS and p.kind in (
                     p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD))
  return (keywords(protocols.make_gaussian_predictor),
          keywords(protocols.make_trackers))


def grid_queries(num: int, height: int, width: int,
                 frame: int = 0) -> np.ndarray:
  """num x num queries (t, y, x) on cell centres of an H x W frame.

  Returns:
    float32 [num * num, 3], row-major (y outer, x inner): x_j =
    (j + 0.5) W / num, y_i = (i + 0.5) H / num.
  """
  if num < 1:
    raise ValueError(f'grid must be >= 1, got {num}')
  xs = (np.arange(num) + 0.5) * width / num
  ys = (np.arange(num) + 0.5) * height / num
  yy, xx = np.meshgrid(ys, xs, indexing='ij')
  return np.stack([np.full(xx.size, frame), yy.ravel(), xx.ravel()],
                  -1).astype(np.float32)


def check_queries(query_points: np.ndarray, num_frames: int, height: int,
                  width: int, *, clip: bool = False,
                  name: str = 'query_points') -> np.ndarray:
  """Queries [Q, 3] (t, y, x) that lie in the video, or a ValueError.

  Inside means round(t) in [0, num_frames - 1], x in [0, width] and y in
  [0, height] (raster pixels of the input video, pixel edges included).

  Args:
    query_points: [Q, 3] (t, y, x); Q must be >= 1.
    num_frames, height, width: the video's size.
    clip: clip outside queries into the video (with a warning) instead.
    name: the argument (or flag) named in errors.

  Returns:
    float32 [Q, 3], clipped if `clip`.
  """
  query_points = np.asarray(query_points, np.float32)
  if query_points.shape == (3,):  # one query
    query_points = query_points[None]
  if not query_points.size:
    query_points = query_points.reshape(0, 3)
  if query_points.ndim != 2 or query_points.shape[1] != 3:
    raise ValueError(f'{name}: expected shape [Q, 3] (t, y, x), got '
                     f'{query_points.shape}')
  if not len(query_points):
    raise ValueError(f'{name}: no query points (expected [Q, 3] (t, y, x) '
                     'with Q >= 1)')
  low = np.asarray([0, 0, 0], np.float32)
  high = np.asarray([num_frames - 1, height, width], np.float32)
  t = np.round(query_points[:, 0])
  bad = ((t < 0) | (t > num_frames - 1)
         | np.any(query_points[:, 1:] < 0, -1)
         | (query_points[:, 1] > height) | (query_points[:, 2] > width)
         | ~np.all(np.isfinite(query_points), -1))
  if bad.any():
    first = int(np.flatnonzero(bad)[0])
    q = query_points[first]
    what = (f'{int(bad.sum())} of {len(query_points)} queries lie outside '
            f'the {width}x{height} video with {num_frames} frames (first: '
            f'#{first} t={q[0]:g}, x={q[2]:g}, y={q[1]:g}; valid: t in '
            f'[0, {num_frames - 1}], x in [0, {width}], y in [0, {height}])')
    if not clip:
      raise ValueError(f'{name}: {what}; pass --clip_queries (clip=True) to '
                       'clip them into the video')
    logging.warning('%s: %s; clipped into the video (--clip_queries).',
                    name, what)
    query_points = np.clip(np.nan_to_num(query_points), low, high)
  return query_points


def check_video(video: Any, name: str = 'video') -> tuple[int, int, int]:
  """(T, H, W) of a video [T, H, W, 3], uint8 or float in [0, 1].

  The value range of a float numpy / JAX array is checked (a [0, 255] float
  video is the usual mistake); lazy readers are checked by shape only.

  Raises:
    ValueError: naming `name`, the expected shape / dtype / range and what
      was given.
  """
  shape = tuple(np.shape(video))
  if len(shape) != 4 or shape[-1] != 3 or min(shape[:3], default=0) < 1:
    raise ValueError(f'{name}: expected shape [T, H, W, 3] with T, H, W >= '
                     f'1, got {shape}')
  dtype = getattr(video, 'dtype', None)
  if dtype is not None:
    dtype = np.dtype(dtype)
    if dtype != np.uint8 and not np.issubdtype(dtype, np.floating):
      raise ValueError(f'{name}: expected uint8 in [0, 255] or float in '
                       f'[0, 1], got dtype {dtype}')
    if np.issubdtype(dtype, np.floating) and isinstance(
        video, (np.ndarray, jax.Array)):
      low, high = float(video.min()), float(video.max())
      if not (0.0 <= low and high <= 1.0):
        raise ValueError(f'{name}: a float video must lie in [0, 1], got '
                         f'values in [{low:g}, {high:g}] (uint8 frames: '
                         'pass them as uint8)')
  return shape[0], shape[1], shape[2]


@dataclasses.dataclass(frozen=True)
class Tracker:
  """A loaded model and its tracker settings; call it to track points.

  Attributes:
    checkpoint: where the model came from.
    config: its pretraining config (`config.model` is the model's).
    model, params: the flax module and its parameters.
    predictor: window float32 [k, S, S, 3] -> Gaussians
      (`protocols.make_gaussian_predictor`).
    beta: the anchor blend used.
    beta_is_default: whether `beta` is the checkpoint's default.
    tracker_options: further keyword options of `protocols.make_trackers`.
  """
  checkpoint: str
  config: Any
  model: Any
  params: Any
  predictor: Any
  beta: float
  beta_is_default: bool
  tracker_options: dict[str, Any]

  @property
  def image_size(self) -> int:
    """S, the side of the model's square input."""
    return int(self.config.model.image_size)

  @property
  def window(self) -> int:
    """k, the frames per model window."""
    return int(self.config.model.num_frames)

  def describe(self) -> str:
    """One line: the model, its training data and the blend used."""
    return (f'model {self.checkpoint}: {self.config.model_name}, trained on '
            f'{checkpoint_info.describe_training(self.config)}; tracking '
            f'with beta={self.beta:g}'
            + (" (the checkpoint's default)" if self.beta_is_default
               else ''))

  def describe_input(self, height: int, width: int) -> str:
    """One line: how H x W frames map to the model's S x S input."""
    size = self.image_size
    how = ('aspect kept' if height == width else
           f'squeezed: aspect {width / height:.3g} -> 1, not kept')
    return (f'frames {width}x{height} -> the model\'s {size}x{size} input: '
            f'each {self.window}-frame window resized (bilinear, '
            f'antialiased; {how}); tracks mapped back to {width}x{height} '
            f'pixels by x * {width / size:.4g}, y * {height / size:.4g}')

  def __call__(self, video: Any, query_points: Any = None, *,
               grid: int | None = None, grid_frame: int = 0,
               clip_queries: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Tracks query points (or a grid) through a video (module docstring).

    Args:
      video: [T, H, W, 3] uint8 or float in [0, 1] (module docstring).
      query_points: [Q, 3] (t, y, x) in pixels of `video`; or None with
        `grid`.
      grid: N: N x N queries on cell centres of frame `grid_frame`
        (`grid_queries`), instead of query_points.
      grid_frame: the grid's frame.
      clip_queries: clip queries outside the video into it (with a
        warning) instead of raising ValueError (`check_queries`).

    Returns:
      (tracks float32 [Q, T, 2] (x, y) in pixels of `video`, occluded bool
      [Q, T]).

    Raises:
      ValueError: a bad video, bad queries, or neither / both of
        query_points and grid.
    """
    num_frames, height, width = check_video(video)
    if (query_points is None) == (grid is None):
      raise ValueError('pass query_points [Q, 3] (t, y, x) or grid=N, '
                       f'exactly one (got query_points='
                       f'{"None" if query_points is None else "..."}, '
                       f'grid={grid})')
    name = 'query_points'
    if grid is not None:
      query_points, name = grid_queries(int(grid), height, width,
                                        grid_frame), 'grid_frame'
    query_points = check_queries(query_points, num_frames, height, width,
                                 clip=clip_queries, name=name)
    track = protocols.make_trackers(
        ['zero_shot'], predictor=self.predictor,
        model_config=self.config.model, beta=self.beta,
        **self.tracker_options)['zero_shot']
    return track(video, query_points)


def _split_options(options: dict[str, Any], beta: float | None
                   ) -> tuple[dict[str, Any], dict[str, Any]]:
  """(predictor options, tracker options), or the error naming the bad."""
  predictor_names, tracker_names = option_names()
  unknown = sorted(set(options) - set(predictor_names) - set(tracker_names))
  if unknown:
    raise TypeError(f'unknown tracker option(s) {unknown}; valid: '
                    f'{sorted(set(predictor_names + tracker_names))}')
  if beta is not None and not 0.0 <= float(beta) <= 1.0:
    raise ValueError(f'beta: expected a blend in [0, 1], got {beta}')
  return ({k: v for k, v in options.items() if k in predictor_names},
          {k: v for k, v in options.items()
           if k in tracker_names and k not in predictor_names})


def make_tracker(config: Any, model: Any, params: Any, *,
                 checkpoint: str = '', beta: float | None = None,
                 **options) -> Tracker:
  """A `Tracker` of a model already in memory (e.g. just trained).

  Args:
    config: the model's pretraining config (`config.model`, `config.data`).
    model, params: the flax module and its 'params' collection.
    checkpoint: where they came from (for `Tracker.describe`).
    beta, **options: as `load_tracker`.

  Raises:
    TypeError: an option neither function takes (naming the valid ones).
    ValueError: beta outside [0, 1].
  """
  predictor_options, tracker_options = _split_options(options, beta)
  predictor = protocols.make_gaussian_predictor(model, params,
                                                **predictor_options)
  return Tracker(
      checkpoint=checkpoint or 'in memory', config=config, model=model,
      params=params, predictor=predictor,
      beta=(checkpoint_info.default_beta(config) if beta is None
            else float(beta)),
      beta_is_default=beta is None, tracker_options=tracker_options)


def load_tracker(checkpoint: str | None = None, *, pretrain_config: str = '',
                 step: int = -1, beta: float | None = None,
                 **options) -> Tracker:
  """Loads a checkpoint as a `Tracker` (module docstring for conventions).

  Args:
    checkpoint: a checkpoint directory, training workdir or params `.npz`;
      None = the shipped checkpoint (`configs.common.SHIPPED_CHECKPOINT`).
    pretrain_config: 'configs/pretrain.py:tiny' for an `.npz` without its
      `.json` (`loading.load_model`).
    step: checkpoint step of a directory (-1 = newest).
    beta: anchor blend in [0, 1]; None = the checkpoint's default
      (`checkpoint_info.default_beta`: 0 for real-photo models, the paper's
      0.3 otherwise).
    **options: keyword options of `protocols.make_gaussian_predictor`
      (fit_steps, fit_lr, mask_ratio, seed, ...) and of
      `protocols.make_trackers` (top_k, tau_vis, flow_source, ...).

  Returns:
    A `Tracker`: `tracker(video, query_points)` or `tracker(video, grid=N)`.

  Raises:
    TypeError: an option neither function takes (naming the valid ones),
      before anything is loaded.
    ValueError / FileNotFoundError: no shipped checkpoint, a missing
      checkpoint or config, beta outside [0, 1].
  """
  _split_options(options, beta)  # bad options fail before the (slow) load
  if checkpoint is None:
    checkpoint = checkpoint_info.shipped_checkpoint()
    if not checkpoint:
      raise ValueError('checkpoint=None takes the shipped checkpoint, which '
                       'is not in this install; pass checkpoint=...')
  config, model, params = loading.load_model(
      checkpoint, step=step, pretrain_config=pretrain_config)
  return make_tracker(config, model, params, checkpoint=checkpoint,
                      beta=beta, **options)
