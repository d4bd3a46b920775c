"""Photometric changes of the real-photo videos (numpy), for `photo_scenes`.

None of them moves a pixel, so the tracks of a video do not depend on them.

* Lighting (`sample_lighting`, `apply_lighting`, `undo_lighting`): a smooth
  change over time of the global contrast, gain and colour balance, and
  optionally a moving local light or shadow. A frame's colour c in [0, 1]
  becomes

      c' = (0.5 + k_t (c - 0.5)) * g_t * (1 + a exp(-|p - q_t|^2 / 2 s^2))

  with contrast k_t > 0 about mid-grey, per-channel gain g_t [3] (global
  gain times colour balance), and a Gaussian light (a > 0) or shadow
  (a < 0, a > -1) of width s centred at q_t, moving on a straight line
  across the frame; p is the pixel position in width units (x = u / W,
  y = v / W). log k_t, log g_t are sinusoids of time with random phase,
  frequency (0.25-0.75 cycles per video) and amplitude. The result is
  clipped to [0, 1] after the other changes; `undo_lighting` inverts the
  formula exactly (up to that clipping and the uint8 rounding).
* `photometric`: the older smooth global brightness gain, a Gaussian blur
  and pixel noise, then the clip to [0, 1].
"""
from __future__ import annotations

from typing import Any

import numpy as np

from vgmae_jax.data import transforms

# Amplitudes relative to `lighting` (the log-gain amplitude).
CONTRAST_SHARE = 0.6
COLOUR_SHARE = 0.3


def _curve(rng, t, num_frames, amplitude):
  """amplitude * U(0.5, 1) * sin(2 pi f t / T + phase), f in [0.25, 0.75]."""
  amp = amplitude * rng.uniform(0.5, 1.0)
  freq = rng.uniform(0.25, 0.75)
  phase = rng.uniform(0., 2 * np.pi)
  return amp * np.sin(2 * np.pi * freq * t / max(num_frames, 1) + phase)


def sample_lighting(rng: np.random.Generator, num_frames: int, aspect: float,
                    lighting: float, local_light: float
                    ) -> dict[str, Any] | None:
  """A lighting change over `num_frames` frames, or None when both are 0.

  Args:
    rng: the video's lighting generator.
    num_frames: T.
    aspect: H / W of the frames.
    lighting: amplitude of log gain (contrast: 0.6x, each channel's colour
      balance: 0.3x); the amplitude of a video is uniform in [0.5, 1] x.
    local_light: maximum |a| of the moving light (a > 0) or shadow (a < 0).

  Returns:
    {'contrast': float [T], 'gain': float [T, 3], 'light_amplitude': float,
     'light_sigma': float (width units), 'light_centre': float [T, 2]
     (width units)}.
  """
  if lighting <= 0 and local_light <= 0:
    return None
  t = np.arange(num_frames, dtype=np.float64)
  log_gain = _curve(rng, t, num_frames, lighting)
  log_contrast = _curve(rng, t, num_frames, CONTRAST_SHARE * lighting)
  log_colour = np.stack([_curve(rng, t, num_frames, COLOUR_SHARE * lighting)
                         for _ in range(3)], -1)
  amplitude = rng.uniform(-local_light, local_light)
  sigma = rng.uniform(0.15, 0.35)
  box = np.array([1., aspect])
  start = rng.uniform(0., 1., 2) * box
  end = rng.uniform(0., 1., 2) * box
  frac = t / max(num_frames - 1, 1)
  return {'contrast': np.exp(log_contrast),
          'gain': np.exp(log_gain)[:, None] * np.exp(log_colour),
          'light_amplitude': float(amplitude), 'light_sigma': float(sigma),
          'light_centre': start[None] + (end - start)[None] * frac[:, None]}


def light_factor(lighting: dict[str, Any], t: np.ndarray, x: np.ndarray,
                 y: np.ndarray) -> np.ndarray:
  """1 + a exp(-|p - q_t|^2 / 2 s^2) at width-unit points (x, y), frames t
  (int arrays broadcasting with x, y)."""
  centre = lighting['light_centre'][t]
  d2 = (x - centre[..., 0])**2 + (y - centre[..., 1])**2
  return 1. + lighting['light_amplitude'] * np.exp(
      -0.5 * d2 / lighting['light_sigma']**2)


def apply_lighting(frames: np.ndarray, lighting: dict[str, Any] | None
                   ) -> np.ndarray:
  """frames float [T, H, W, 3] in [0, 1] -> lit frames (not clipped)."""
  if lighting is None:
    return frames
  num_frames, height, width = frames.shape[:3]
  t = np.arange(num_frames)[:, None, None]
  x = ((np.arange(width) + 0.5) / width)[None, None, :]
  y = ((np.arange(height) + 0.5) / width)[None, :, None]
  factor = light_factor(lighting, t, x, y)[..., None]
  contrast = lighting['contrast'][:, None, None, None]
  gain = lighting['gain'][:, None, None, :]
  out = (0.5 + contrast * (frames - 0.5)) * gain * factor
  return out.astype(np.float32)


def undo_lighting(colour: np.ndarray, lighting: dict[str, Any] | None,
                  t: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
  """The unlit colour [..., 3] of lit colour [..., 3] seen at width-unit
  points (x, y) [...] of frames t [...] (inverse of `apply_lighting`)."""
  if lighting is None:
    return colour
  t = np.asarray(t)
  factor = light_factor(lighting, t, x, y)[..., None]
  lit = colour / (lighting['gain'][t] * factor)
  return 0.5 + (lit - 0.5) / lighting['contrast'][t][..., None]


def photometric(rng: np.random.Generator, frames: np.ndarray, width: int,
                brightness: float, blur: float, noise: float) -> np.ndarray:
  """Smooth global gain, Gaussian blur (width units) and pixel noise, then
  the clip to [0, 1]; frames float32 [T, H, W, 3]."""
  t = frames.shape[0]
  if brightness > 0:
    amp = rng.uniform(0., brightness)
    phase = rng.uniform(0., 2 * np.pi)
    gain = np.exp(amp * np.sin(2 * np.pi * np.arange(t) / max(t, 1) * 0.5
                               + phase)).astype(np.float32)
    frames = frames * gain[:, None, None, None]
  if blur > 0:
    sigma = rng.uniform(0., blur) * width
    if sigma > 0.3:
      frames = transforms.gaussian_blur(frames, sigma)
  if noise > 0:
    frames = frames + rng.normal(0., rng.uniform(0., noise),
                                 frames.shape).astype(np.float32)
  return np.clip(frames, 0., 1.)
