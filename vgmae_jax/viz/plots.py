"""Figures that explain themselves: labelled rows, frame numbers, colour bars.

Built with matplotlib's object-oriented API (`Figure` + the Agg canvas), so
drawing never switches the process's backend. Every function returns the
figure as uint8 [H, W, 3] (save it with `media_io.save_png`).

  `labelled_grid`          rows of equally sized images with row labels,
                           column labels, a title and an optional colour bar.
  `reconstruction_figure`  input / masked input / render / |error| rows with
                           frame numbers and the error's colour bar.
  `track_overlay_figure`   ground truth vs prediction rows, frame numbers and
                           the metric in the title.
  `plot_training_curves`   loss and PSNR against step (training_curve.png).
"""
from typing import Any, Mapping, Sequence

from matplotlib import cm
from matplotlib import colors as mcolors
from matplotlib import figure
from matplotlib.backends import backend_agg
import numpy as np

from vgmae_jax.viz import media_io
from vgmae_jax.viz import model_pictures

ArrayLike = Any
ERROR_CMAP = 'inferno'  # `model_pictures.error_map`'s default


def labelled_grid(rows: Sequence[Sequence[ArrayLike]], *,
                  row_labels: Sequence[str],
                  col_labels: Sequence[str] | None = None,
                  title: str | None = None,
                  colorbar: tuple[str, float, str] | None = None,
                  cell_inches: float = 1.2, dpi: int = 100) -> np.ndarray:
  """Images in a grid with their labels.

  Args:
    rows: R rows of C images each, [H, W, 3] uint8 or float in [0, 1].
    row_labels: R labels, written left of each row.
    col_labels: optional C labels, written above the first row.
    title: optional figure title.
    colorbar: optional (cmap, vmax, label): a colour bar from 0 to vmax.
    cell_inches: the width of one image in inches.
    dpi: pixels per inch.

  Returns:
    uint8 [H', W', 3] the rendered figure.

  Raises:
    ValueError: ragged rows or labels that do not match.
  """
  rows = [[media_io.to_uint8(im) for im in row] for row in rows]
  ncols = len(rows[0]) if rows else 0
  if not rows or not ncols or any(len(r) != ncols for r in rows):
    raise ValueError(f'rows: expected R >= 1 rows of the same C >= 1 '
                     f'images, got lengths {[len(r) for r in rows]}')
  if len(row_labels) != len(rows):
    raise ValueError(f'row_labels: expected {len(rows)}, got '
                     f'{len(row_labels)}')
  if col_labels is not None and len(col_labels) != ncols:
    raise ValueError(f'col_labels: expected {ncols}, got {len(col_labels)}')
  h, w = rows[0][0].shape[:2]
  cell_h = cell_inches * h / w
  extra_w = 0.6 if colorbar else 0.0
  fig = figure.Figure(figsize=(1.1 + ncols * cell_inches + extra_w,
                               0.5 + (0.3 if title else 0.0)
                               + len(rows) * (cell_h + 0.1)), dpi=dpi)
  backend_agg.FigureCanvasAgg(fig)
  axes = fig.subplots(len(rows), ncols, squeeze=False)
  for i, row in enumerate(rows):
    for j, im in enumerate(row):
      ax = axes[i][j]
      ax.imshow(im, interpolation='nearest')
      ax.set_xticks([])
      ax.set_yticks([])
      if j == 0:
        ax.set_ylabel(row_labels[i], fontsize=9)
      if i == 0 and col_labels is not None:
        ax.set_title(col_labels[j], fontsize=8)
  if title:
    fig.suptitle(title, fontsize=10)
  if colorbar:
    cmap, vmax, label = colorbar
    mappable = cm.ScalarMappable(norm=mcolors.Normalize(0.0, vmax),
                                 cmap=cmap)
    bar = fig.colorbar(mappable, ax=[ax for r in axes for ax in r],
                       fraction=0.03, pad=0.02)
    bar.set_label(label, fontsize=8)
    bar.ax.tick_params(labelsize=7)
  fig.canvas.draw()
  return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def reconstruction_figure(inputs: ArrayLike, renders: ArrayLike, *,
                          masked: ArrayLike | None = None,
                          num_frames: int = 8,
                          error_vmax: float | None = None,
                          title: str | None = None) -> np.ndarray:
  """Input, masked input (if given), render and |error| rows, labelled.

  Columns are evenly spaced frames (first and last included), headed by
  their frame numbers; the error row's colour bar gives the mean absolute
  RGB error on a 0..1 scale.

  Args:
    inputs: [T, H, W, 3] uint8 or float in [0, 1].
    renders: [T, H, W, 3], same shape.
    masked: optional [T, H, W, 3] masked input (`model_pictures.mask_video`).
    num_frames: columns.
    error_vmax: error shown as the brightest colour (default: the largest
      error in the shown frames).
    title: optional figure title.

  Returns:
    uint8 [H', W', 3].

  Raises:
    ValueError: mismatched shapes.
  """
  rows, labels, idx, vmax = model_pictures.reconstruction_rows(
      inputs, renders, masked=masked, num_frames=num_frames,
      error_vmax=error_vmax)
  return labelled_grid(rows, row_labels=labels,
                       col_labels=[f'frame {t}' for t in idx], title=title,
                       colorbar=(ERROR_CMAP, vmax, 'mean |RGB error|'))


def track_overlay_figure(gt_frames: ArrayLike, pred_frames: ArrayLike,
                         frame_numbers: Sequence[int], *,
                         title: str | None = None) -> np.ndarray:
  """Ground truth (top row) against prediction (bottom row), labelled.

  Args:
    gt_frames: [F, H, W, 3] frames with the ground-truth tracks drawn.
    pred_frames: [F, H, W, 3] the same frames with the predicted tracks.
    frame_numbers: F frame indices, shown above the columns.
    title: figure title (e.g. the video, the tracker and its AJ).

  Returns:
    uint8 [H', W', 3].
  """
  return labelled_grid([list(gt_frames), list(pred_frames)],
                       row_labels=['ground truth', 'prediction'],
                       col_labels=[f'frame {t}' for t in frame_numbers],
                       title=title)


def _series(rows, key):
  pts = [(r['step'], float(r[key])) for r in rows
         if key in r and 'step' in r and r[key] is not None]
  return np.array(pts, np.float64).reshape(-1, 2)


def plot_training_curves(rows: Sequence[Mapping[str, Any]],
                         out_png: Any = None, *,
                         title: str | None = None) -> np.ndarray:
  """Loss and PSNR against step, with eval rows and the PSNR floor.

  Keys are matched by name: a key (after any 'train/' or 'eval/...' prefix)
  containing 'loss' goes to the loss panel (log scale), one containing 'psnr'
  to the PSNR panel; keys containing 'psnr_floor' (PSNR of predicting the
  mean colour) are drawn dashed. Rows whose keys start with 'eval/' are drawn
  with markers. Rows need a 'step' key.

  Args:
    rows: the metric rows (one dict per logging step), e.g.
      `train.metric_writers.read_jsonl(path)` of a run's metrics.jsonl.
    out_png: optional output PNG path.
    title: optional figure title.

  Returns:
    The figure as uint8 [H, W, 3] (show it with `show_images`).
  """
  rows = [dict(r) for r in rows]
  keys = sorted({k for r in rows for k, v in r.items()
                 if k != 'step' and isinstance(v, (int, float))})
  fig = figure.Figure(figsize=(10, 3.6), dpi=100)
  backend_agg.FigureCanvasAgg(fig)
  ax_loss, ax_psnr = fig.subplots(1, 2)
  for key in keys:
    leaf = key.split('/')[-1]
    is_eval = key.startswith('eval')
    if 'loss' in leaf:
      ax = ax_loss
    elif 'psnr' in leaf:
      ax = ax_psnr
    else:
      continue
    pts = _series(rows, key)
    if not len(pts):
      continue
    style = dict(label=key, lw=1.2)
    if 'floor' in leaf:
      style.update(ls='--', color='gray')
    if is_eval:
      style.update(marker='o', ms=4)
    ax.plot(pts[:, 0], pts[:, 1], **style)
  for ax, name in ((ax_loss, 'loss'), (ax_psnr, 'PSNR (dB)')):
    ax.set_xlabel('step')
    ax.set_ylabel(name)
    ax.grid(alpha=0.3)
    if ax.lines:
      ax.legend(fontsize=7)
  if ax_loss.lines and all(np.all(l.get_ydata() > 0) for l in ax_loss.lines):
    ax_loss.set_yscale('log')
  if title:
    fig.suptitle(title)
  fig.tight_layout()
  fig.canvas.draw()
  image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
  if out_png is not None:
    media_io.save_png(image, out_png)
  return image
