"""Textures of the synthetic scenes (`vgmae_jax.data.synthetic`), numpy.

A texture is a dict of parameters (`sample_texture`) and a function of
object-local coordinates only (`texture_colour`), so a material point keeps
its colour in every frame: 'stripes' and 'checkers' (two colours), 'noise'
(periodic smooth value noise, `value_noise`; two octaves for backgrounds)
and 'gradient' (a linear blend between two colours).
"""
from __future__ import annotations

from typing import Any

import numpy as np

TEXTURES = ('stripes', 'checkers', 'noise', 'gradient')
NOISE_LATTICE = 8  # value-noise lattice period (cells)


def sample_texture(rng: np.random.Generator, kind: str, scale: float,
                   muted: bool = False) -> dict[str, Any]:
  """Samples texture parameters; `scale` = texture cells per local unit.

  `muted` (backgrounds) gives lower-contrast colours around a random base.
  """
  lattice_shape = (2, NOISE_LATTICE, NOISE_LATTICE, 3)
  if muted:
    base = rng.uniform(0.2, 0.8, size=3)
    colours = np.clip(base + rng.uniform(-0.3, 0.3, size=(2, 3)), 0, 1)
    lattice = np.clip(base + rng.uniform(-0.3, 0.3, size=lattice_shape), 0, 1)
  else:
    colours = rng.uniform(0.0, 1.0, size=(2, 3))
    lattice = rng.uniform(0.0, 1.0, size=lattice_shape)
  # Keep the two colours apart so that the pattern is visible.
  if np.abs(colours[0] - colours[1]).max() < 0.25:
    colours[1] = np.where(colours[0] > 0.5, colours[0] - 0.3, colours[0] + 0.3)
  angle = rng.uniform(0, np.pi)
  return {
      'kind': kind,
      'colours': colours.astype(np.float32),
      'direction': np.array([np.cos(angle), np.sin(angle)]),
      'freq': scale * rng.uniform(0.7, 1.4),
      'offset': rng.uniform(0, NOISE_LATTICE, size=2),
      'lattice': lattice[0].astype(np.float32),
      'lattice2': lattice[1].astype(np.float32),
      'octaves': 2 if muted else 1,
  }


def value_noise(lattice: np.ndarray, qx: np.ndarray, qy: np.ndarray):
  """Periodic smooth (smoothstep-bilinear) value noise; returns [..., 3].

  Args:
    lattice: float32 [G, G, 3] values at the integer lattice points (periodic).
    qx, qy: broadcastable coordinates in lattice cells. The common case of an
      axis-aligned grid (qx [1, W], qy [H, 1]) takes a separable fast path.
  """
  g = lattice.shape[0]
  fx, fy = np.floor(qx), np.floor(qy)
  tx, ty = qx - fx, qy - fy
  tx = (tx * tx * (3 - 2 * tx))[..., None].astype(np.float32)
  ty = (ty * ty * (3 - 2 * ty))[..., None].astype(np.float32)
  ix, iy = fx.astype(np.int64) % g, fy.astype(np.int64) % g
  jx, jy = (ix + 1) % g, (iy + 1) % g
  if qx.ndim == 2 and qy.ndim == 2 and qx.shape[0] == 1 and qy.shape[1] == 1:
    # Interpolate along x for every lattice row, then gather rows.
    rows = lattice[:, ix[0]] * (1 - tx) + lattice[:, jx[0]] * tx  # [G, W, 3]
    return rows[iy[:, 0]] * (1 - ty) + rows[jy[:, 0]] * ty
  top = lattice[iy, ix] * (1 - tx) + lattice[iy, jx] * tx
  bottom = lattice[jy, ix] * (1 - tx) + lattice[jy, jx] * tx
  return top * (1 - ty) + bottom * ty


def texture_colour(tex: dict[str, Any], lx: np.ndarray,
                   ly: np.ndarray) -> np.ndarray:
  """Colour [..., 3] float32 in [0, 1] of texture `tex` at local (lx, ly)."""
  kind, c = tex['kind'], tex['colours']
  if kind == 'noise':
    qx = lx * tex['freq'] + tex['offset'][0]
    qy = ly * tex['freq'] + tex['offset'][1]
    out = value_noise(tex['lattice'], qx, qy)
    if tex['octaves'] > 1:
      out = (2 * out + value_noise(tex['lattice2'], 2.3 * qx, 2.3 * qy)) / 3
    return out
  if kind == 'gradient':
    d = tex['direction']
    s = np.clip((lx * d[0] + ly * d[1]) * 0.5 + 0.5, 0.0, 1.0)
    s = s[..., None].astype(np.float32)
    return c[0] * (1 - s) + c[1] * s
  if kind == 'stripes':
    d = tex['direction']
    band = np.floor((lx * d[0] + ly * d[1]) * tex['freq'] + tex['offset'][0])
    sel = (band.astype(np.int64) % 2).astype(bool)
  elif kind == 'checkers':
    cells = (np.floor(lx * tex['freq'] + tex['offset'][0]) +
             np.floor(ly * tex['freq'] + tex['offset'][1]))
    sel = (cells.astype(np.int64) % 2).astype(bool)
  else:
    raise ValueError(f'texture kind must be one of {TEXTURES}, got {kind!r}')
  return np.where(sel[..., None], c[1], c[0])
