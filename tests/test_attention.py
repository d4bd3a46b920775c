"""Tests for model.attention and model.remat (vgmae_jax.models.attention).

Every implementation that runs on CPU equals 'xla' to 1e-5 in outputs and in
gradients, with the decoder's token-level causal mask and locality bias; remat
policies change neither values nor gradients nor the parameter tree.
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import test_decoder_priors
import tiny_configs
from vgmae_jax.models import attention
from vgmae_jax.models import readout
from vgmae_jax import models

TOL = 1e-5


def qkv(b=2, sq=37, sk=37, h=3, d=8, seed=0):
  rng = np.random.default_rng(seed)
  return tuple(jnp.asarray(rng.standard_normal(shape), jnp.float32)
               for shape in ((b, sq, h, d), (b, sk, h, d), (b, sk, h, d)))


def structures(b=2, h=3, k=9, t=4, n=7, num_tokens=50, seed=0):
  """(CausalMask, QueryOnTokenBias) for S = k + t * n."""
  rng = np.random.default_rng(seed)
  mask = attention.CausalMask()
  table = jnp.asarray(rng.standard_normal((h, t * n, num_tokens)), jnp.float32)
  keep = np.stack([np.sort(rng.permutation(num_tokens)[:k]) for _ in range(b)])
  return mask, attention.QueryOnTokenBias(table, jnp.asarray(keep, jnp.int32))


def value_and_grads(name, q, k, v, **kw):
  def loss(q, k, v):
    out = attention.attend(name, q, k, v, **kw)
    return jnp.sum(out * jnp.cos(out)), out
  (_, out), grads = jax.jit(jax.value_and_grad(
      loss, argnums=(0, 1, 2), has_aux=True))(q, k, v)
  return out, grads


def assert_close(a, b, scale=1.):
  """Leaves equal to TOL, relative to `scale` (the leaf's size)."""
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y),
                               atol=TOL * scale, rtol=TOL)


@pytest.mark.parametrize('use_mask,use_bias', [
    (False, False), (True, False), (False, True), (True, True)])
def test_blockwise_equals_xla(use_mask, use_bias):
  """Chunks (8 x 5) that divide neither length: padding is exercised."""
  mask, bias = structures()
  q, k, v = qkv(sq=37, sk=37)
  kw = dict(mask=mask if use_mask else None, bias=bias if use_bias else None)
  ref = value_and_grads('xla', q, k, v, **kw)
  got = value_and_grads('blockwise', q, k, v, q_chunk=8, k_chunk=5, **kw)
  assert_close(ref, got)


def test_blockwise_dense_mask_bias_and_cross_attention():
  q, k, v = qkv(sq=13, sk=29)
  rng = np.random.default_rng(1)
  mask = jnp.asarray(rng.random((2, 1, 13, 29)) > 0.3)
  bias = jnp.asarray(rng.standard_normal((1, 3, 13, 29)), jnp.float32)
  for kw in ({}, dict(mask=mask, bias=bias)):
    assert_close(value_and_grads('xla', q, k, v, **kw),
                 value_and_grads('blockwise', q, k, v, q_chunk=4, k_chunk=8,
                                 **kw))


def test_structures_equal_the_dense_arrays():
  """The per-block mask/bias equal their dense arrays (the causal mask:
  torch's is_causal, lower-triangular with the diagonal)."""
  np.testing.assert_array_equal(attention.dense(attention.CausalMask(), 7, 7),
                                np.tril(np.ones((7, 7), bool))[None, None])
  _, bias = structures(b=2, h=3, k=9, t=4, n=7)
  table, keep = np.asarray(bias.table), np.asarray(bias.keep_idx)
  expected = np.zeros((2, 3, 37, 37), np.float32)
  for b in range(2):
    expected[b, :, 9:, :9] = table[:, :, keep[b]]
  np.testing.assert_array_equal(attention.dense(bias, 37, 37), expected)


def test_auto_picks_per_backend_and_size():
  big = attention.AUTO_XLA_MAX_SCORES + 1
  assert attention.resolve_attention('auto', 100, 100, backend='cpu') == 'xla'
  assert attention.resolve_attention('auto', big, 1, backend='cpu') == (
      'blockwise')
  assert attention.resolve_attention('auto', big, 1, backend='tpu') == (
      'blockwise')
  assert attention.resolve_attention(
      'auto', big, 1, jnp.bfloat16, backend='gpu') == 'cudnn'
  assert attention.resolve_attention(
      'auto', big, 1, jnp.float32, backend='gpu') == 'blockwise'


def test_bad_choices_name_the_choice_and_backend():
  with pytest.raises(ValueError, match=r"cudnn.*'cpu'"):
    attention.resolve_attention('cudnn', 4, 4, backend='cpu')
  with pytest.raises(ValueError, match='model.attention'):
    attention.resolve_attention('flash', 4, 4)
  cfg = test_decoder_priors.grid_config(attention='flash')
  with pytest.raises(ValueError, match='model.attention'):
    models.create_model('vgmae', cfg).init(
        {'params': jax.random.key(0), 'masking': jax.random.key(1)},
        test_decoder_priors.test_models.random_video(), train=False)
  with pytest.raises(ValueError, match='model.remat'):
    test_decoder_priors.apply_model(
        test_decoder_priors.grid_config(remat='all'),
        test_decoder_priors.test_models.random_video())


@pytest.mark.skipif(jax.default_backend() == 'gpu', reason='cuDNN exists')
def test_cudnn_on_cpu_fails_clearly():
  with pytest.raises(ValueError, match=r"attention='cudnn'.*backend is"):
    test_decoder_priors.apply_model(
        test_decoder_priors.grid_config(attention='cudnn'),
        test_decoder_priors.test_models.random_video())


def model_loss_and_grads(monkeypatch, **overrides):
  """Loss and parameter gradients of the tiny Video-GMAE training forward,
  with the causal decoder and the locality bias on."""
  monkeypatch.setattr(attention, 'Q_CHUNK', 16)
  monkeypatch.setattr(attention, 'K_CHUNK', 24)
  cfg = test_decoder_priors.grid_config(
      causal_decoder=True, decoder_locality=1.0, mask_ratio=0.75,
      head_init_scale=1.0, **overrides)
  model = models.create_model('vgmae', cfg)
  video = test_decoder_priors.test_models.random_video()
  rngs = {'params': jax.random.key(0), 'masking': jax.random.key(1)}
  params = jax.jit(functools.partial(model.init, train=False))(rngs, video)

  @jax.jit
  def loss_and_grads(params):
    def loss(params):
      # A loss on the Gaussians (the renderer is dead code for XLA, so the
      # compile stays small); every decoder output enters it.
      _, aux = model.apply(params, video, train=True,
                           rngs={'masking': jax.random.key(2)})
      g = aux['gaussians']
      return sum(jnp.mean(jnp.sin(3. * g[k])) for k in
                 ('means', 'scales', 'quats', 'opacities', 'colors'))
    return jax.value_and_grad(loss)(params)
  return loss_and_grads.lower(params).compile(
      tiny_configs.OPTIMIZED_CPU_COMPILE)(params)


_REFERENCE = {}


@pytest.mark.slow
@pytest.mark.parametrize('attention_name,remat', [
    ('blockwise', 'save_dots'), ('xla', 'full')])
def test_model_variants_equal_xla(monkeypatch, attention_name, remat):
  """Encoder + causal, locality-biased decoder: same loss and gradients and
  the same parameter tree (so checkpoints move between choices)."""
  if 'xla' not in _REFERENCE:   # the reference does not use the chunks
    _REFERENCE['xla'] = model_loss_and_grads(monkeypatch, attention='xla',
                                             remat='none')
  ref_loss, ref_grads = _REFERENCE['xla']
  loss, grads = model_loss_and_grads(monkeypatch, attention=attention_name,
                                     remat=remat)
  assert jax.tree.structure(grads) == jax.tree.structure(ref_grads)
  np.testing.assert_allclose(float(loss), float(ref_loss), rtol=TOL)
  # Gradients through 4 + 3 blocks: 1e-5 of the largest gradient entry
  # (float32 reassociation of the online softmax, measured 3e-5 absolute
  # on entries of up to ~10).
  largest = max(float(jnp.abs(g).max()) for g in jax.tree.leaves(ref_grads))
  assert_close(ref_grads, grads, scale=max(largest, 1.))


def test_readout_blockwise_equals_xla(monkeypatch):
  monkeypatch.setattr(attention, 'Q_CHUNK', 8)
  monkeypatch.setattr(attention, 'K_CHUNK', 16)
  rng = np.random.default_rng(0)
  tokens = jnp.asarray(rng.standard_normal((2, 3, 10, 32)), jnp.float32)
  queries = jnp.asarray(rng.random((2, 5, 3)), jnp.float32)
  outs = []
  for name in ('xla', 'blockwise'):
    head = readout.Readout(3, num_heads=4, attention=name)
    params = head.init(jax.random.key(0), tokens, queries)

    def loss(params, tokens):
      return jnp.sum(head.apply(params, tokens, queries)['tracks']**2)
    outs.append(jax.grad(loss, argnums=(0, 1))(params, tokens))
  assert_close(outs[0], outs[1])
