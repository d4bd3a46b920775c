"""match_lighting: windows mapped onto their first frame's lighting."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vgmae_jax.data import transforms
from vgmae_jax.evals import protocols


def _clip(rng, k=3, size=16):
  return rng.uniform(0.2, 0.8, (k, size, size, 3)).astype(np.float32)


def test_a_gain_and_offset_change_is_undone_exactly():
  """Frames 1, 2 = per-channel gain and offset of frame 0 (a global
  contrast, brightness and colour change, inside [0, 1]): every frame
  becomes frame 0, in numpy and jax.numpy, with a leading batch axis too."""
  rng = np.random.default_rng(0)
  first = _clip(rng, k=1)[0]
  gains = np.array([[0.6, 0.8, 1.1], [1.2, 0.9, 0.7]], np.float32)
  offsets = np.array([[0.1, -0.05, 0.0], [-0.1, 0.05, 0.12]], np.float32)
  clip = np.stack([first] + [first * g + o for g, o in zip(gains, offsets)])
  assert 0 <= clip.min() and clip.max() <= 1
  for xp in (np, jnp):
    out = np.asarray(transforms.match_lighting(xp.asarray(clip[None]), xp=xp))
    np.testing.assert_allclose(out[0], np.broadcast_to(first, clip.shape),
                               atol=2e-6)


def test_the_first_frame_and_unchanged_windows_are_kept():
  rng = np.random.default_rng(1)
  clip = _clip(rng)
  clip[1:] = clip[0]
  np.testing.assert_allclose(transforms.match_lighting(clip), clip, atol=1e-6)
  moved = _clip(rng)  # other content, same statistics family
  out = transforms.match_lighting(moved)
  np.testing.assert_allclose(out[0], moved[0], atol=1e-6)
  for t in range(1, 3):  # each frame now has frame 0's mean and spread
    np.testing.assert_allclose(out[t].mean((0, 1)), moved[0].mean((0, 1)),
                               atol=1e-5)
    np.testing.assert_allclose(out[t].std((0, 1)), moved[0].std((0, 1)),
                               atol=1e-5)


def test_a_flat_frame_is_not_blown_up():
  """A constant frame (std 0) keeps a finite result in [0, 1]."""
  clip = np.full((2, 8, 8, 3), 0.5, np.float32)
  clip[0] = np.random.default_rng(2).uniform(0, 1, (8, 8, 3))
  out = transforms.match_lighting(clip)
  assert np.all(np.isfinite(out)) and 0 <= out.min() and out.max() <= 1
  np.testing.assert_allclose(out[1], clip[0].mean((0, 1)) + 0 * out[1],
                             atol=1e-6)


def test_the_predictor_sees_through_a_global_lighting_change():
  """With match_lighting the model's Gaussians for a window whose second
  frame is relit equal those for the unlit window; without it they do not."""
  from test_evaluate import tiny_model  # pylint: disable=g-import-not-at-top
  _, model, params = tiny_model()
  rng = np.random.default_rng(3)
  clip = _clip(rng, k=4, size=32)
  clip[1:] = clip[0]
  relit = clip.copy()
  relit[1:] = clip[1:] * np.float32(0.7) + np.float32(0.12)
  for match, same in ((True, True), (False, False)):
    predict = protocols.make_gaussian_predictor(model, params,
                                                match_lighting=match)
    a, b = predict(clip), predict(relit)
    close = np.allclose(np.asarray(a['means']), np.asarray(b['means']),
                        atol=1e-4)
    assert close == same, match
  with pytest.raises(ValueError, match="match_lighting: expected True or "
                     "False, got 'yes'"):
    protocols.make_gaussian_predictor(model, params, match_lighting='yes')
