"""The model switches the authors' released checkpoints need.

`encoder_positions='cls_tables'`, `rotation_head='shoemake'`,
`color_delta_form='absolute'`, `token_shuffle_seed` and the readout's
authors layout (models/readout.py). Each test names the convention it pins;
the numerical agreement with the authors' PyTorch model itself is checked
outside the repository (docs/authors_weights.md).
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vgmae_jax import models
from vgmae_jax.models import gaussians as gaussians_lib
from vgmae_jax.models import mae
from vgmae_jax.models import position_tables
from vgmae_jax.models import readout
from vgmae_jax.models import vit

import test_models


def test_shoemake_rotation():
  """sigmoid(raw[6:9]) -> Shoemake's unit quaternion (w, x, y, z); raw[9]
  unused (a normalised 4-vector, or another channel order, fails)."""
  raw = np.random.default_rng(0).standard_normal((5, 14)).astype(np.float32)
  g = gaussians_lib.frame0(jnp.asarray(raw), mean_bound=5.,
                           scale_max=1., opacity_bias=0., rotation='shoemake')
  u = 1 / (1 + np.exp(-raw[:, 6:9].astype(np.float64)))
  want = np.stack([np.sqrt(1 - u[:, 0]) * np.sin(2 * np.pi * u[:, 1]),
                   np.sqrt(1 - u[:, 0]) * np.cos(2 * np.pi * u[:, 1]),
                   np.sqrt(u[:, 0]) * np.sin(2 * np.pi * u[:, 2]),
                   np.sqrt(u[:, 0]) * np.cos(2 * np.pi * u[:, 2])], -1)
  np.testing.assert_allclose(g['quats'], want, atol=1e-6)
  raw2 = raw.copy()
  raw2[:, 9] += 3.0
  g2 = gaussians_lib.frame0(jnp.asarray(raw2), mean_bound=5.,
                            scale_max=1., opacity_bias=0., rotation='shoemake')
  np.testing.assert_array_equal(g['quats'], g2['quats'])
  with pytest.raises(ValueError, match=r"^model.rotation_head: expected one "
                     r"of \('normalize', 'shoemake'\), got 'euler'$"):
    gaussians_lib.frame0(jnp.asarray(raw), mean_bound=5.,
                         scale_max=1., opacity_bias=0., rotation='euler')


def test_absolute_colours():
  """'absolute': frame t's colour is sigmoid of its own channels, whatever
  frame 0's logits ('authors' adds them, and fails)."""
  first = gaussians_lib.frame0(
      jnp.full((1, 2, 14), 2.0), mean_bound=5., scale_max=1.,
      opacity_bias=0.)
  delta = jnp.full((1, 3, 2, 6), -1.0)
  g, _ = gaussians_lib.integrate(first, delta, delta_mean_bound=0.5,
                                 color_delta_form='absolute')
  np.testing.assert_allclose(g['colors'][:, 1:], jax.nn.sigmoid(-1.),
                             rtol=1e-6)
  np.testing.assert_allclose(g['colors'][:, 0], jax.nn.sigmoid(2.), rtol=1e-6)


def test_mae_position_tables():
  """The authors' sin-cos convention: cls row zero, then patch (r, c) with
  the COLUMN in the first half of the channels; time row 0 zero."""
  table = position_tables.mae_sincos_2d(3, 8)
  assert table.shape == (10, 8)
  np.testing.assert_array_equal(table[0], 0.)
  r, c = 1, 2
  row = table[1 + r * 3 + c]
  omega = 1 / 10000**(np.arange(2) / 2)
  np.testing.assert_allclose(row, np.concatenate(
      [np.sin(c * omega), np.cos(c * omega), np.sin(r * omega),
       np.cos(r * omega)]), atol=1e-7)
  time = position_tables.mae_sincos_time(4, 8)
  np.testing.assert_array_equal(time[0], 0.)
  np.testing.assert_allclose(time[2, 0], np.sin(2.), atol=1e-7)


def _encoder(positions='cls_tables'):
  cfg = test_models.tiny_config(encoder_positions=positions)
  enc = vit.make_encoder(cfg)
  video = test_models.random_video()
  params = enc.init(jax.random.key(0), video)
  return enc, params, video


def test_cls_tables_encoder():
  """The cls token runs through the blocks (changing it changes every
  output token) and is dropped after them; the tables get no gradient."""
  enc, params, video = _encoder()
  tables = params['params']['position_tables']
  assert set(tables) == {'cls_token', 'pos_embed', 'pos_embed_t'}
  assert 'time_embed' not in params['params']
  grid = test_models.S // test_models.P
  np.testing.assert_allclose(tables['pos_embed'], position_tables.mae_sincos_2d(
      grid, tables['cls_token'].shape[0]))
  out = enc.apply(params, video)
  assert out.shape[1] == test_models.T * test_models.L
  p2 = jax.tree.map(lambda x: x, params)
  p2['params']['position_tables']['cls_token'] = tables['cls_token'] + (
      jax.random.normal(jax.random.key(3), tables['cls_token'].shape))
  moved = jnp.abs(enc.apply(p2, video) - out).max(-1)
  assert float(moved.min()) > 1e-4

  def loss(p):
    return jnp.sum(enc.apply(p, video)**2)
  grads = jax.grad(loss)(params)['params']['position_tables']
  np.testing.assert_array_equal(grads['pos_embed'], 0.)
  np.testing.assert_array_equal(grads['pos_embed_t'], 0.)
  assert float(jnp.abs(grads['cls_token']).max()) > 0.
  with pytest.raises(ValueError, match='model.encoder_positions'):
    _encoder('learned')


def test_token_shuffle_order():
  """token_shuffle_seed permutes the visible tokens with the seed's fixed
  permutation and keeps ids_restore consistent; with the causal decoder the
  Gaussians depend on the order of the visible tokens, without it they do
  not (so comparing with the authors needs one explicit order)."""
  keep = jnp.broadcast_to(jnp.arange(6), (2, 6))
  ids = jnp.broadcast_to(jnp.arange(9), (2, 9))
  k2, i2 = mae.shuffle_visible(keep, ids, 3)
  perm = np.random.default_rng(3).permutation(6)
  np.testing.assert_array_equal(k2[0], perm)
  np.testing.assert_array_equal(np.asarray(i2)[0][np.asarray(k2[0])],
                                np.arange(6))
  num = test_models.T * test_models.L
  for causal in (True, False):
    model, params, _ = test_models.init_decoder(causal_decoder=causal)
    width = vit.decode_variant('tiny')['width']
    visible = jax.random.normal(jax.random.key(1), (1, num, width))
    keep_idx = jnp.arange(num)[None]
    order = np.random.default_rng(5).permutation(num)
    decode = jax.jit(lambda p, v, k: model.apply(
        p, v, keep_idx=k, method=model.decode)[0]['means'])
    diff = float(jnp.abs(decode(params, visible, keep_idx) - decode(
        params, visible[:, order], keep_idx[:, order])).max())
    assert diff > 1e-4 if causal else diff < 1e-5, (causal, diff)
  config = test_models.tiny_config(token_shuffle_seed=5, mask_ratio=0.0)
  model = models.create_model('vgmae', config)
  video = test_models.random_video(batch=1)
  got = jax.jit(lambda v: model.init_with_output(
      {'params': jax.random.key(0)}, v, train=False,
      method=model.encode_visible)[0][1])(video)
  np.testing.assert_array_equal(got[0],
                                np.random.default_rng(5).permutation(num))


def test_octave_features():
  """Per coordinate [sin(c 2^k pi) k<K, cos(c 2^k pi) k<K], (t, y, x)."""
  q = jnp.asarray([[[0.0, 0.25, 0.125]]])
  f = np.asarray(readout.octave_features(q, 3))[0, 0]
  assert f.shape == (18,)
  freqs = np.pi * 2.0**np.arange(3)
  np.testing.assert_allclose(f[6:9], np.sin(0.25 * freqs), atol=1e-6)
  np.testing.assert_allclose(f[15:18], np.cos(0.125 * freqs), atol=1e-6)


def test_authors_readout_layout():
  """Parameter names and shapes of the authors' head, frames as the time
  input (t = 1/3 of 4 frames is frame 1, a different output than t = 0)."""
  head = readout.Readout(4, num_heads=2, fourier_dim=8, fourier_form='octaves',
                         query_time='frames', query_hidden=16,
                         token_embed='token', norm_eps=1e-5,
                         mlp_residual=False)
  tokens = jnp.asarray(np.random.default_rng(0).standard_normal(
      (1, 4, 9, 32)), jnp.float32)
  q = jnp.asarray([[[0.0, 0.3, 0.6], [1 / 3, 0.3, 0.6]]], jnp.float32)
  params = head.init(jax.random.key(0), tokens, q)['params']
  assert params['token_pos_embed'].shape == (36, 32)
  assert params['query_hidden']['kernel'].shape == (24, 16)
  assert 'mlp_norm' not in params and 'token_time_embed' not in params
  out = head.apply({'params': params}, tokens, q)
  assert float(jnp.abs(out['tracks'][0, 0] - out['tracks'][0, 1]).max()) > 0
  with pytest.raises(ValueError, match=r"^readout.fourier_form: expected one "
                     r"of \('gaussian', 'octaves'\), got 'rff'"):
    readout.Readout(4, num_heads=2, fourier_form='rff').init(
        jax.random.key(0), tokens, q)
