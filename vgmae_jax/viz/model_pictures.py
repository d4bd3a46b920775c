"""Pictures of what the model produces: renders, masks, Gaussians, flow.

Reconstructions next to their inputs (`reconstruction_rows`,
`renders_vs_inputs`, `error_map`, `mask_video`, `video_grid`, `upscale`),
Gaussian ellipses and centre trajectories over frames, and flow fields as
colours (`flow_to_rgb`, `flow_legend`). Used by the notebooks, the trainer
(reconstruction.png) and the evaluator. Shapes are drawn by Pillow through
`viz.draw` (no cv2, no JAX); matplotlib for colormaps.

Conventions (docs/conventions.md):
  * Images [H, W, 3] / videos [T, H, W, 3]: uint8 in [0, 255] or float in
    [0, 1]. Every function returns uint8.
  * Points and tracks are (x, y) raster pixels: pixel (row i, col j) has its
    centre at (x, y) = (j + 0.5, i + 0.5). Tracks are [Q, T, 2], occlusion
    [Q, T] bool (True = occluded). Points outside the frame are clipped
    (partly visible markers/segments are drawn, the rest is skipped);
    non-finite points are skipped.
  * Colours: [N, 3] uint8 or float in [0, 1]; default one colour per
    track/Gaussian from a matplotlib colormap.

Conversion and files are `viz.media_io`'s, raster primitives, track
overlays and grids `viz.draw`'s, matplotlib figures `viz.plots`'.
"""
from typing import Any, Sequence

import matplotlib
import numpy as np

from vgmae_jax.viz import draw
from vgmae_jax.viz import media_io

ArrayLike = Any



def upscale(images: ArrayLike, factor: int) -> np.ndarray:
  """Nearest-neighbour upscaling of [..., H, W, 3] images by an int factor.

  Raster coordinates scale exactly: (x, y) in the input is (x, y) * factor in
  the output (pixel centres (j + 0.5) map to block centres), and covariances
  scale by factor^2. Use it to draw markers/ellipses over tiny frames.

  Returns:
    uint8 [..., H * factor, W * factor, 3].
  """
  factor = int(factor)
  if factor < 1:
    raise ValueError(f'factor must be an int >= 1, got {factor}')
  arr = media_io.to_uint8(images)
  if arr.ndim < 3 or arr.shape[-1] != 3:
    raise ValueError(f'images: expected [..., H, W, 3], got shape {arr.shape}')
  return arr.repeat(factor, axis=-3).repeat(factor, axis=-2)


def video_grid(rows: Sequence[Sequence[ArrayLike]], *, gap: int = 2,
               background: int = 255) -> np.ndarray:
  """`image_grid` frame by frame: rows of [T, H, W, 3] videos -> one video.

  All videos need the same T, H and W. Returns uint8 [T, H', W', 3].
  """
  rows = [[media_io.check_video(v, 'rows') for v in row] for row in rows]
  lengths = {len(v) for row in rows for v in row}
  if len(lengths) != 1:
    raise ValueError(f'rows: all videos need the same length, got {lengths}')
  return np.stack([
      draw.image_grid([[v[t] for v in row] for row in rows], gap=gap,
                      background=background)
      for t in range(lengths.pop())])


def error_map(a: ArrayLike, b: ArrayLike, *, vmax: float | None = None,
              cmap: str = 'inferno') -> np.ndarray:
  """Mean absolute RGB error |a - b| (0..1 scale) through a colormap.

  Args:
    a, b: [..., H, W, 3] uint8 or float in [0, 1], same shape.
    vmax: error mapped to the top colour (default: the maximum error).
    cmap: matplotlib colormap.

  Returns:
    uint8 [..., H, W, 3].
  """
  fa, fb = media_io.to_float01(a), media_io.to_float01(b)
  if fa.shape != fb.shape:
    raise ValueError(f'error_map: shapes differ, {fa.shape} vs {fb.shape}')
  err = np.abs(fa - fb).mean(axis=-1)
  vmax = max(float(err.max()) if vmax is None else float(vmax), 1e-6)
  rgb = np.asarray(matplotlib.colormaps[cmap](np.clip(err / vmax, 0, 1)))
  return media_io.to_uint8(rgb[..., :3])


def reconstruction_rows(inputs: ArrayLike, renders: ArrayLike, *,
                        masked: ArrayLike | None = None, num_frames: int = 8,
                        error_vmax: float | None = None
                        ) -> tuple[list[list[np.ndarray]], list[str],
                                   np.ndarray, float]:
  """The rows of `renders_vs_inputs` with their names and frames.

  Args: as `renders_vs_inputs`.

  Returns:
    (rows, labels, frame indices [n], vmax): rows of n frames each named by
    labels ('input', 'masked input' if given, 'render', '|error|'); vmax is
    the error shown as the brightest colour.

  Raises:
    ValueError: mismatched shapes.
  """
  inputs = media_io.check_video(inputs, 'inputs')
  renders = media_io.check_video(renders, 'renders')
  if renders.shape != inputs.shape:
    raise ValueError(f'renders: expected shape {inputs.shape} like inputs, '
                     f'got {renders.shape}')
  idx = draw.frame_indices(len(inputs), num_frames)
  err = np.abs(media_io.to_float01(inputs[idx])
               - media_io.to_float01(renders[idx])).mean(-1)
  vmax = max(float(err.max()) if error_vmax is None else float(error_vmax),
             1e-6)
  rows, labels = [list(inputs[idx])], ['input']
  if masked is not None:
    masked = media_io.check_video(masked, 'masked')
    if masked.shape != inputs.shape:
      raise ValueError(f'masked: expected shape {inputs.shape}, got '
                       f'{masked.shape}')
    rows.append(list(masked[idx]))
    labels.append('masked input')
  rows += [list(renders[idx]),
           list(error_map(inputs[idx], renders[idx], vmax=vmax))]
  return rows, labels + ['render', '|error|'], idx, vmax


def renders_vs_inputs(inputs: ArrayLike, renders: ArrayLike, *,
                      masked: ArrayLike | None = None, num_frames: int = 8,
                      error_vmax: float | None = None,
                      gap: int = 2) -> np.ndarray:
  """Grid of frames: input, masked input (if given), render, |error| rows.

  Unlabelled; `viz.plots.reconstruction_figure` draws the same rows with
  row labels, frame numbers and the error's colour bar.

  Args:
    inputs: [T, H, W, 3] uint8 or float in [0, 1].
    renders: [T, H, W, 3], same shape.
    masked: optional [T, H, W, 3] masked input (see `mask_video`).
    num_frames: evenly spaced columns (first and last frame included).
    error_vmax: mean-abs-RGB error (0..1) shown as the brightest colour;
      default the largest error in the shown frames. Fix it to compare runs.
    gap: white gutter in pixels.

  Returns:
    uint8 [R * H + (R - 1) * gap, n * W + (n - 1) * gap, 3], R = 3 or 4.
  """
  rows, _, _, _ = reconstruction_rows(inputs, renders, masked=masked,
                                      num_frames=num_frames,
                                      error_vmax=error_vmax)
  return draw.image_grid(rows, gap=gap)


def mask_video(video: ArrayLike, mask: ArrayLike, *,
               grid: Sequence[int] | None = None,
               fill: ArrayLike = (0.5, 0.5, 0.5)) -> np.ndarray:
  """Paints hidden tokens of a tubelet/patch mask over a video.

  Args:
    video: [T, H, W, 3] uint8 or float in [0, 1].
    mask: bool, True = masked (hidden), either [t, h, w] over the token grid
      or flat [t * h * w] (row-major t, then h, then w) with `grid` given.
      Each token covers (T / t) x (H / h) x (W / w) pixels.
    grid: (t, h, w) token grid for a flat mask.
    fill: [3] colour for hidden tokens, float in [0, 1] or uint8.

  Returns:
    uint8 [T, H, W, 3].
  """
  frames = media_io.check_video(video)
  m = np.asarray(mask, bool)
  if grid is not None:
    grid = tuple(int(g) for g in grid)
    if len(grid) != 3 or m.size != int(np.prod(grid)):
      raise ValueError(f'mask: {m.size} entries do not fit grid {grid}')
    m = m.reshape(grid)
  if m.ndim != 3:
    raise ValueError(f'mask: expected [t, h, w] or flat with grid=, got shape '
                     f'{m.shape}')
  reps = [s // g if g and s % g == 0 else 0
          for s, g in zip(frames.shape[:3], m.shape)]
  if 0 in reps:
    raise ValueError(f'mask: grid {m.shape} must divide video (T, H, W) = '
                     f'{frames.shape[:3]}')
  full = m.repeat(reps[0], 0).repeat(reps[1], 1).repeat(reps[2], 2)
  fill = media_io.to_uint8(np.asarray(fill).reshape(3), name='fill')
  return np.where(full[..., None], fill, frames)


# ----------------------------------------------------------- Gaussians


def ellipse_points(mean: np.ndarray, cov: np.ndarray,
                   n_sigma: float) -> np.ndarray:
  """[K, 2] points around {x: (x - m)^T cov^-1 (x - m) = n_sigma^2}.

  About two points per pixel of perimeter (at least 16), for PIL to join.

  Raises:
    np.linalg.LinAlgError: when `cov` is not positive definite.
  """
  chol = np.linalg.cholesky(cov)
  perimeter = 2 * np.pi * n_sigma * np.sqrt(np.linalg.eigvalsh(cov)[-1])
  k = int(np.clip(np.ceil(2 * perimeter), 16, 4096))
  angle = np.arange(k) * (2 * np.pi / k)
  circle = np.stack([np.cos(angle), np.sin(angle)], axis=-1)
  return mean + n_sigma * circle @ chol.T


def draw_gaussian_ellipses(frame: ArrayLike, means2d: ArrayLike,
                           cov2d: ArrayLike, *,
                           colors: ArrayLike | None = None,
                           opacities: ArrayLike | None = None,
                           n_sigma: float = 2.0, line_width: float = 1.0,
                           fill_alpha: float = 0.0, antialias: bool = True,
                           cmap: str = 'gist_rainbow') -> np.ndarray:
  """Outlines each 2-D Gaussian's n-sigma ellipse over a frame.

  The outline is the set x with (x - m)^T cov^-1 (x - m) = n_sigma^2 as a
  closed polyline (`ellipse_points`) PIL draws `line_width` pixels wide
  (`draw.Pen`), the fill its polygon.

  Args:
    frame: [H, W, 3] uint8 or float in [0, 1].
    means2d: [N, 2] projected centres, (x, y) pixels.
    cov2d: [N, 2, 2] image-plane covariances in pixels^2 (symmetric PSD),
      or [N, 3] as (xx, xy, yy) like `render.project_gaussians()['cov2d']`.
    colors: [N, 3] (or [3]) colours; default from `cmap`.
    opacities: [N] in [0, 1], multiply each outline's alpha (default 1).
    n_sigma: ellipse radius in standard deviations.
    line_width: outline width in pixels.
    fill_alpha: opacity (times `opacities`) of a fill inside the ellipse.
    antialias: smooth edges.
    cmap: matplotlib colormap for default colours.

  Returns:
    uint8 [H, W, 3].
  """
  canvas = media_io.to_float01(draw.check_image(frame)).copy()
  n = np.shape(means2d)[0] if np.ndim(means2d) else 0
  means = draw.check_points(means2d, (n,), 'means2d')
  cov = np.asarray(cov2d, np.float64)
  if cov.shape == (n, 3):  # (xx, xy, yy), as `render.project_gaussians`.
    cov = np.stack([cov[:, :2], cov[:, 1:]], axis=1)
  if cov.shape != (n, 2, 2):
    raise ValueError(f'cov2d: expected [{n}, 2, 2] or [{n}, 3] (xx, xy, yy) '
                     f'pixels^2, got shape {cov.shape}')
  cols = draw.resolve_colors(colors, n, cmap)
  alpha = (np.ones(n) if opacities is None
           else np.clip(np.asarray(opacities, np.float64).reshape(n), 0, 1))
  half = 0.5 * line_width
  for i in range(n):
    c = 0.5 * (cov[i] + cov[i].T) + 1e-6 * np.eye(2)
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(means[i]))):
      continue
    ext = n_sigma * np.sqrt(np.maximum(np.diag(c), 0.0)) + half + 1.0
    mx, my = means[i]
    box = draw.pixel_box(canvas, mx - ext[0], mx + ext[0],
                         my - ext[1], my + ext[1])
    if box is None:
      continue
    try:
      outline = ellipse_points(means[i], c, n_sigma)
    except np.linalg.LinAlgError:
      continue
    if fill_alpha > 0:
      pen = draw.Pen(box, antialias)
      pen.draw.polygon([pen.xy(x, y) for x, y in outline], fill=255)
      draw.blend(canvas, box, pen.coverage(), cols[i], fill_alpha * alpha[i])
    pen = draw.Pen(box, antialias)
    pen.polyline(outline, line_width, closed=True)
    draw.blend(canvas, box, pen.coverage(), cols[i], alpha[i])
  return media_io.to_uint8(canvas)


def gaussian_trajectories(frame: ArrayLike, centres: ArrayLike, *,
                          colors: ArrayLike | None = None,
                          opacities: ArrayLike | None = None,
                          visible: ArrayLike | None = None,
                          line_width: float = 1.0,
                          radius: float | None = None, fade: bool = True,
                          antialias: bool = True,
                          cmap: str = 'gist_rainbow') -> np.ndarray:
  """Draws each Gaussian centre's path over all frames on one frame.

  Args:
    frame: [H, W, 3] background image (e.g. the last input frame).
    centres: [T, N, 2] projected centres per frame, (x, y) pixels.
    colors: [N, 3] (or [3]) colours; default from `cmap`.
    opacities: [N] in [0, 1], scale each path's alpha (e.g. Gaussian opacity).
    visible: optional [T, N] bool; segments touching an invisible frame are
      skipped (e.g. centres behind the camera).
    line_width: path width in pixels.
    radius: marker radius at the last frame's position (0 = none; default
      max(1.5, min(H, W) / 100)).
    fade: older segments fade towards 1 / (T - 1) opacity.
    antialias: smooth edges.
    cmap: matplotlib colormap for default colours.

  Returns:
    uint8 [H, W, 3].
  """
  canvas = media_io.to_float01(draw.check_image(frame)).copy()
  h, w = canvas.shape[:2]
  c = np.asarray(centres, np.float64)
  if c.ndim != 3 or c.shape[-1] != 2:
    raise ValueError(f'centres: expected [T, N, 2] (x, y) pixels, got shape '
                     f'{c.shape}')
  t_len, n, _ = c.shape
  cols = draw.resolve_colors(colors, n, cmap)
  alpha = (np.ones(n) if opacities is None
           else np.clip(np.asarray(opacities, np.float64).reshape(n), 0, 1))
  vis = np.all(np.isfinite(c), axis=-1)
  if visible is not None:
    v = np.asarray(visible, bool)
    if v.shape != (t_len, n):
      raise ValueError(f'visible: expected [{t_len}, {n}], got {v.shape}')
    vis &= v
  radius = max(1.5, min(h, w) / 100.0) if radius is None else float(radius)
  for s in range(t_len - 1):
    f = (s + 1) / (t_len - 1) if fade else 1.0
    for i in range(n):
      if vis[s, i] and vis[s + 1, i] and alpha[i] > 0:
        draw.paint_segment(canvas, c[s, i], c[s + 1, i], cols[i],
                           f * alpha[i], line_width, antialias)
  if radius > 0:
    for i in range(n):
      if vis[-1, i] and alpha[i] > 0:
        draw.paint_disc(canvas, c[-1, i, 0], c[-1, i, 1], radius,
                        cols[i], alpha[i], antialias=antialias)
  return media_io.to_uint8(canvas)


# ---------------------------------------------------------------- flow


def _color_wheel() -> np.ndarray:
  """[55, 3] hue wheel of Baker et al. (Middlebury flow), values 0..1.

  Not HSV (the segments are uneven, so `matplotlib.colors.hsv_to_rgb` would
  give other colours) and not in matplotlib; the one package with it,
  flow_vis, has had a single release (2020). tests/test_viz.py checks
  `flow_to_rgb` against a transcription of Baker et al.'s colorcode.cpp to
  2 uint8 levels.
  """
  # Segment lengths: red-yellow, yellow-green, green-cyan, cyan-blue,
  # blue-magenta, magenta-red (more entries where hue perception changes).
  # (length, channel that ramps up if it is 0, else down).
  segments = [(15, 1), (6, 0), (4, 2), (11, 1), (13, 0), (6, 2)]
  rows, base = [], np.array([1.0, 0.0, 0.0])
  for length, channel in segments:
    ramp = np.arange(length) / length
    block = np.repeat(base[None], length, axis=0)
    rising = base[channel] == 0.0
    block[:, channel] = ramp if rising else 1.0 - ramp
    rows.append(block)
    base = block[-1].copy()
    base[channel] = 1.0 if rising else 0.0
  return np.concatenate(rows, axis=0)


def flow_to_rgb(flow: ArrayLike, *,
                max_flow: float | None = None) -> np.ndarray:
  """Optical flow as colours on the standard (Middlebury) colour wheel.

  Hue encodes direction and saturation the magnitude: zero flow is white,
  flow of magnitude >= `max_flow` is fully saturated (values beyond it are
  darkened by 25%). With image axes (x right, y down): right is red, down
  yellow, left cyan-blue and up violet.

  Args:
    flow: [H, W, 2] (dx, dy) displacement in pixels; non-finite -> white.
    max_flow: magnitude mapped to full saturation (default: the largest
      finite magnitude in `flow`).

  Returns:
    uint8 [H, W, 3].
  """
  f = np.asarray(flow, np.float64)
  if f.ndim != 3 or f.shape[-1] != 2:
    raise ValueError(f'flow: expected [H, W, 2] (dx, dy), got shape {f.shape}')
  f = np.where(np.isfinite(f), f, 0.0)
  u, v = f[..., 0], f[..., 1]
  mag = np.hypot(u, v)
  if max_flow is None:
    max_flow = float(mag.max()) if mag.size else 1.0
  rad = mag / max(float(max_flow), 1e-9)
  wheel = _color_wheel()
  ncols = len(wheel)
  angle = np.arctan2(-v, -u) / np.pi            # (-1, 1]; 1 = pointing right.
  fk = (angle + 1.0) / 2.0 * (ncols - 1)
  k0 = np.floor(fk).astype(int) % ncols
  k1 = (k0 + 1) % ncols
  frac = (fk - np.floor(fk))[..., None]
  col = (1 - frac) * wheel[k0] + frac * wheel[k1]
  r = rad[..., None]
  col = np.where(r <= 1, 1 - r * (1 - col), col * 0.75)
  return media_io.to_uint8(col)


def flow_legend(size: int = 64) -> np.ndarray:
  """The `flow_to_rgb` colour wheel: uint8 [size, size, 3].

  Each pixel shows the colour of a flow pointing from the image centre to
  that pixel (x right, y down), saturated at the inscribed circle.
  """
  c = (np.arange(size) + 0.5) - size / 2.0
  flow = np.stack(np.meshgrid(c, c), axis=-1)  # (dx, dy) from the centre.
  return flow_to_rgb(flow, max_flow=size / 2.0)


# -------------------------------------------------------------- curves


