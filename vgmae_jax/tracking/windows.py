"""Zero-shot tracking through videos longer than the model's window.

The model predicts Gaussians for a window of k frames at its input resolution
S_h x S_w. A video of T frames at H x W is covered by overlapping windows
(`window_starts`): stride k - 1, so consecutive windows share one frame, and
the last window is shifted to end at frame T - 1 (it may then share more than
one frame with its predecessor). A video shorter than k frames is one window
padded by repeating its last frame; the padded frames are dropped.

Chaining (every query is tracked over the whole video, forwards and
backwards from its query frame):
* A query's home window is the last window that starts at or before its
  query frame; there it is tracked in both directions (`track_zero_shot`).
* Forwards: the track's position at the LAST frame of window w - 1 becomes the
  query of window w (at that frame, which window w also contains). Window w
  supplies the frames after it.
* Backwards: the position at the FIRST frame of window w + 1 becomes the query
  of window w, which supplies the frames before it.
* Occlusion state: the hand-over frame keeps the position and occlusion flag
  of the earlier window in the chain (the window that reached it). Gaussians
  of different windows are separate predictions with no shared identities,
  so the next window re-selects its anchors at the handed-over position and
  its own mass test decides visibility from there on. A point that is
  occluded at a hand-over frame is therefore re-anchored on whatever surface
  is visible at its estimated position (a known limitation).
* The forward pass visits windows in order, the backward pass in reverse; a
  window whose queries all need the backward pass is predicted only then.
  Gaussians (small: [k, N, 3] means) are cached between the passes only for
  windows before the latest home window, so a video whose queries are all on
  frame 0 streams through with bounded memory.

Resolution: each window is resized to the camera's size (bilinear,
antialiased); query (x, y) are scaled by (S_w / W, S_h / H) and tracks are
mapped back exactly by (W / S_w, H / S_h). Raster coordinates scale without
half-pixel shifts because (0, 0) is the image corner (docs/conventions.md), e.g.
x_256 = x_model * 256 / image_size.

Query counts are padded to fixed buckets (powers of two, `bucket_size`), so
a new number of points does not recompile the tracker.

Window groups: a `WindowGroupPredictor` predicts (and fits) G consecutive
windows per call instead of one. The windows are then computed in video
order, a group at a time, whenever the chain first needs a window not yet
computed; each group's Gaussians are held until the chain has used them
(and cached as above). A video of at most G windows is one call of its
own window count; longer videos are cut into groups of G and a last group
padded to a power of two (repeating its last window), so a video length
compiles at most twice. The predictor's carry (e.g. the last fitted
window, for warm starts) passes from each group to the next.
"""
import dataclasses
import functools
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from vgmae_jax import render
from vgmae_jax.tracking import zero_shot

Array = Any
PredictFn = Callable[[np.ndarray], Mapping[str, Array]]


@dataclasses.dataclass(frozen=True)
class WindowGroupPredictor:
  """Predicts the Gaussians of consecutive windows in groups (docstring).

  Attributes:
    predict_group: (clips float32 [G, k, S_h, S_w, 3], shared int [G],
      carry) -> (Gaussians with a leading G axis: 'means' [G, k, N, 3],
      'scales' [G, N, 3], ..., new carry). shared[g] is the frame of the
      previous window that window g's frame 0 is (k - 1 but for a shifted
      last window); carry is None for a video's first group.
    group_size: G, the most windows per call (>= 1).
  """
  predict_group: Callable[..., tuple[Mapping[str, Array], Any]]
  group_size: int

  def __call__(self, clip: Array) -> dict[str, Array]:
    """One window on its own (a `PredictFn`; no predecessor)."""
    clip = jnp.asarray(clip, jnp.float32)
    shared = np.asarray([clip.shape[0] - 1], np.int32)
    out, _ = self.predict_group(clip[None], shared, None)
    return jax.tree.map(lambda x: x[0], out)  # 'camera' is a pytree


def window_starts(num_frames: int, window: int) -> list[int]:
  """First frames of the overlapping windows covering `num_frames` frames.

  Args:
    num_frames: T >= 1.
    window: k >= 2 frames per window.

  Returns:
    Increasing starts; window w covers [s_w, min(s_w + k, T) - 1]. Stride is
    k - 1; the last window ends at T - 1.
  """
  if int(window) < 2:
    raise ValueError(f'window must be >= 2 frames, got {window}')
  if int(num_frames) < 1:
    raise ValueError(f'num_frames must be >= 1, got {num_frames}')
  starts = []
  start = 0
  while start + window < num_frames:
    starts.append(start)
    start += window - 1
  last = max(num_frames - window, 0)
  if not starts or starts[-1] != last:
    starts.append(last)
  return starts


def bucket_size(num_queries: int, min_size: int = 16) -> int:
  """The smallest power of two >= max(num_queries, min_size)."""
  n = max(int(num_queries), int(min_size), 1)
  return 1 << (n - 1).bit_length()


def pad_queries(query_points: np.ndarray, size: int,
                fill: tuple[float, float, float]) -> np.ndarray:
  """Pads [Q, 3] queries to [size, 3] with copies of `fill` (t, y, x)."""
  pad = np.tile(np.asarray(fill, np.float32)[None], (size - len(query_points),
                                                     1))
  return np.concatenate([np.asarray(query_points, np.float32), pad], axis=0)


@functools.partial(jax.jit, static_argnames=('height', 'width'))
def resize_video(video: Array, *, height: int, width: int) -> Array:
  """Bilinear, antialiased resize of [k, H, W, 3] float to [k, h, w, 3]."""
  out_shape = (video.shape[0], height, width, video.shape[-1])
  return jax.image.resize(video, out_shape, 'linear', antialias=True)


def _as_float_window(frames: np.ndarray) -> np.ndarray:
  """uint8 [0, 255] or float [0, 1] frames -> float32 [0, 1]."""
  frames = np.asarray(frames)
  if frames.dtype == np.uint8:
    return frames.astype(np.float32) / 255.0
  return frames.astype(np.float32)


def _squeeze_gaussians(gaussians: Mapping[str, Array],
                       window: int) -> dict[str, jax.Array]:
  """Drops a leading batch axis of 1 and checks the window length."""
  out = {}
  for key, rank in (('means', 3), ('scales', 2), ('quats', 2),
                    ('opacities', 1)):
    if key not in gaussians:
      raise ValueError(f'predict_gaussians must return a dict with key '
                       f'{key!r}, got keys {sorted(gaussians)}')
    value = jnp.asarray(gaussians[key])
    if value.ndim == rank + 1 and value.shape[0] == 1:
      value = value[0]
    out[key] = value
  if out['means'].ndim != 3 or out['means'].shape[0] != window:
    raise ValueError(f"predict_gaussians()['means'] must have shape "
                     f"[k={window}, N, 3] (or [1, k, N, 3]), got "
                     f"{tuple(jnp.shape(gaussians['means']))}")
  if 'camera' in gaussians:  # the window's per-frame cameras
    camera = gaussians['camera']
    if jnp.ndim(camera.fx) == 2 and jnp.shape(camera.fx)[0] == 1:
      camera = jax.tree.map(lambda x: x[0], camera)
    if jnp.shape(camera.fx) != (window,):
      raise ValueError(f"predict_gaussians()['camera'] must be per-frame "
                       f'cameras with fields [k={window}] (or [1, k]), got '
                       f'fx of shape {jnp.shape(camera.fx)}')
    out['camera'] = camera
  return out


def check_video_and_queries(video: Any, query_points: Any, *,
                            name: str = 'video'
                            ) -> tuple[int, int, int, np.ndarray, np.ndarray]:
  """Validates a whole video and its queries (the whole-video trackers).

  Args:
    video: [T, H, W, 3] frames (any array type; only the shape is read).
    query_points: [Q, 3] (t, y, x); t must round into [0, T).
    name: the video argument's name in error messages.

  Returns:
    (T, H, W, query_points float32 [Q, 3], query_t int64 [Q] rounded t).

  Raises:
    ValueError: naming the argument, the expected shape or range and what
      was given.
  """
  shape = tuple(np.shape(video))
  if len(shape) != 4 or shape[-1] != 3:
    raise ValueError(f'{name} must have shape [T, H, W, 3], got {shape}')
  num_frames, height, width = shape[:3]
  query_points = np.asarray(query_points, np.float32)
  if query_points.ndim != 2 or query_points.shape[1] != 3:
    raise ValueError(f'query_points must have shape [Q, 3] (t, y, x), got '
                     f'{query_points.shape}')
  query_t = np.round(query_points[:, 0]).astype(np.int64)
  if len(query_t) and (query_t.min() < 0 or query_t.max() >= num_frames):
    raise ValueError(f'query_points[:, 0] must round into [0, '
                     f'{num_frames - 1}], got [{query_t.min()}, '
                     f'{query_t.max()}]')
  return num_frames, height, width, query_points, query_t


def chain_windows(num_frames: int, window: int, query_t: np.ndarray,
                  query_xy: np.ndarray,
                  run: Callable[[int, np.ndarray, np.ndarray],
                                tuple[np.ndarray, np.ndarray]]
                  ) -> tuple[np.ndarray, np.ndarray]:
  """Chains per-window tracking over a whole video (module docstring).

  Shared by the zero-shot tracker (`track_long_video`) and the readout
  (`readout.predict.predict_readout`).

  Args:
    num_frames: T.
    window: k >= 2.
    query_t: int [Q] query frames in [0, T).
    query_xy: float [Q, 2] (x, y) query positions (any pixel units).
    run: run(w, local_t [Q], xy [Q, 2]) -> (tracks [Q, k, 2], occluded
      [Q, k]) for window index w (frames starts[w] .. starts[w] + k - 1).

  Returns:
    (tracks [Q, T, 2] in the units of query_xy, occluded bool [Q, T]).
  """
  starts = window_starts(num_frames, window)
  ends = [min(s + window, num_frames) - 1 for s in starts]
  num_q = len(query_t)
  tracks = np.zeros((num_q, num_frames, 2), np.float32)
  occluded = np.ones((num_q, num_frames), bool)
  if not num_q:
    return tracks, occluded
  home = np.searchsorted(np.asarray(starts), query_t, side='right') - 1
  rows = np.arange(num_q)

  def assign(w, mask, first, last, tr, oc):
    if last < first or not mask.any():
      return
    frame_ids = np.arange(first, last + 1)
    sel = rows[mask]
    tracks[np.ix_(sel, frame_ids)] = tr[np.ix_(sel, frame_ids - starts[w])]
    occluded[np.ix_(sel, frame_ids)] = oc[np.ix_(sel, frame_ids - starts[w])]

  for w in range(len(starts)):  # home windows and forward chains
    is_home, is_next = home == w, home < w
    if not (is_home | is_next).any():
      continue
    handover = ends[w - 1] if w > 0 else 0
    local_t = np.where(is_home, query_t - starts[w], handover - starts[w])
    xy = np.where(is_home[:, None], query_xy, tracks[:, handover])
    tr, oc = run(w, local_t, xy)
    assign(w, is_home, starts[w], ends[w], tr, oc)
    assign(w, is_next, handover + 1, ends[w], tr, oc)
  for w in range(len(starts) - 2, -1, -1):  # backward chains
    is_prev = home > w
    if not is_prev.any():
      continue
    handover = starts[w + 1]
    tr, oc = run(w, np.full(num_q, handover - starts[w]), tracks[:, handover])
    assign(w, is_prev, starts[w], handover - 1, tr, oc)
  return tracks, occluded


def group_sizes(num_windows: int, group_size: int) -> list[tuple[int, int]]:
  """(windows, padded size) of each group call (module docstring)."""
  if int(group_size) < 1:
    raise ValueError(f'group_size: expected >= 1, got {group_size}')
  if num_windows <= group_size:
    return [(num_windows, num_windows)]
  sizes = [(group_size, group_size)] * (num_windows // group_size)
  rest = num_windows % group_size
  if rest:
    sizes.append((rest, min(bucket_size(rest, 1), group_size)))
  return sizes


def _grouped(predictor: WindowGroupPredictor, read_clip: Callable[[int], Any],
             starts: list[int], window: int) -> Callable[[int], Any]:
  """Window index -> its Gaussians, computed a group at a time, in order."""
  sizes = group_sizes(len(starts), predictor.group_size)
  ready = {}
  state = {'group': 0, 'next': 0, 'carry': None}

  def compute_group():
    count, padded = sizes[state['group']]
    first = state['next']
    ids = list(range(first, first + count))
    clips = [read_clip(w) for w in ids]
    clips += clips[-1:] * (padded - count)
    shared = [starts[w] - starts[w - 1] if w else window - 1 for w in ids]
    shared += [window - 1] * (padded - count)
    out, state['carry'] = predictor.predict_group(
        jnp.stack(clips), np.asarray(shared, np.int32), state['carry'])
    for j, w in enumerate(ids):
      ready[w] = jax.tree.map(lambda x, j=j: x[j], out)
    state['group'] += 1
    state['next'] = first + count

  def predict_window(w):
    while w not in ready:
      if w < state['next']:
        raise RuntimeError(f'window {w} was requested twice without being '
                           'cached')
      compute_group()
    return ready.pop(w)

  return predict_window


def track_long_video(frames: Any,
                     query_points: Array,
                     predict_gaussians: PredictFn,
                     camera: render.Camera,
                     *,
                     window: int,
                     top_k: int = zero_shot.TOP_K,
                     tau_vis: float = zero_shot.TAU_VIS,
                     beta: float = zero_shot.BETA,
                     flow_source: str = 'render',
                     flow_normalize: bool = False,
                     min_bucket: int = 16) -> tuple[np.ndarray, np.ndarray]:
  """Tracks queries through a whole video by chaining model windows.

  Args:
    frames: [T, H, W, 3] uint8 or float in [0, 1]: a numpy array or any
      object with `.shape` and slicing `frames[a:b]` (e.g. a lazy reader;
      only one window of frames is read at a time).
    query_points: [Q, 3] (t, y, x), t a frame index in [0, T), (x, y) raster
      pixels of the H x W frames.
    predict_gaussians: maps a window float32 [k, S_h, S_w, 3] in [0, 1] to
      {'means': [k, N, 3], 'scales': [N, 3], 'quats': [N, 4],
      'opacities': [N]} (a leading batch axis of 1 is accepted), and for a
      model with a per-frame camera 'camera': the window's cameras (fields
      [k]), which then replace `camera` for that window; or a
      `WindowGroupPredictor` (windows computed in groups, module
      docstring).
    camera: the model's camera; its size is (S_h, S_w).
    window: k, the model's number of frames (>= 2).
    top_k, tau_vis, beta, flow_source, flow_normalize: see
      `zero_shot.track_zero_shot`.
    min_bucket: smallest padded query count.

  Returns:
    tracks: [Q, T, 2] float32 (x, y) in raster pixels of the H x W frames.
    occluded: [Q, T] bool.

  Raises:
    ValueError: on malformed inputs.
  """
  num_frames, height, width, query_points, query_t = check_video_and_queries(
      frames, query_points, name='frames')
  num_queries = len(query_points)
  if num_queries == 0:
    return (np.zeros((0, num_frames, 2), np.float32),
            np.ones((0, num_frames), bool))

  model_h, model_w = camera.height, camera.width
  to_model = np.asarray([model_w / width, model_h / height], np.float32)
  starts = window_starts(num_frames, window)
  ends = [min(s + window, num_frames) - 1 for s in starts]
  home = np.searchsorted(np.asarray(starts), query_t, side='right') - 1
  query_xy = query_points[:, [2, 1]] * to_model  # model pixels
  bucket = bucket_size(num_queries, min_bucket)
  fill = (0.0, model_h / 2.0, model_w / 2.0)
  cache = {}
  last_home = int(home.max())

  def read_clip(w):
    clip = _as_float_window(frames[starts[w]:ends[w] + 1])
    if len(clip) < window:  # short video: repeat the last frame
      clip = np.concatenate(
          [clip, np.repeat(clip[-1:], window - len(clip), axis=0)], axis=0)
    return resize_video(jnp.asarray(clip), height=model_h, width=model_w)

  if isinstance(predict_gaussians, WindowGroupPredictor):
    predict_window = _grouped(predict_gaussians, read_clip, starts, window)
  else:
    predict_window = lambda w: predict_gaussians(read_clip(w))

  def gaussians_of(w):
    if w in cache:
      return cache[w]
    g = _squeeze_gaussians(predict_window(w), window)
    if w < last_home:
      cache[w] = g
    return g

  def run(w, local_t, xy):
    g = gaussians_of(w)
    queries = np.stack([local_t.astype(np.float32), xy[:, 1], xy[:, 0]], -1)
    queries = pad_queries(queries, bucket, fill)
    tr, oc = zero_shot.track_zero_shot(
        g['means'], g['scales'], g['quats'], g['opacities'],
        g.get('camera', camera),
        queries, top_k=top_k, tau_vis=tau_vis, beta=beta,
        flow_source=flow_source, flow_normalize=flow_normalize)
    return np.asarray(tr)[:num_queries], np.asarray(oc)[:num_queries]

  tracks, occluded = chain_windows(num_frames, window, query_t, query_xy,
                                   run)
  tracks = tracks / to_model
  return tracks.astype(np.float32), occluded
