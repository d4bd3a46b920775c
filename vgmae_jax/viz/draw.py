"""Raster drawing: antialiased primitives, points, tracks, grids (Pillow).

Shapes are drawn by Pillow (`PIL.ImageDraw`), colours come from matplotlib
colormaps, compositing is numpy. JAX arrays are accepted and
converted with `np.asarray`. Images are [H, W, 3] (or [H, W], [H, W, 4]) and
videos [T, H, W, 3], either uint8 in [0, 255] or float in [0, 1]; outputs
are uint8. Points are (x, y) raster pixels, pixel (row i, col j) having its
centre at (j + 0.5, i + 0.5) (docs/conventions.md).

`paint_disc` / `paint_segment` blend antialiased shapes into a float
[H, W, 3] canvas in place: a `Pen` draws them with PIL on a greyscale mask
`SUPERSAMPLE` times finer than the pixels, box-filtered back to a coverage per
pixel; they clip to the frame and skip non-finite points.
`draw_points`, `draw_tracks`, `track_strip` and `image_grid` build on them.
Conversion and files: `viz.media_io`.
"""
from typing import Any, Sequence

import matplotlib
import numpy as np
from PIL import Image
from PIL import ImageDraw

from vgmae_jax.viz import media_io

ArrayLike = Any


SUPERSAMPLE = 8  # PIL draws antialiased shapes at 8 x 8 samples a pixel.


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


class Pen:
  """PIL's `ImageDraw` over one `pixel_box`, taking raster coordinates.

  Shapes are drawn in white on a greyscale ('L') mask `SUPERSAMPLE` times
  finer than the box's pixels; `coverage()` box-filters it back to the
  fraction of each pixel covered (`Image.reduce`), or, without antialias,
  to 0 / 1 by whether half the pixel is covered.
  """

  def __init__(self, box, antialias: bool = True):
    self.box = box
    self.antialias = antialias
    y0, y1, x0, x1 = box
    self._image = Image.new('L', ((x1 - x0) * SUPERSAMPLE,
                                  (y1 - y0) * SUPERSAMPLE), 0)
    self.draw = ImageDraw.Draw(self._image)

  def xy(self, x, y) -> tuple[float, float]:
    """PIL coordinates (integers at mask pixel centres) of raster (x, y)."""
    return ((float(x) - self.box[2]) * SUPERSAMPLE - 0.5,
            (float(y) - self.box[0]) * SUPERSAMPLE - 0.5)

  def circle(self, x, y, radius, fill: int = 255):
    """A disc of grey level `fill` (255 draws, 0 erases)."""
    cx, cy = self.xy(x, y)
    r = float(radius) * SUPERSAMPLE
    # PIL's ellipse box is inclusive: the first and last pixels covered.
    left, top = round(cx - r + 0.5), round(cy - r + 0.5)
    right, bottom = round(cx + r - 0.5), round(cy + r - 0.5)
    if right >= left and bottom >= top:
      self.draw.ellipse((left, top, right, bottom), fill=fill)

  def polyline(self, points, width: float, closed: bool = False):
    """Joined segments `width` pixels wide with round joins and ends."""
    points = [tuple(p) for p in points] + ([tuple(points[0])] if closed
                                           else [])
    self.draw.line([self.xy(x, y) for x, y in points], fill=255,
                   width=max(1, round(width * SUPERSAMPLE)))
    for x, y in points:
      self.circle(x, y, 0.5 * width)

  def coverage(self) -> np.ndarray:
    """[h, w] float32 coverage of each box pixel, in [0, 1]."""
    cover = np.asarray(self._image.reduce(SUPERSAMPLE), np.float32) / 255.0
    if not self.antialias:
      cover = (cover >= 0.5).astype(np.float32)
    return cover


def paint_disc(canvas, x, y, radius, color, alpha=1.0, hollow=False,
               thickness=1.0, antialias=True):
  """Filled disc, or ring of width `thickness` when hollow, at (x, y).

  Drawn by PIL (`Pen.circle`); antialiased coverage is within 0.12 of the
  disc's exact area in each pixel (tests/test_viz.py).
  """
  pad = radius + thickness + 1.0
  box = pixel_box(canvas, x - pad, x + pad, y - pad, y + pad)
  if box is None:
    return
  pen = Pen(box, antialias)
  if hollow:  # the disc out to radius + thickness / 2 less the inner one
    pen.circle(x, y, radius + 0.5 * thickness)
    pen.circle(x, y, radius - 0.5 * thickness, fill=0)
  else:
    pen.circle(x, y, radius)
  blend(canvas, box, pen.coverage(), color, alpha)


def paint_segment(canvas, p0, p1, color, alpha=1.0, width=1.0,
                  antialias=True):
  """Line segment from p0 to p1 ((x, y) pixels) of the given width.

  Drawn by PIL (`Pen.polyline`: a line with round ends); antialiased
  coverage is within 0.3 of the exact area in each pixel (tests/test_viz.py).
  """
  half = 0.5 * width
  pad = half + 1.0
  box = pixel_box(canvas, min(p0[0], p1[0]) - pad, max(p0[0], p1[0]) + pad,
                  min(p0[1], p1[1]) - pad, max(p0[1], p1[1]) + pad)
  if box is None:
    return
  pen = Pen(box, antialias)
  pen.polyline([p0, p1], width)
  blend(canvas, box, pen.coverage(), color, alpha)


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
