"""Raster drawing: antialiased primitives, points, tracks, grids (numpy).

Numpy only, plus matplotlib for colormaps. JAX arrays are accepted and
converted with `np.asarray`. Images are [H, W, 3] (or [H, W], [H, W, 4]) and
videos [T, H, W, 3], either uint8 in [0, 255] or float in [0, 1]; outputs
are uint8. Points are (x, y) raster pixels, pixel (row i, col j) having its
centre at (j + 0.5, i + 0.5) (docs/DESIGN.md).

`paint_disc` / `paint_segment` blend antialiased shapes into a float
[H, W, 3] canvas in place (coverage from the signed distance of each pixel
centre to the shape); they clip to the frame and skip non-finite points.
`draw_points`, `draw_tracks`, `track_strip` and `image_grid` build on them.
Conversion and files: `viz.media_io`.
"""
from typing import Any, Sequence

import matplotlib
import numpy as np

from vgmae_jax.viz import media_io

ArrayLike = Any


def coverage(signed_dist: np.ndarray, antialias: bool) -> np.ndarray:
  """Pixel coverage from a signed distance (> 0 inside), in pixels."""
  if antialias:
    return np.clip(signed_dist + 0.5, 0.0, 1.0)
  return (signed_dist >= 0).astype(np.float32)


def pixel_box(canvas, xmin, xmax, ymin, ymax):
  """Pixel index ranges whose centres may lie in [xmin, xmax] x [ymin, ymax]."""
  h, w = canvas.shape[:2]
  if not np.all(np.isfinite([xmin, xmax, ymin, ymax])):
    return None
  x0, x1 = max(int(np.floor(xmin)), 0), min(int(np.ceil(xmax)) + 1, w)
  y0, y1 = max(int(np.floor(ymin)), 0), min(int(np.ceil(ymax)) + 1, h)
  if x0 >= x1 or y0 >= y1:
    return None
  return y0, y1, x0, x1


def blend(canvas, box, cover, color, alpha):
  """canvas[box] = (1 - a) canvas[box] + a color with a = cover * alpha."""
  y0, y1, x0, x1 = box
  a = (cover * alpha)[..., None].astype(np.float32)
  region = canvas[y0:y1, x0:x1]
  region *= 1.0 - a
  region += a * color


def pixel_centres(box):
  """(x [1, w], y [h, 1]) pixel-centre coordinates of a `pixel_box`."""
  y0, y1, x0, x1 = box
  return (np.arange(x0, x1, dtype=np.float64)[None, :] + 0.5,
          np.arange(y0, y1, dtype=np.float64)[:, None] + 0.5)


def paint_disc(canvas, x, y, radius, color, alpha=1.0, hollow=False,
               thickness=1.0, antialias=True):
  """Filled disc, or ring of width `thickness` when hollow, at (x, y)."""
  pad = radius + thickness + 1.0
  box = pixel_box(canvas, x - pad, x + pad, y - pad, y + pad)
  if box is None:
    return
  xs, ys = pixel_centres(box)
  d = np.hypot(xs - x, ys - y)
  if hollow:
    cov = coverage(0.5 * thickness - np.abs(d - radius), antialias)
  else:
    cov = coverage(radius - d, antialias)
  blend(canvas, box, cov, color, alpha)


def paint_segment(canvas, p0, p1, color, alpha=1.0, width=1.0,
                  antialias=True):
  """Line segment from p0 to p1 ((x, y) pixels) of the given width."""
  half = 0.5 * width
  pad = half + 1.0
  box = pixel_box(canvas, min(p0[0], p1[0]) - pad, max(p0[0], p1[0]) + pad,
                  min(p0[1], p1[1]) - pad, max(p0[1], p1[1]) + pad)
  if box is None:
    return
  xs, ys = pixel_centres(box)
  dx, dy = p1[0] - p0[0], p1[1] - p0[1]
  length2 = dx * dx + dy * dy
  if length2 > 0:
    s = np.clip(((xs - p0[0]) * dx + (ys - p0[1]) * dy) / length2, 0.0, 1.0)
  else:
    s = 0.0
  d = np.hypot(xs - (p0[0] + s * dx), ys - (p0[1] + s * dy))
  blend(canvas, box, coverage(half - d, antialias), color, alpha)


def track_colors(num: int, cmap: str = 'gist_rainbow') -> np.ndarray:
  """[num, 3] float colours in [0, 1], evenly spaced along a colormap."""
  values = np.linspace(0.0, 1.0, max(num, 1), endpoint=False)[:num]
  return np.asarray(matplotlib.colormaps[cmap](values))[:, :3].astype(
      np.float32)


def resolve_colors(colors, num, cmap):
  """[num, 3] float colours from user `colors` ([num, 3] / [3]) or `cmap`."""
  if colors is None:
    return track_colors(num, cmap)
  c = np.asarray(colors)
  if c.ndim == 1:
    c = np.broadcast_to(c, (num, c.shape[0]))
  if c.shape != (num, 3):
    raise ValueError(f'colors: expected [{num}, 3], got shape {c.shape}')
  return media_io.to_float01(c, name='colors')


def check_points(points, leading, name):
  p = np.asarray(points, dtype=np.float64)
  if p.shape[:-1] != tuple(leading) or p.shape[-1] != 2:
    raise ValueError(f'{name}: expected [{", ".join(map(str, leading))}, 2] '
                     f'(x, y) pixels, got shape {p.shape}')
  return p


def default_radius(h, w):
  return max(2.0, min(h, w) / 80.0)


def draw_points(image: ArrayLike, points: ArrayLike, *,
                colors: ArrayLike | None = None, radius: float | None = None,
                hollow: ArrayLike | bool = False,
                alpha: ArrayLike | float = 1.0, antialias: bool = True,
                cmap: str = 'gist_rainbow') -> np.ndarray:
  """Markers at points over one image.

  Args:
    image: [H, W, 3] uint8 or float in [0, 1].
    points: [N, 2] (x, y) pixels.
    colors: [N, 3] or one [3] colour; default from `cmap`.
    radius: marker radius in pixels (default max(2, min(H, W) / 80)).
    hollow: bool or [N] bool; hollow markers are rings with an unpainted
      centre.
    alpha: float or [N] opacity in [0, 1].
    antialias: smooth edges (else hard 0/1 coverage).
    cmap: matplotlib colormap for default colours.

  Returns:
    uint8 [H, W, 3].
  """
  canvas = media_io.to_float01(check_image(image)).copy()
  h, w = canvas.shape[:2]
  pts = check_points(points, (np.shape(points)[0],), 'points')
  n = pts.shape[0]
  cols = resolve_colors(colors, n, cmap)
  radius = default_radius(h, w) if radius is None else float(radius)
  hollow = np.broadcast_to(np.asarray(hollow, bool), (n,))
  alpha = np.broadcast_to(np.asarray(alpha, np.float64), (n,))
  for i in range(n):
    paint_disc(canvas, pts[i, 0], pts[i, 1], radius, cols[i], alpha[i],
               hollow[i], max(1.0, radius / 2.0), antialias)
  return media_io.to_uint8(canvas)


def check_image(image):
  arr = np.asarray(image)
  if arr.ndim != 3 or arr.shape[-1] != 3:
    raise ValueError(f'image: expected [H, W, 3], got shape {arr.shape}')
  return arr


def draw_tracks(video: ArrayLike, tracks: ArrayLike,
                occluded: ArrayLike | None = None, *, trail: int = 8,
                colors: ArrayLike | None = None, radius: float | None = None,
                line_width: float | None = None,
                occluded_trail_alpha: float = 0.3, antialias: bool = True,
                cmap: str = 'gist_rainbow') -> np.ndarray:
  """Point tracks drawn over a video: fading trails plus one marker per frame.

  At frame t each track gets a marker at tracks[q, t]: filled when visible,
  hollow (a ring with an unpainted centre) when occluded. Its trail joins the
  positions of frames t - trail .. t, fading from opaque (newest segment) to
  1 / trail (oldest); segments touching an occluded position are drawn at
  `occluded_trail_alpha` of that.

  Args:
    video: [T, H, W, 3] uint8 or float in [0, 1].
    tracks: [Q, T, 2] (x, y) raster pixels (pixel centres at +0.5).
    occluded: [Q, T] bool (True = occluded), default all visible.
    trail: number of past frames joined by the trail (0 = markers only).
    colors: [Q, 3] uint8 or float colours (or one [3] colour); default one
      colour per track from `cmap`.
    radius: marker radius in pixels (default max(2, min(H, W) / 80)).
    line_width: trail and ring width in pixels (default max(1, radius / 2)).
    occluded_trail_alpha: opacity factor for trail segments at occluded
      positions (0 hides them).
    antialias: smooth edges.
    cmap: matplotlib colormap for default colours.

  Returns:
    uint8 [T, H, W, 3].

  Raises:
    ValueError: on mismatched shapes.
  """
  frames = media_io.to_float01(media_io.check_video(video))
  t_len, h, w, _ = frames.shape
  tr = np.asarray(tracks, dtype=np.float64)
  if tr.ndim != 3 or tr.shape[1:] != (t_len, 2):
    raise ValueError(f'tracks: expected [Q, {t_len}, 2] (x, y) pixels, got '
                     f'shape {tr.shape}')
  q_len = tr.shape[0]
  if occluded is None:
    occ = np.zeros((q_len, t_len), bool)
  else:
    occ = np.asarray(occluded, bool)
    if occ.shape != (q_len, t_len):
      raise ValueError(f'occluded: expected [{q_len}, {t_len}] bool, got '
                       f'shape {occ.shape}')
  if trail < 0:
    raise ValueError(f'trail must be >= 0, got {trail}')
  cols = resolve_colors(colors, q_len, cmap)
  radius = default_radius(h, w) if radius is None else float(radius)
  width = max(1.0, radius / 2.0) if line_width is None else float(line_width)
  finite = np.all(np.isfinite(tr), axis=-1)
  out = np.empty((t_len, h, w, 3), np.uint8)
  for t in range(t_len):
    canvas = frames[t].copy()
    for s in range(max(0, t - trail), t):
      fade = 1.0 - (t - 1 - s) / trail
      for q in range(q_len):
        if not (finite[q, s] and finite[q, s + 1]):
          continue
        a = fade * (occluded_trail_alpha if occ[q, s] or occ[q, s + 1]
                    else 1.0)
        if a > 0:
          paint_segment(canvas, tr[q, s], tr[q, s + 1], cols[q], a, width,
                   antialias)
    for q in range(q_len):
      if finite[q, t]:
        paint_disc(canvas, tr[q, t, 0], tr[q, t, 1], radius, cols[q], 1.0,
              occ[q, t], width, antialias)
    out[t] = media_io.to_uint8(canvas)
  return out


def frame_indices(t_len, num_frames):
  num = max(1, min(int(num_frames), t_len))
  return np.unique(np.round(np.linspace(0, t_len - 1, num)).astype(int))


def image_grid(rows: Sequence[Sequence[ArrayLike]], *, gap: int = 2,
               background: int = 255) -> np.ndarray:
  """Tiles equally sized [H, W, 3] images row by row with `gap`-pixel gutters.

  Args:
    rows: list of rows, each a list (or [N, H, W, 3] array) of images; rows
      may have different lengths (short rows are padded with background).
    gap: gutter width in pixels.
    background: gutter grey level (0..255).

  Returns:
    uint8 [R * H + (R - 1) * gap, C * W + (C - 1) * gap, 3].
  """
  rows = [[media_io.to_uint8(check_image(im)) for im in row] for row in rows]
  if not rows or not any(rows):
    raise ValueError('rows: need at least one image')
  h, w = next(im for row in rows for im in row).shape[:2]
  for row in rows:
    for im in row:
      if im.shape[:2] != (h, w):
        raise ValueError(f'rows: all images must be {h}x{w}, got '
                         f'{im.shape[0]}x{im.shape[1]}')
  ncols = max(len(r) for r in rows)
  grid = np.full((len(rows) * (h + gap) - gap, ncols * (w + gap) - gap, 3),
                 background, np.uint8)
  for i, row in enumerate(rows):
    for j, im in enumerate(row):
      y, x = i * (h + gap), j * (w + gap)
      grid[y:y + h, x:x + w] = im
  return grid


def track_strip(video: ArrayLike, tracks: ArrayLike,
                occluded: ArrayLike | None = None, *, num_frames: int = 6,
                gap: int = 2, **draw_kwargs) -> np.ndarray:
  """A row of `num_frames` evenly spaced frames of `draw_tracks` output.

  Args:
    video, tracks, occluded: as in `draw_tracks`.
    num_frames: frames in the strip (first and last always included).
    gap: white gutter between frames, pixels.
    **draw_kwargs: passed to `draw_tracks` (trail, colors, radius, ...).

  Returns:
    uint8 [H, n * W + (n - 1) * gap, 3] (save it with `save_png`).
  """
  drawn = draw_tracks(video, tracks, occluded, **draw_kwargs)
  return image_grid([list(drawn[frame_indices(len(drawn), num_frames)])],
                    gap=gap)
