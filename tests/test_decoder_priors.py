"""Tests for the decoder's locality options and the synthetic texture scale.

`decoder_locality` (query -> patch attention bias), `query_from_patches`,
`color_init='visible'` / `'visible_all'` (vgmae_jax.models.vgmae) and
`texture_scale` (vgmae_jax.data.synthetic). 32x32 frames, 8x8 patches
(L = 16), 4 frames, 16 Gaussians on the 4 x 4 grid, so Gaussian i starts on
patch i.
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import test_models
from vgmae_jax import models
from vgmae_jax.data import synthetic
from vgmae_jax.data import synthetic_builder
from vgmae_jax.evals import loading
from vgmae_jax.models import decoder_priors
from vgmae_jax.models import vgmae

B, T, S, P = 2, 4, 32, 8
L = (S // P)**2
N = L


def grid_config(**overrides):
  cfg = test_models.tiny_config(
      mean_init='grid', mean_bound=10.0, mean_bound_z=1.0, num_gaussians=N,
      head_init_scale=1e-6, zero_init_delta=True, opacity_bias=2.0,
      scale_max=2.5)
  for name, value in overrides.items():
    (cfg.priors if name in loading.PRIOR_FIELDS else cfg)[name] = value
  return cfg


def apply_model(cfg, video, mask_ratio=0.):
  model = models.create_model('vgmae', cfg)
  params = jax.jit(functools.partial(model.init, train=False))(
      {'params': jax.random.key(0), 'masking': jax.random.key(1)}, video)
  fn = jax.jit(functools.partial(model.apply, train=False,
                                 mask_ratio=mask_ratio))
  return params, fn(params, video, rngs={'masking': jax.random.key(2)})


def test_query_cells_are_the_patches_under_the_grid():
  cfg = grid_config()
  cells = decoder_priors.query_patch_cells(cfg)
  assert cells.shape == (T * N,)
  # 16 Gaussians on the 4 x 4 patch grid: query (t, i) sits on patch (t, i).
  np.testing.assert_array_equal(cells, np.arange(T * L))
  with pytest.raises(ValueError, match='mean_init'):
    decoder_priors.query_patch_cells(grid_config(mean_init='none'))


def test_locality_bias_structure():
  cfg = grid_config(decoder_locality=1.0)
  bias = decoder_priors.locality_bias(cfg, 4)
  assert bias.shape == (4, T * N, T * L)
  # Widths double per head; the last head is global.
  np.testing.assert_array_equal(bias[-1], 0.)
  for h in range(3):
    np.testing.assert_allclose(bias[h].max(1), 0., atol=1e-6)  # own patch
    np.testing.assert_array_equal(np.argmax(bias[h], 1), np.arange(T * L))
  # A neighbouring patch one cell away in the same frame: -1 / (2 sigma_h^2).
  np.testing.assert_allclose(bias[:3, 0, 1], [-0.5, -0.125, -0.03125],
                             rtol=1e-6)
  # One frame away counts like one patch away.
  np.testing.assert_allclose(bias[0, 0, L], -0.5, rtol=1e-6)
  with pytest.raises(ValueError, match='decoder_locality'):
    decoder_priors.locality_bias(grid_config(decoder_locality=0.), 4)


def test_locality_bias_reaches_the_decoder():
  """With a very narrow locality every head but the global one reads only
  the query's own patch, so the decoder output changes when the bias is on."""
  video = test_models.random_video()
  outs = []
  for loc in (0., 1e-3):
    _, (out, aux) = apply_model(
        grid_config(decoder_locality=loc, head_init_scale=1.0), video)
    outs.append(np.asarray(aux['gaussians']['colors']))
    assert out['render'].shape == (B, T, S, S, 3)
  assert np.abs(outs[0] - outs[1]).max() > 1e-3


def test_query_from_patches_adds_the_visible_patch_token():
  """Query (t, i) receives the embedded token of patch (t, i) when that
  patch is visible and zero otherwise."""
  cfg = grid_config(query_from_patches=True)
  model = models.create_model('vgmae', cfg)
  tokens = jax.random.normal(jax.random.key(3), (B, 5, 7))
  keep_idx = jnp.asarray([[0, 3, 17, 40, 63], [1, 2, 5, 8, 9]])
  got, _ = model.init_with_output(
      jax.random.key(0), tokens, keep_idx,
      method=model._patch_tokens_at_queries)   # pylint: disable=protected-access
  assert got.shape == (B, T * N, 7)
  expected = np.zeros((B, T * N, 7), np.float32)
  for b in range(B):
    for j, idx in enumerate(np.asarray(keep_idx[b])):
      expected[b, idx] = tokens[b, j]        # query (t, i) <-> patch (t, i)
  np.testing.assert_allclose(np.asarray(got), expected)


def test_color_init_starts_at_the_visible_colours():
  """Left half red, right half blue: with a zero-output head and nothing
  masked, each Gaussian starts at the colour of the patches around it."""
  video = np.zeros((B, T, S, S, 3), np.float32)
  video[..., :S // 2, 0] = 0.9
  video[..., S // 2:, 2] = 0.8
  cfg = grid_config(color_init='visible', color_init_sigma=0.3)
  _, (_, aux) = apply_model(cfg, jnp.asarray(video))
  colors = np.asarray(aux['gaussians']['colors'])[:, 0].reshape(B, 4, 4, 3)
  # Columns 0 and 3 are one patch from the edge: nearly pure.
  np.testing.assert_allclose(colors[:, :, 0], np.broadcast_to(
      [0.9, 0.02, 0.02], (B, 4, 3)), atol=0.02)
  np.testing.assert_allclose(colors[:, :, 3], np.broadcast_to(
      [0.02, 0.02, 0.8], (B, 4, 3)), atol=0.02)
  assert np.all(colors[:, :, 1, 0] > colors[:, :, 2, 0])
  # A uniform video gives that colour everywhere, with masking too.
  flat = jnp.full((B, T, S, S, 3), 0.3, jnp.float32)
  _, (_, aux) = apply_model(cfg, flat, mask_ratio=0.75)
  np.testing.assert_allclose(np.asarray(aux['gaussians']['colors']), 0.3,
                             atol=1e-3)


def test_color_init_visible_all_follows_each_frame():
  """Frame t is uniformly colour c_t: 'visible_all' starts frame t's
  Gaussians at c_t (through the colour deltas); 'visible' keeps c_0."""
  frame_colors = np.array([[0.9, 0.1, 0.1], [0.1, 0.8, 0.1], [0.1, 0.1, 0.7],
                           [0.5, 0.5, 0.2]], np.float32)
  video = jnp.asarray(np.broadcast_to(frame_colors[None, :, None, None],
                                      (B, T, S, S, 3)))
  cfg = grid_config(color_init='visible_all', color_init_sigma=0.2,
                    delta_color=True, zero_init_delta=True)
  _, (_, aux) = apply_model(cfg, video)
  colors = np.asarray(aux['gaussians']['colors'])            # [B, T, N, 3]
  np.testing.assert_allclose(colors, np.broadcast_to(
      frame_colors[None, :, None], colors.shape), atol=2e-3)
  cfg = grid_config(color_init='visible', color_init_sigma=0.2,
                    delta_color=True, zero_init_delta=True)
  _, (_, aux) = apply_model(cfg, video)
  np.testing.assert_allclose(np.asarray(aux['gaussians']['colors']),
                             np.broadcast_to(frame_colors[0], colors.shape),
                             atol=2e-3)
  with pytest.raises(ValueError, match='delta_color'):
    apply_model(grid_config(color_init='visible_all', delta_color=False),
                video)


def test_color_init_needs_patch_colors_and_a_known_name():
  cfg = grid_config(color_init='visible')
  model = models.create_model('vgmae', cfg)
  visible = jnp.zeros((B, T * L, 128))
  with pytest.raises(ValueError, match='patch_colors'):
    model.init(jax.random.key(0), visible, method=model.decode)
  bad = grid_config(color_init='nearest')
  with pytest.raises(ValueError, match='color_init'):
    decoder_priors.visible_color_prior(bad, jnp.zeros((B, 4, 3)),
                              jnp.zeros((B, 4), jnp.int32))


@pytest.mark.parametrize('option', [
    {'decoder_pos_embed': True}, {'decoder_locality': 1.0},
    {'query_from_patches': True}])
def test_decode_needs_keep_idx_for_a_subset_of_tokens(option):
  cfg = grid_config(**option)
  model = models.create_model('vgmae', cfg)
  with pytest.raises(ValueError, match='keep_idx: needed for 5 of 64'):
    model.init(jax.random.key(0), jnp.zeros((B, 5, 128)), method=model.decode)


def test_texture_scale_changes_texture_not_geometry():
  a = synthetic.generate_video(5, num_frames=4, resolution=32, num_points=32,
                               camera_pan=True)
  b = synthetic.generate_video(5, num_frames=4, resolution=32, num_points=32,
                               camera_pan=True, texture_scale=0.35)
  np.testing.assert_array_equal(a['points'], b['points'])
  np.testing.assert_array_equal(a['occluded'], b['occluded'])
  assert np.abs(a['video'].astype(int) - b['video'].astype(int)).mean() > 1
  # Coarser textures: smaller differences between neighbouring pixels.
  def roughness(v):
    return np.abs(np.diff(v.astype(np.float32), axis=2)).mean()
  assert roughness(b['video']) < roughness(a['video'])
  with pytest.raises(ValueError, match='texture_scale'):
    synthetic.generate_video(0, texture_scale=0.)
  assert synthetic_builder.make_config(texture_scale=0.35).name.endswith(
      '_ts0p35')
  assert '_ts' not in synthetic_builder.make_config().name
