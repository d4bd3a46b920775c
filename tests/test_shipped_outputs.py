"""The shipped checkpoints' outputs stay what they were when they shipped.

`tests/data/shipped_outputs.npz` holds, for each `pretrained/*.npz`, the
Gaussians and the render of one window (mask ratio 0) and the zero-shot
tracks of 16 queries through a 12-frame photo validation video at 96x96,
computed by the code the checkpoints were released with. New options
(per-frame camera, larger Gaussian budgets, config upgrades, refactors) must
leave these unchanged when they are off.

Catches: a default that changed (an option that is on when it should be
off), a renamed or re-initialised parameter read into the wrong place, a
change of activations, renderer or tracker maths, a stored config read with
another meaning.

Regenerate (only when an intended change of the shipped behaviour is
documented): `python tests/test_shipped_outputs.py --write`.
"""
import os
import sys

import numpy as np
import pytest

from vgmae_jax.data import photo_scenes
from vgmae_jax.evals import loading
from vgmae_jax.evals import protocols
from vgmae_jax.models import vgmae
from vgmae_jax.tracking import windows

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIXTURE = os.path.join(ROOT, 'tests', 'data', 'shipped_outputs.npz')
CHECKPOINTS = ('tiny_2frame', 'tiny_photos_flow', 'tiny_photos_flow_128',
               'tiny_photos_flow_128_6k', 'tiny_photos_flow_128_12k',
               'tiny_photos_flow_128_18k', 'tiny_photos_flow_128_24k')
# Tolerances, relative to each quantity's scale max(1, max |value|): far
# below any effect a changed option has (the renders move by > 1e-2 and the
# tracks by > 0.1 px when e.g. a head or the camera changes) and above the
# float32 differences between CPUs. Measured between two x86 CPUs (the same
# code, bit-identical on each): mean |diff| <= 1.6e-6 of the scale, max
# |diff| <= 8e-4 (one render pixel where a Gaussian's tile cut-off flips;
# the means' largest, 3.1e-4 of 7.7, is one Gaussian). So the mean is held
# tight (12x the noise; a changed option moves every value) and the max
# loosely (a single wrong Gaussian or pixel).
MEAN_TOL = 2e-5
MAX_TOL = 4e-3
ATOL_TRACKS_PX = 1e-2


def _video_and_queries():
  video = photo_scenes.generate_video(
      photo_scenes.split_seed('validation', 3), split='validation',
      num_frames=12, resolution=96, num_points=64)
  rng = np.random.default_rng(0)
  t = rng.integers(0, 12, 16).astype(np.float32)
  yx = rng.uniform(4, 92, (16, 2)).astype(np.float32)
  return video['video'], np.concatenate([t[:, None], yx], 1)


def compute(name: str) -> dict[str, np.ndarray]:
  config, model, params = loading.load_model(
      os.path.join(ROOT, 'pretrained', f'{name}.npz'))
  frames, queries = _video_and_queries()
  predictor = protocols.make_gaussian_predictor(model, params)
  k, size = config.model.num_frames, config.model.image_size
  clip = windows.resize_video(frames[:k].astype(np.float32) / 255.,
                              height=size, width=size)
  g = predictor(clip)
  out, _ = model.apply({'params': params}, clip[None], train=False,
                       mask_ratio=0.0)
  tracks, occluded = windows.track_long_video(
      frames, queries, predictor, vgmae.make_camera(config.model), window=k,
      beta=0.0)
  return {f'{name}/means': np.asarray(g['means']),
          f'{name}/colors': np.asarray(g['colors']),
          f'{name}/opacities': np.asarray(g['opacities']),
          f'{name}/scales': np.asarray(g['scales']),
          f'{name}/render': np.asarray(out['render'][0]),
          f'{name}/tracks': np.asarray(tracks),
          f'{name}/occluded': np.asarray(occluded)}


@pytest.mark.parametrize('name', CHECKPOINTS)
def test_shipped_checkpoint_outputs_are_unchanged(name):
  """Gaussians, render and tracks of each shipped checkpoint equal the
  stored release outputs (occlusion flags exactly)."""
  expected = np.load(FIXTURE)
  got = compute(name)
  for key, value in got.items():
    want = expected[key]
    assert value.shape == want.shape, key
    if value.dtype == bool:
      assert np.array_equal(value, want), key
    else:
      diff = np.abs(value.astype(np.float64) - want)
      if key.endswith('tracks'):
        assert diff.max() <= ATOL_TRACKS_PX, (key, diff.max())
        continue
      scale = max(1.0, float(np.abs(want).max()))
      assert diff.mean() <= MEAN_TOL * scale, (key, diff.mean(), scale)
      assert diff.max() <= MAX_TOL * scale, (key, diff.max(), scale)


if __name__ == '__main__':
  if sys.argv[1:] != ['--write']:
    raise SystemExit('usage: python tests/test_shipped_outputs.py --write')
  arrays = {}
  for checkpoint in CHECKPOINTS:
    arrays.update(compute(checkpoint))
  os.makedirs(os.path.dirname(FIXTURE), exist_ok=True)
  np.savez_compressed(FIXTURE, **arrays)
  print(f'wrote {FIXTURE}: {sorted(arrays)}')
