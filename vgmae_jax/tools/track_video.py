r"""Zero-shot tracking of points in a user's video file.

  python -m vgmae_jax.tools.track_video --video=in.mp4 --grid=10 --out=/tmp/tracks
  python -m vgmae_jax.tools.track_video --checkpoint=/tmp/tiny --video=in.mp4 \
      --grid=10 --out=/tmp/tracks
  python -m vgmae_jax.tools.track_video --checkpoint=weights.npz \
      --pretrain_config=configs/pretrain.py:tiny --video=in.mp4 \
      --points=points.csv --out=/tmp/tracks

Bad input (a missing, corrupt or non-video file, queries outside the video,
an empty points file) is one line naming the flag, before the model loads;
`--clip_queries` clips outside queries with a warning instead.

Without --checkpoint the shipped checkpoint (`configs.common.
SHIPPED_CHECKPOINT`) is used. Queries: `--grid=N` puts N x N points on cell
centres of frame `--grid_frame`;
`--points=file.csv` has a header naming the columns `t,x,y` (any order;
t a frame index, x, y raster pixels of the input video, pixel centres at
+0.5).

Writes to `--out`:
  tracks.npz   TAP-Vid layout: 'query_points' [Q, 3] (t, y, x) pixels,
               'tracks' [Q, T, 2] (x, y) pixels, 'occluded' [Q, T] bool,
               'points' [Q, T, 2] = tracks / (W, H) in [0, 1] (the TAP-Vid
               pickle layout), 'video_size' (H, W), 'fps'.
  tracks.csv   query, frame, x, y, occluded (one row per query and frame).
  overlay.mp4 (or .gif)  tracks drawn on the input frames.

Tracking is `vgmae_jax.tracker` (`load_tracker`, the same tracker from
Python): the tracks equal `load_tracker(...)(frames, query_points)` on the
decoded frames with the same options (to float32 rounding with
`--match_lighting`, the default here; bit for bit without it). Streaming: frames are decoded lazily
by ffmpeg (imageio-ffmpeg) at the video's size, and only about two windows of
frames are held (plus the Gaussians of earlier windows when some query lies
on a later frame, see `tracking.windows`); each window is resized to the
model's square input by the tracker (bilinear, antialiased; a non-square
frame is squeezed) and tracks are mapped back exactly by (W / S, H / S).
The overlay pass decodes the video again and encodes it chunk by chunk
(`media_io.open_video_writer`, mediapy). Reading stays on imageio-ffmpeg
(see `data.video_files` for why not mediapy's reader); the frame count is
one decode of the whole file (`imageio_ffmpeg.count_frames_and_secs`). Query
counts are padded to powers of two, so a new number of points does not
recompile. Before tracking it prints what the model was trained on and at
what resolution (`checkpoint_info.describe_training`, from the checkpoint's
config or `.json`) and, in one line, how the frames map to the model's
square input; on videos of more than a few windows it prints progress
(windows done, elapsed time and time left: `track_progress`).
This path imports no TensorFlow.
"""
import collections
import csv
import dataclasses
import os
import sys
from typing import Any
import warnings

from absl import flags
import imageio_ffmpeg
import numpy as np

from vgmae_jax import cli
from vgmae_jax import tracker
from vgmae_jax.evals import checkpoint_info
from vgmae_jax.evals import protocols
from vgmae_jax.tools import track_progress
from vgmae_jax.tracking import flow_fit
from vgmae_jax.tracking import windows
from vgmae_jax.tracking import zero_shot
from vgmae_jax.viz import draw
from vgmae_jax.viz import media_io

_CHECKPOINT = flags.DEFINE_string('checkpoint', '', 'Checkpoint dir, '
                                  'workdir or params .npz (default: the '
                                  'shipped checkpoint).')
_PRETRAIN_CONFIG = flags.DEFINE_string(
    'pretrain_config', '', "Model config for .npz, e.g. "
    "'configs/pretrain.py:tiny'.")
_VIDEO = flags.DEFINE_string('video', None, 'Input video file (mp4, ...).')
_GRID = flags.DEFINE_integer('grid', 10, 'N x N query grid (if no --points).')
_GRID_FRAME = flags.DEFINE_integer('grid_frame', 0, 'Frame of the grid.')
_POINTS = flags.DEFINE_string('points', '', 'CSV of queries with columns '
                              't,x,y (pixels).')
_OUT = flags.DEFINE_string('out', None, 'Output directory.')
_MAX_FRAMES = flags.DEFINE_integer('max_frames', -1, 'Track only the first '
                                   'frames (-1 = all).')
_OVERLAY = flags.DEFINE_enum('overlay', 'mp4', ['mp4', 'gif', 'none'],
                             'Overlay video format.')
_TOP_K = flags.DEFINE_integer('top_k', zero_shot.TOP_K, 'Anchors per query.')
_TAU_VIS = flags.DEFINE_float('tau_vis', zero_shot.TAU_VIS,
                              'Visibility threshold.')
_BETA = flags.DEFINE_float(
    'beta', None, 'Anchor blend (the paper: 0.3; 0 = flow advection only). '
    'Default: the checkpoint\'s own (checkpoint_info.default_beta: 0 for '
    'models trained on real photos, which tracks them better at 64x64, '
    'docs/log/2026-12-24_real_photos.md; 0.3 otherwise).')
_CLIP_QUERIES = flags.DEFINE_bool(
    'clip_queries', False, 'Clip query points outside the video into it '
    '(with a warning) instead of stopping with an error.')
_FIT = protocols.FAST_FIT  # the fit's defaults (docs/motion_fit.md)
_FIT_STEPS = flags.DEFINE_integer(
    'fit_steps', _FIT['fit_steps'], "Steps of the test-time fit of each "
    "window's motion to its frames (tracking/flow_fit.py, not in the paper; "
    'the default, with --beta=0, tracks real footage far better: '
    "docs/motion_fit.md); 0 = the paper's tracker, no fit.")
_FIT_LR = flags.DEFINE_float('fit_lr', flow_fit.DEFAULT_LR,
                             "The Adam fit's rate (pixels per step).")
_FIT_SOLVER = flags.DEFINE_enum(
    'fit_solver', _FIT['fit_solver'], list(flow_fit.SOLVERS),
    "The fit's solver (docs/motion_fit.md, \"The fit's options\").")
_FIT_SCHEDULE = flags.DEFINE_enum('fit_schedule', _FIT['fit_schedule'],
                                  list(flow_fit.SCHEDULES),
                                  "The Adam fit's rate schedule.")
_FIT_COARSE_STEPS = flags.DEFINE_integer(
    'fit_coarse_steps', _FIT['fit_coarse_steps'],
    'Fit steps at half the model size first.')
_FIT_WEIGHTS_EVERY = flags.DEFINE_integer(
    'fit_weights_every', _FIT['fit_weights_every'], '0: re-render the flow '
    'with the tiled renderer every fit step; r >= 1: dense compositing '
    'weights recomputed every r steps.')
_FIT_GAIN = flags.DEFINE_bool(
    'fit_gain', _FIT['fit_gain'], "Gauss-Newton: rescale each pair's later "
    'frame by its per-channel gain, so lighting changes do not pull the '
    'flow.')
_FIT_SMOOTH = flags.DEFINE_float(
    'fit_smooth', _FIT['fit_smooth'], 'Blur sigma (model pixels) of the '
    'frames the fit compares, so noise and fine texture do not pull the '
    'flow; 0 = the frames as given.')
_FIT_WINDOW_GROUP = flags.DEFINE_integer(
    'fit_window_group', _FIT['fit_window_group'],
    'Windows predicted and fitted per batched call.')
_FIT_WARM_START = flags.DEFINE_bool(
    'fit_warm_start', _FIT['fit_warm_start'], "Start each window's fit from "
    "the previous window's fitted motion.")
_MATCH_LIGHTING = flags.DEFINE_bool(
    'match_lighting', True, "The model sees each window's frames mapped "
    "onto its first frame's per-channel mean and spread, so a global "
    'lighting change does not read as motion (docs/tracking.md; on by '
    "default here, off in the evaluator: the paper's input). "
    '--nomatch_lighting: the frames as given.')
_FLOW_SOURCE = flags.DEFINE_enum(
    'flow_source', 'weights', ['render', 'weights'],
    "The tracker's flow: 'weights' (the compositing weights at the query "
    "points; the same tracks to 1e-4 px, half the tracking time) or "
    "'render' (the paper's dense flow render; docs/tracking.md).")


class VideoFrames:
  """Lazily decoded frames of a video file, resized by ffmpeg.

  Behaves like a read-only uint8 array [T, height, width, 3] for `.shape`
  and contiguous slices `frames[a:b]`. Frames are decoded sequentially; a
  slice starting before the decoder position restarts the decoder (the
  last `keep` frames are buffered, so overlapping windows do not).
  """

  def __init__(self, path: str, height: int | None = None,
               width: int | None = None, max_frames: int = -1,
               keep: int = 32):
    if not os.path.isfile(path):
      raise FileNotFoundError(f'video file not found: {path!r}')
    self.path = path
    reader = imageio_ffmpeg.read_frames(path)
    meta = next(reader)
    reader.close()
    self.source_width, self.source_height = meta['source_size']
    self.fps = float(meta.get('fps') or 25.0)
    count, _ = imageio_ffmpeg.count_frames_and_secs(path)
    if max_frames >= 0:
      count = min(count, max_frames)
    if count < 1:
      raise ValueError(f'video {path!r} has no frames')
    self.height = int(height or self.source_height)
    self.width = int(width or self.source_width)
    self.shape = (int(count), self.height, self.width, 3)
    self._keep = keep
    self._buffer = collections.OrderedDict()
    self._reader = None
    self._position = 0

  def __len__(self) -> int:
    return self.shape[0]

  def _restart(self):
    if self._reader is not None:
      self._reader.close()
    params = None
    if (self.height, self.width) != (self.source_height, self.source_width):
      params = ['-vf', f'scale={self.width}:{self.height}:flags=area']
    self._reader = imageio_ffmpeg.read_frames(self.path, output_params=params)
    next(self._reader)  # meta
    self._position = 0

  def _frame(self, index: int) -> np.ndarray:
    if index in self._buffer:
      return self._buffer[index]
    if self._reader is None or index < self._position:
      self._restart()
    while True:
      raw = next(self._reader)
      frame = np.frombuffer(raw, np.uint8).reshape(self.height, self.width, 3)
      self._buffer[self._position] = frame
      while len(self._buffer) > self._keep:
        self._buffer.popitem(last=False)
      self._position += 1
      if self._position - 1 == index:
        return frame

  def __getitem__(self, item) -> np.ndarray:
    if not isinstance(item, slice) or item.step not in (None, 1):
      raise ValueError('VideoFrames supports contiguous slices only')
    start, stop, _ = item.indices(len(self))
    return np.stack([self._frame(i) for i in range(start, stop)], axis=0)

  def close(self):
    if self._reader is not None:
      self._reader.close()
      self._reader = None


def probe_video(path: str, max_frames: int = -1,
                flag: str = 'video') -> tuple[int, int, int]:
  """(num_frames, height, width) of a video file, or a one-line UsageError.

  Runs before anything else in the CLI (no model, no JAX backend), so a
  missing, corrupt or non-video file costs nothing and prints no ffmpeg
  output.
  """
  cli.require_file(flag, path, 'video file')
  try:
    reader = imageio_ffmpeg.read_frames(path)
    meta = next(reader)
    reader.close()
    width, height = meta['source_size']
    count, _ = imageio_ffmpeg.count_frames_and_secs(path)
  except (RuntimeError, OSError, StopIteration, KeyError, ValueError,
          TypeError):
    raise cli.UsageError(
        f'--{flag}: {path!r} is not a video ffmpeg can decode') from None
  if max_frames >= 0:
    count = min(count, max_frames)
  if count < 1:
    raise cli.UsageError(f'--{flag}: {path!r} has no frames')
  return int(count), int(height), int(width)


def read_points_csv(path: str) -> np.ndarray:
  """Queries [Q, 3] (t, y, x) from a CSV with a 't,x,y' header."""
  with open(path, newline='') as f:
    reader = csv.DictReader(f)
    fields = [c.strip().lower() for c in reader.fieldnames or []]
    if not {'t', 'x', 'y'} <= set(fields):
      raise ValueError(f'points CSV {path!r} needs a header with columns '
                       f't, x, y; got {reader.fieldnames}')
    rows = [{k.strip().lower(): v for k, v in row.items()} for row in reader]
  return np.asarray([[float(r['t']), float(r['y']), float(r['x'])]
                     for r in rows], np.float32).reshape(-1, 3)


def write_tracks(out: str, query_points: np.ndarray, tracks: np.ndarray,
                 occluded: np.ndarray, height: int, width: int,
                 fps: float) -> None:
  """Writes tracks.npz (TAP-Vid layout) and tracks.csv."""
  os.makedirs(out, exist_ok=True)
  scale = np.asarray([width, height], np.float32)
  np.savez(os.path.join(out, 'tracks.npz'), query_points=query_points,
           tracks=tracks, occluded=occluded, points=tracks / scale,
           video_size=np.asarray([height, width]), fps=np.asarray(fps))
  with open(os.path.join(out, 'tracks.csv'), 'w', newline='') as f:
    writer = csv.writer(f)
    writer.writerow(['query', 'frame', 'x', 'y', 'occluded'])
    for q in range(tracks.shape[0]):
      for t in range(tracks.shape[1]):
        writer.writerow([q, t, f'{tracks[q, t, 0]:.3f}',
                         f'{tracks[q, t, 1]:.3f}', int(occluded[q, t])])


def write_overlay(path: str, frames: VideoFrames, tracks: np.ndarray,
                  occluded: np.ndarray, *, chunk: int = 32,
                  trail: int = 8) -> None:
  """Streams the overlay: decode, draw, encode `chunk` frames at a time.

  mp4 is H.264 at crf 18; a GIF gets one palette for the whole clip, which
  ffmpeg computes at the end (it holds the frames until then).
  """
  height, width = frames.shape[1:3]
  pad_h, pad_w = height + height % 2, width + width % 2
  colors = draw.track_colors(tracks.shape[0])
  num_frames = frames.shape[0]
  with media_io.open_video_writer(path, pad_h, pad_w,
                                  fps=frames.fps) as writer:
    for start in range(0, num_frames, chunk):
      stop = min(start + chunk, num_frames)
      context = max(0, start - trail)
      drawn = draw.draw_tracks(frames[context:stop], tracks[:, context:stop],
                               occluded[:, context:stop], trail=trail,
                               colors=colors)[start - context:]
      if (pad_h, pad_w) != (height, width):
        drawn = np.pad(drawn, ((0, 0), (0, pad_h - height),
                               (0, pad_w - width), (0, 0)), mode='edge')
      for frame in drawn:
        writer.add_image(np.ascontiguousarray(frame))


def track_file(video: str, query_points: np.ndarray | None,
               point_tracker: tracker.Tracker, out: str, *, grid: int = 10,
               grid_frame: int = 0, max_frames: int = -1,
               overlay: str = 'mp4',
               clip_queries: bool = False) -> dict[str, Any]:
  """Tracks queries (or a grid) through a video file and writes the outputs.

  The frames are decoded at the video's size and tracked by `point_tracker`
  (which resizes each window to the model's input), so the tracks equal
  `point_tracker(frames, query_points)` on the decoded frames.

  Args:
    video: path of the input video.
    query_points: [Q, 3] (t, y, x) pixels of the input video, or None for a
      `grid` x `grid` grid on frame `grid_frame`.
    point_tracker: a `vgmae_jax.tracker.Tracker` (`load_tracker`).
    out: output directory.
    grid, grid_frame: grid queries when `query_points` is None.
    max_frames: track only the first frames (-1 = all).
    overlay: 'mp4', 'gif' or 'none'.
    clip_queries: clip queries outside the video (with a warning) instead
      of raising ValueError (`tracker.check_queries`).

  Returns:
    {'tracks': [Q, T, 2], 'occluded': [Q, T], 'query_points': [Q, 3]}.
  """
  window = point_tracker.window
  frames = VideoFrames(video, max_frames=max_frames, keep=2 * window)
  height, width = frames.source_height, frames.source_width
  if query_points is None:
    query_points = tracker.grid_queries(grid, height, width, grid_frame)
  query_points = tracker.check_queries(query_points, len(frames), height,
                                       width, clip=clip_queries)
  reporting = dataclasses.replace(
      point_tracker, predictor=track_progress.with_progress(point_tracker.predictor,
                                             len(frames), window))
  tracks, occluded = reporting(frames, query_points)
  write_tracks(out, query_points, tracks, occluded, height, width, frames.fps)
  frames.close()
  if overlay != 'none':
    full = VideoFrames(video, max_frames=max_frames)
    write_overlay(os.path.join(out, f'overlay.{overlay}'), full, tracks,
                  occluded)
    full.close()
  return {'tracks': tracks, 'occluded': occluded,
          'query_points': query_points}


def fit_options() -> dict[str, Any]:
  """The --fit_* flags as `make_gaussian_predictor` keyword arguments."""
  return {'fit_steps': _FIT_STEPS.value, 'fit_lr': _FIT_LR.value,
          'fit_solver': _FIT_SOLVER.value,
          'fit_schedule': _FIT_SCHEDULE.value,
          'fit_coarse_steps': _FIT_COARSE_STEPS.value,
          'fit_weights_every': _FIT_WEIGHTS_EVERY.value,
          'fit_gain': _FIT_GAIN.value,
          'fit_smooth': _FIT_SMOOTH.value,
          'fit_window_group': _FIT_WINDOW_GROUP.value,
          'fit_warm_start': _FIT_WARM_START.value}


def main(argv):
  del argv  # cli.run rejects extra arguments
  # imageio-ffmpeg starts ffmpeg with a preexec_fn (fork, then exec), which
  # runs Python's at-fork hooks: JAX's os.fork() warning cannot tell it from
  # a bare fork.
  warnings.filterwarnings('ignore', message=r'os\.fork\(\) was called',
                          category=RuntimeWarning)
  # Every input is checked before the model is loaded (or JAX started).
  checkpoint = _CHECKPOINT.value or checkpoint_info.shipped_checkpoint()
  if not checkpoint:
    raise cli.UsageError('--checkpoint: empty and the shipped checkpoint is '
                         'not in this install; pass --checkpoint=...')
  cli.require_path('checkpoint', checkpoint,
                   'checkpoint (workdir, checkpoint dir or .npz)')
  if _PRETRAIN_CONFIG.value:
    cli.require_file('pretrain_config', _PRETRAIN_CONFIG.value.split(':')[0],
                     'config file')
  num_frames, height, width = probe_video(_VIDEO.value, _MAX_FRAMES.value)
  if _POINTS.value:
    cli.require_file('points', _POINTS.value, 'CSV file')
    queries, flag = read_points_csv(_POINTS.value), 'points'
    if not len(queries):
      raise cli.UsageError(f'--points: {_POINTS.value!r} has a header but '
                           'no query rows (expected lines t,x,y)')
  else:
    queries, flag = None, 'grid_frame'
    if _GRID.value < 1:
      raise cli.UsageError(f'--grid: expected >= 1, got {_GRID.value}')
  try:
    queries = tracker.check_queries(
        tracker.grid_queries(_GRID.value, height, width, _GRID_FRAME.value)
        if queries is None else queries, num_frames, height, width,
        clip=_CLIP_QUERIES.value, name=f'--{flag}')
  except ValueError as e:
    raise cli.UsageError(str(e)) from None
  fit = fit_options()
  try:
    protocols.check_fit_options(
        prefix='--fit_', **{k[len('fit_'):]: v for k, v in fit.items()})
  except ValueError as e:
    raise cli.UsageError(str(e)) from None
  if _BETA.value is not None and not 0.0 <= _BETA.value <= 1.0:
    raise cli.UsageError(f'--beta: expected a blend in [0, 1], got '
                         f'{_BETA.value}')
  point_tracker = tracker.load_tracker(
      checkpoint, pretrain_config=_PRETRAIN_CONFIG.value, beta=_BETA.value,
      **fit, match_lighting=_MATCH_LIGHTING.value, top_k=_TOP_K.value,
      tau_vis=_TAU_VIS.value,
      flow_source=_FLOW_SOURCE.value)
  print(point_tracker.describe(), file=sys.stderr, flush=True)
  print(point_tracker.describe_input(height, width), file=sys.stderr,
        flush=True)
  result = track_file(
      _VIDEO.value, queries, point_tracker, _OUT.value,
      max_frames=_MAX_FRAMES.value, overlay=_OVERLAY.value,
      clip_queries=_CLIP_QUERIES.value)
  print(f"tracked {result['tracks'].shape[0]} points over "
        f"{result['tracks'].shape[1]} frames; outputs in "
        f'{os.path.abspath(_OUT.value)}: tracks.npz, tracks.csv'
        + ('' if _OVERLAY.value == 'none' else f', overlay.{_OVERLAY.value}'),
        flush=True)


def run() -> None:
  """`python -m vgmae_jax.tools.track_video`: requires --video / --out, runs
  `main`."""
  flags.mark_flags_as_required(['video', 'out'])
  cli.run(main)


if __name__ == '__main__':
  run()
