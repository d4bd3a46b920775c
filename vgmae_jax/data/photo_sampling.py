"""Sampling a photograph at sub-pixel positions (numpy), for `photo_scenes`.

Raster convention: pixel (i, j) of an image has its centre at (u, v) =
(j + 0.5, i + 0.5); positions outside the image are clamped to its edge.
A mip pyramid (`build_pyramid`, level k a 2^k x coarser box filter) is
sampled trilinearly (`sample_trilinear`): bilinear within the two levels
around the warp's footprint, blended linearly, so a photo seen from far
(many photo pixels per output pixel) is antialiased.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

PYRAMID_LEVELS = 7


def build_pyramid(image: np.ndarray) -> tuple[np.ndarray, ...]:
  """Mip pyramid of float32 [h, w, 3]: level k is 2^k x coarser (box)."""
  level = image
  levels = [level]
  for _ in range(PYRAMID_LEVELS - 1):
    h, w = level.shape[0] // 2 * 2, level.shape[1] // 2 * 2
    if h < 2 or w < 2:
      break
    level = level[:h, :w].reshape(h // 2, 2, w // 2, 2, 3).mean((1, 3))
    levels.append(level)
  return tuple(levels)


def bilinear(image: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
  """Samples image [h, w, 3] at raster coords (px, py) (clamped to edges)."""
  h, w = image.shape[:2]
  x = np.clip(np.asarray(px, np.float32) - 0.5, 0., w - 1.)
  y = np.clip(np.asarray(py, np.float32) - 0.5, 0., h - 1.)
  x0 = np.minimum(np.floor(x).astype(np.int32), w - 2 if w > 1 else 0)
  y0 = np.minimum(np.floor(y).astype(np.int32), h - 2 if h > 1 else 0)
  fx = (x - x0)[..., None]
  fy = (y - y0)[..., None]
  x1 = np.minimum(x0 + 1, w - 1)
  y1 = np.minimum(y0 + 1, h - 1)
  top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
  bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
  return top * (1 - fy) + bottom * fy


def sample_trilinear(pyramid: Sequence[np.ndarray], px: np.ndarray,
                     py: np.ndarray, footprint: float) -> np.ndarray:
  """Trilinear mip sample at level-0 raster coords (px, py).

  Args:
    pyramid: `build_pyramid` levels.
    px, py: level-0 raster coordinates, any matching shapes [...].
    footprint: photo pixels per output pixel (one scalar for the warp).

  Returns:
    float32 [..., 3].
  """
  lod = float(np.clip(np.log2(max(footprint, 1e-6)), 0.,
                      len(pyramid) - 1.))
  lo = int(np.floor(lod))
  hi = min(lo + 1, len(pyramid) - 1)
  frac = lod - lo

  def at(k):
    return bilinear(pyramid[k], px / 2.**k, py / 2.**k)

  out = at(lo)
  if frac > 1e-6 and hi != lo:
    out = out * (1. - frac) + at(hi) * frac
  return out
