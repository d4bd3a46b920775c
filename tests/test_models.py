"""Tests for vgmae_jax.models (Video-GMAE, pixel MAE, ViT parts) and losses.

Tiny shapes throughout: 32x32 frames, 8x8 patches (L = 16), 4 frames,
16 Gaussians, the 'tiny' widths. Decoder behaviour (integration, causality,
zero init) is tested through `Model.decode` on random tokens, which skips the
renderer.
"""
import functools

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from configs import pretrain
from vgmae_jax import models
from vgmae_jax.models import decoder_priors
from vgmae_jax.models import gaussians as gaussians_lib
from vgmae_jax.models import pixel_mae
from vgmae_jax.models import vgmae
from vgmae_jax.models import vit
from vgmae_jax.evals import loading
from vgmae_jax import render
from vgmae_jax.train import losses

import tiny_configs

B, T, S, P, N = 2, 4, 32, 8, 16
L = (S // P)**2


def tiny_config(**overrides) -> ml_collections.ConfigDict:
  """The paper's decoder (configs/pretrain.py defaults: every prior off) at
  the 'tiny' width; `overrides` may name `model.priors` fields directly."""
  cfg = ml_collections.ConfigDict(pretrain.defaults().model.to_dict())
  cfg.update(variant='tiny', image_size=S, patch_size=P, num_frames=T,
             num_gaussians=N, mask_ratio=0.75)
  for name, value in overrides.items():
    (cfg.priors if name in loading.PRIOR_FIELDS else cfg)[name] = value
  return cfg


def random_video(seed=0, batch=B):
  return jnp.asarray(
      np.random.default_rng(seed).random((batch, T, S, S, 3)), jnp.float32)


@functools.lru_cache(maxsize=None)
def init_decoder(**overrides):
  """(model, params, visible tokens [B, K, D]) for decode-only tests."""
  model = models.create_model('vgmae', tiny_config(**overrides))
  width = vit.decode_variant('tiny')['width']
  visible = jax.random.normal(jax.random.key(1), (B, 12, width))
  params = jax.jit(functools.partial(model.init, method=model.decode))(
      jax.random.key(0), visible)
  return model, params, visible


def decode(model, params, visible):
  """(gaussians, delta_means) of `Model.decode` (its camera pose dropped)."""
  return jax.jit(functools.partial(model.apply, method=model.decode))(
      params, visible)[:2]


@pytest.fixture(scope='module')
def full_model():  # ~10-20 s on 2 busy cores (compiles the renderer)
  """Initialised full vgmae model and one forward pass."""
  model = models.create_model('vgmae', tiny_config())
  video = random_video()
  rngs = {'params': jax.random.key(0), 'masking': jax.random.key(1)}
  params = jax.jit(functools.partial(model.init, train=False))(rngs, video)
  apply = jax.jit(functools.partial(model.apply, train=True))
  out, aux = apply(params, video, rngs={'masking': jax.random.key(2)})
  return model, params, video, out, aux


def test_vgmae_shapes_and_layout(full_model):
  model, params, video, out, aux = full_model
  assert out['render'].shape == (B, T, S, S, 3)
  assert out['alpha'].shape == (B, T, S, S)
  gaussians_lib.check_layout(aux['gaussians'], B, T, N)
  assert aux['mask'].shape == (B, T * L) and aux['mask'].dtype == bool
  assert aux['delta_means'].shape == (B, T - 1, N, 3)
  assert np.all(np.isfinite(out['render']))
  assert float(out['render'].min()) >= 0. and float(out['render'].max()) <= 1.
  tokens = model.apply(params, video, method=model.encode)
  assert tokens.shape == (B, T, L, vit.decode_variant('tiny')['width'])


def test_vgmae_mask_count_and_reconstruct(full_model):
  model, params, video, _, aux = full_model
  keep = vit.num_visible(T * L, 0.75)
  assert keep == 16
  np.testing.assert_array_equal(aux['mask'].sum(1), T * L - keep)
  given = np.zeros((B, T * L), bool)
  given[:, ::2] = True
  # A given mask takes the place of random masking (no 'masking' rng needed).
  _, aux1 = jax.jit(functools.partial(
      model.apply, mask=given, method=model.reconstruct))(params, video)
  np.testing.assert_array_equal(aux1['mask'], given)
  # mask_ratio=0 sees every token; checked on the masking alone (no render).
  keep_idx, mask, _ = vit.random_masking(None, B, T * L, 0.)
  assert not np.any(mask) and keep_idx.shape == (B, T * L)


def test_vgmae_loss_and_psnr(full_model):
  _, _, video, out, aux = full_model
  loss, metrics = losses.LOSSES['vgmae'](out, aux, {'video': video})
  np.testing.assert_allclose(
      loss, np.mean((np.asarray(out['render']) - np.asarray(video))**2),
      rtol=1e-5)
  assert set(metrics) >= {'loss_rgb', 'psnr'}
  per_clip = np.mean((np.asarray(out['render']) - np.asarray(video))**2,
                     axis=(1, 2, 3, 4))
  np.testing.assert_allclose(metrics['psnr'],
                             np.mean(-10 * np.log10(per_clip)), rtol=1e-5)


def test_mean_color_psnr():
  video = np.zeros((2, T, S, S, 3), np.float32)
  video[0, ..., 0] = 0.5          # constant clip: perfect mean image
  video[1, :, :, :S // 2] = 1.    # half white, half black: mse 0.25
  psnr = losses.mean_color_psnr(video)
  np.testing.assert_allclose(psnr, (100. + -10 * np.log10(0.25)) / 2,
                             rtol=1e-5)


def test_means_within_bounds():
  model, params, visible = init_decoder()
  g, delta = decode(model, params, visible)
  cfg = model.config
  assert float(jnp.abs(g['means'][:, 0]).max()) <= cfg.mean_bound
  assert float(jnp.abs(delta).max()) <= cfg.delta_mean_bound
  bound = cfg.mean_bound + cfg.delta_mean_bound * np.arange(T)
  assert np.all(np.abs(g['means']).max(axis=(0, 2, 3)) <= bound + 1e-5)
  assert float(g['scales'].min()) >= 0.
  assert float(g['scales'].max()) <= cfg.scale_max
  np.testing.assert_allclose(jnp.linalg.norm(g['quats'], axis=-1), 1.,
                             rtol=1e-5)
  for key in ('opacities', 'colors'):
    assert 0. <= float(g[key].min()) and float(g[key].max()) <= 1.


def test_delta_integration():
  model, params, visible = init_decoder()
  g, delta = decode(model, params, visible)
  np.testing.assert_allclose(np.diff(g['means'], axis=1), delta, atol=1e-5)
  assert float(jnp.abs(delta).max()) > 1e-3    # deltas actually move
  assert float(jnp.abs(jnp.diff(g['colors'], axis=1)).max()) > 1e-4


def test_delta_mean_off_gives_static_means():
  model, params, visible = init_decoder(delta_mean=False)
  g, delta = decode(model, params, visible)
  np.testing.assert_array_equal(g['means'], g['means'][:, :1].repeat(T, 1))
  np.testing.assert_array_equal(delta, 0.)
  assert float(jnp.abs(jnp.diff(g['colors'], axis=1)).max()) > 1e-4


def test_delta_color_off_gives_static_colors():
  model, params, visible = init_decoder(delta_color=False)
  g, _ = decode(model, params, visible)
  np.testing.assert_array_equal(g['colors'], g['colors'][:, :1].repeat(T, 1))
  assert float(jnp.abs(jnp.diff(g['means'], axis=1)).max()) > 1e-3


def test_zero_init_delta_gives_static_gaussians():
  model, params, visible = init_decoder(zero_init_delta=True)
  np.testing.assert_array_equal(params['params']['delta_head']['kernel'], 0.)
  g, _ = decode(model, params, visible)
  np.testing.assert_array_equal(g['means'], g['means'][:, :1].repeat(T, 1))
  np.testing.assert_array_equal(g['colors'], g['colors'][:, :1].repeat(T, 1))


def test_colour_delta_is_relative_to_frame0():
  first = gaussians_lib.frame0(
      jnp.zeros((1, 2, 14)), mean_bound=5., scale_max=1.,
      opacity_bias=0.)
  delta = jnp.ones((1, 3, 2, 6))
  g, _ = gaussians_lib.integrate(first, delta, delta_mean_bound=0.5)
  # colour_t = sigmoid(logit_0 + delta_t), not cumulative.
  np.testing.assert_allclose(g['colors'][:, 1:], jax.nn.sigmoid(1.),
                             rtol=1e-6)
  np.testing.assert_allclose(g['means'][0, :, 0, 0],
                             0.5 * np.tanh(1.) * np.arange(4), rtol=1e-6)
  np.testing.assert_allclose(first['quats'], [[[1., 0., 0., 0.]] * 2])


def _frame0_outputs(g):
  return [g['means'][:, 0], g['colors'][:, 0], g['scales'], g['quats'],
          g['opacities']]


@pytest.mark.parametrize('causal', [True, False])
def test_causal_decoder(causal):
  """Frame 0's Gaussians ignore the queries of later frames only when the
  decoder is causal (a mask that let queries see later ones would fail)."""
  model, params, visible = init_decoder(causal_decoder=causal)
  g, _ = decode(model, params, visible)
  # Perturb the query embeddings of frames >= 1 only.
  p = jax.tree.map(lambda x: x, params)
  q = p['params']['query_embed']
  noise = jax.random.normal(jax.random.key(5), q[N:].shape)
  p['params']['query_embed'] = q.at[N:].add(noise)
  g2, _ = decode(model, p, visible)
  diffs = [float(jnp.abs(a - b).max())
           for a, b in zip(_frame0_outputs(g), _frame0_outputs(g2))]
  if causal:
    assert max(diffs) == 0.
    # ... but frame-1 Gaussians do see frame-1 queries.
    assert float(jnp.abs(g['means'][:, 1] - g2['means'][:, 1]).max()) > 1e-4
  else:
    assert max(diffs) > 1e-4


def test_causal_decoder_is_token_level():
  """The authors' is_causal mask: within frame 0, Gaussian i sees queries
  <= i only, and a change to the last visible token reaches every query but
  a change to a later query does not reach earlier ones (a frame-block mask
  lets frame-0 queries see each other and fails the first check)."""
  model, params, visible = init_decoder(causal_decoder=True)
  g, _ = decode(model, params, visible)
  p = jax.tree.map(lambda x: x, params)
  q = p['params']['query_embed']
  p['params']['query_embed'] = q.at[N // 2].add(1.0)     # frame 0, query n/2
  g2, _ = decode(model, p, visible)
  change = jnp.abs(g['means'][:, 0] - g2['means'][:, 0]).max(axis=(0, 2))
  assert float(change[:N // 2].max()) == 0.
  assert float(change[N // 2:].min()) > 1e-6
  g3, _ = decode(model, params, visible.at[:, -1].add(1.0))
  reach = jnp.abs(g['means'][:, 0] - g3['means'][:, 0]).max(axis=(0, 2))
  assert float(reach.min()) > 1e-6


def test_causal_mask_is_lower_triangular():
  """attention.CausalMask equals torch's is_causal mask (tril, diagonal
  kept, top-left aligned for Sq != Sk)."""
  from vgmae_jax.models import attention
  np.testing.assert_array_equal(attention.dense(attention.CausalMask(), 5, 5),
                                np.tril(np.ones((5, 5), bool))[None, None])
  np.testing.assert_array_equal(attention.dense(attention.CausalMask(), 3, 5),
                                np.tril(np.ones((3, 5), bool))[None, None])


def test_masking_count_and_uniform():
  b, n, ratio = 4000, 64, 0.75
  keep_idx, mask, ids_restore = vit.random_masking(
      jax.random.key(0), b, n, ratio)
  keep = vit.num_visible(n, ratio)
  assert keep_idx.shape == (b, keep)
  np.testing.assert_array_equal(mask.sum(1), n - keep)
  # keep_idx are exactly the unmasked tokens.
  np.testing.assert_array_equal(
      np.take_along_axis(np.asarray(mask), np.asarray(keep_idx), 1), False)
  freq = np.asarray(mask).mean(0)
  assert np.abs(freq - ratio).max() < 0.04        # every token equally likely
  # Not tube masking: per-frame visible counts vary (T = 4, L = 16).
  per_frame = (~np.asarray(mask)).reshape(b, 4, 16).sum(-1)
  assert per_frame.std() > 0.5
  assert ids_restore.shape == (b, n)


def test_masking_ratio_zero_and_bounds():
  keep_idx, mask, _ = vit.random_masking(None, 2, 10, 0.)
  assert not np.any(mask) and keep_idx.shape == (2, 10)
  assert vit.num_visible(3136, 0.95) == 157
  with pytest.raises(ValueError, match='mask_ratio'):
    vit.num_visible(10, 1.0)


@pytest.mark.parametrize('kind', ['learnable', 'sincos'])
def test_time_embedding_frame0_zero(kind):
  module = vit.TimeEmbedding(T, 16, kind)
  variables = module.init(jax.random.key(0))
  emb = module.apply(variables)
  assert emb.shape == (T, 16)
  np.testing.assert_array_equal(emb[0], 0.)
  assert np.all(np.abs(np.asarray(emb[1:])).sum(-1) > 0)
  params = variables.get('params', {})
  if kind == 'learnable':
    assert params['time_embed'].shape == (T - 1, 16)
  else:
    assert not params
    np.testing.assert_allclose(emb[2] + vit.sincos_1d(T, 16)[0],
                               vit.sincos_1d(T, 16)[2], atol=1e-6)


def test_sincos_encoder_has_no_time_params():
  cfg = tiny_config(time_embedding='sincos')
  enc = vit.make_encoder(cfg)
  shapes = jax.eval_shape(lambda v: enc.init(jax.random.key(0), v),
                          jax.ShapeDtypeStruct((1, T, S, S, 3), jnp.float32))
  assert 'time_embed' not in shapes['params']


@pytest.mark.slow
def test_pixel_mae_shapes_and_masked_loss():
  model = models.create_model('pixel_mae', tiny_config())
  video = random_video(1)
  rngs = {'params': jax.random.key(0), 'masking': jax.random.key(1)}
  params = jax.jit(functools.partial(model.init, train=False))(rngs, video)
  out, aux = jax.jit(functools.partial(model.apply, train=True))(
      params, video, rngs={'masking': jax.random.key(2)})
  assert out['pred'].shape == (B, T * L, P * P * 3)
  assert aux['target'].shape == (B, T * L, P * P * 3)
  np.testing.assert_array_equal(aux['mask'].sum(1), T * L - 16)
  # The target is the ImageNet-normalised input, patchified.
  np.testing.assert_allclose(
      pixel_mae.unpatchify(pixel_mae.to_pixels(aux['target']), T, S, P),
      video, atol=1e-5)
  loss_fn = losses.LOSSES['pixel_mae']
  loss, metrics = loss_fn(out, aux, {'video': video})
  assert np.isfinite(loss) and 'loss_pix' in metrics
  grad = jax.grad(lambda pred: loss_fn({'pred': pred}, aux, {})[0])(
      out['pred'])
  visible = ~np.asarray(aux['mask'])
  np.testing.assert_array_equal(np.asarray(grad)[visible], 0.)
  assert np.abs(np.asarray(grad)[~visible]).sum() > 0
  tokens = model.apply(params, video, method=model.encode)
  assert tokens.shape == (B, T, L, 128)


def test_pixel_mae_norm_pix_target():
  model = models.create_model('pixel_mae', tiny_config(norm_pix_loss=True))
  video = random_video(2)
  variables = jax.eval_shape(
      functools.partial(model.init, train=False),
      {'params': jax.random.key(0), 'masking': jax.random.key(1)}, video)
  params = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), variables)
  _, aux = jax.jit(functools.partial(model.apply, train=False, mask_ratio=0.))(
      params, video)
  np.testing.assert_allclose(aux['target'].mean(-1), 0., atol=1e-4)
  np.testing.assert_allclose(aux['target'].std(-1), 1., atol=1e-2)


def test_patchify_roundtrip():
  video = random_video(3)
  patches = pixel_mae.patchify(video, P)
  assert patches.shape == (B, T * L, P * P * 3)
  # Token 1 of frame 0 is the patch at row 0, column 1.
  np.testing.assert_array_equal(
      patches[0, 1].reshape(P, P, 3), video[0, 0, :P, P:2 * P])
  np.testing.assert_array_equal(pixel_mae.unpatchify(patches, T, S, P), video)


def _count(tree):
  return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(tree))


@pytest.mark.parametrize('variant,encoder_params', [
    ('base', 85_658_112),     # ViT-B/16 backbone 85,646,592 + 15 x 768 time
    ('large', 303_114_240),   # ViT-L/16 backbone 303,098,880 + 15 x 1024
])
def test_param_counts(variant, encoder_params):
  cfg = pretrain.get_config(variant).model
  enc = vit.make_encoder(cfg)
  video = jax.ShapeDtypeStruct((1, 16, 224, 224, 3), jnp.float32)
  shapes = jax.eval_shape(lambda v: enc.init(jax.random.key(0), v), video)
  assert _count(shapes) == encoder_params
  model = models.create_model('vgmae', cfg)
  width = vit.decode_variant(variant)['width']
  visible = jax.ShapeDtypeStruct((1, 157, width), jnp.float32)
  dec = jax.eval_shape(
      lambda x: model.init(jax.random.key(0), x, method=model.decode),
      visible)['params']
  assert _count(dec['decoder']) == 25_220_096      # 8 x 512 blocks + LN
  assert dec['query_embed'].shape == (16 * 256, 512)
  assert dec['gaussian_head']['kernel'].shape == (512, 14)
  assert 'bias' not in dec['gaussian_head']
  assert dec['decoder_embed']['kernel'].shape == (width, 512)


def test_decode_variant():
  assert vit.decode_variant('base')['mlp_dim'] == 3072
  assert vit.decode_variant('large')['decoder_num_heads'] == 16
  with pytest.raises(ValueError, match='variant'):
    vit.decode_variant('huge')


def test_make_camera():
  cam = vgmae.make_camera(tiny_config())
  np.testing.assert_allclose(cam.fx, S / 2, rtol=1e-6)
  np.testing.assert_allclose(cam.cx, S / 2)
  np.testing.assert_allclose(cam.translation, [0., 0., 8.])
  assert (cam.height, cam.width) == (S, S)


@pytest.mark.parametrize('shape', [
    (B, T + 1, S, S, 3), (B, T, S, S + 8, 3), (B, T, S, S), (T, S, S, 3)])
def test_bad_video_raises(shape):
  good = jnp.zeros((1, T, S, S, 3))
  for name in ('vgmae', 'pixel_mae'):
    model = models.create_model(name, tiny_config())
    params = jax.eval_shape(functools.partial(model.init, method=model.encode),
                            jax.random.key(0), good)
    with pytest.raises(ValueError, match='video'):
      model.apply(params, jnp.zeros(shape), method=model.encode)
    with pytest.raises(ValueError, match=r'video: expected shape \[B, 4, 32'):
      model.apply(params, jnp.zeros(shape), train=False)
  with pytest.raises(ValueError, match='video.*float'):
    model.apply(params, jnp.zeros((B, T, S, S, 3), jnp.uint8),
                method=model.encode)


def test_bad_names_raise():
  with pytest.raises(ValueError, match='model_name'):
    models.create_model('nope', tiny_config())
  with pytest.raises(ValueError, match='time_embedding'):
    vit.TimeEmbedding(T, 8, 'rope').init(jax.random.key(0))
  with pytest.raises(ValueError, match='mask'):
    vit.masking_from_mask(np.array([[True, False], [True, True]]))


def test_grid_init_tiles_the_view_and_pos_embed_matches_patches():
  """mean_init='grid' starts Gaussians on a grid over the whole image, and
  decoder_pos_embed gives each query the embedding of the patch it starts on."""
  cfg = tiny_config(mean_init='grid', mean_bound=10.0, mean_bound_z=1.0,
                    head_init_scale=1e-4, decoder_pos_embed=True,
                    num_gaussians=L)
  model = models.create_model('vgmae', cfg)
  video = random_video()
  params = tiny_configs.init_params(
      model, {'params': jax.random.key(0), 'masking': jax.random.key(1)},
      video, train=False)
  _, aux = jax.jit(functools.partial(model.apply, train=False))(
      params, video, rngs={'masking': jax.random.key(2)})
  cam = vgmae.make_camera(cfg)
  uv, depth = render.project_points(aux['gaussians']['means'][0, 0], cam)
  uv = np.asarray(uv)
  side = S // P
  expected = (np.stack(np.meshgrid(np.arange(side), np.arange(side),
                                   indexing='xy'), -1).reshape(-1, 2)
              + 0.5) * P                      # patch centres (x, y)
  np.testing.assert_allclose(uv, expected, atol=0.05 * P)
  np.testing.assert_allclose(np.asarray(depth), cfg.camera_tz, atol=0.05)
  token_pos, query_pos = decoder_priors.decoder_position_embeddings(cfg, 128)
  sim = query_pos[:L] @ token_pos[:L].T
  np.testing.assert_array_equal(np.argmax(sim, 1), np.arange(L))
  # Frame t's queries match frame t's patches best.
  sim_t = query_pos[L:2 * L] @ token_pos.T
  assert np.all(np.argmax(sim_t, 1) // L == 1)
