"""Tests for model.scan_layers (vgmae_jax.models.layer_scan).

The scanned blocks use the unrolled blocks' parameter tree and give their
outputs and gradients (to float rounding) for every remat policy, with the
decoder's structured mask and bias; with remat the compiled backward keeps
one layer's recomputed activations live instead of every layer's.
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import test_attention
from configs import pretrain
from vgmae_jax.models import attention
from vgmae_jax.models import layer_scan
from vgmae_jax.models import vit

import tiny_configs


def transformer(scan, remat='none', depth=3, width=16, dropout=0.,
                name='xla'):
  return vit.Transformer(depth, num_heads=2, mlp_dim=4 * width,
                         dropout=dropout, attention=name, remat=remat,
                         scan_layers=scan)


def loss_and_grads(module, params, x, mask=None, bias=None, train=False,
                   rngs=None):
  def loss(params, x):
    y = module.apply(params, x, mask, train=train, bias=bias, rngs=rngs)
    return jnp.sum(y * jnp.cos(y))
  return jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))(params, x)


def test_stack_trees():
  trees = [{'a': jnp.full((2,), i), 'b': (jnp.ones(()) * i,)} for i in
           range(3)]
  stacked = layer_scan.stack_trees(trees)
  np.testing.assert_array_equal(stacked['a'][:, 0], [0, 1, 2])
  assert stacked['b'][0].shape == (3,)


@pytest.mark.parametrize('remat', ['none', 'full', 'save_dots'])
def test_scan_equals_unrolled(remat):
  x = jnp.asarray(np.random.default_rng(0).standard_normal((2, 9, 16)),
                  jnp.float32)
  ref = transformer(False)
  params = tiny_configs.init_params(ref, jax.random.key(0), x, train=False)
  # init always unrolls, so both build the same parameters.
  scanned_params = tiny_configs.init_params(transformer(True, remat),
                                            jax.random.key(0), x, train=False)
  assert jax.tree.structure(params) == jax.tree.structure(scanned_params)
  test_attention.assert_close(params, scanned_params)
  want = loss_and_grads(ref, params, x)
  got = loss_and_grads(transformer(True, remat), params, x)
  test_attention.assert_close(want, got, scale=10.)


def test_scan_with_structured_mask_and_bias(monkeypatch):
  """The decoder's CausalMask / QueryOnTokenBias inside the scan."""
  monkeypatch.setattr(attention, 'Q_CHUNK', 8)
  monkeypatch.setattr(attention, 'K_CHUNK', 16)
  k, t, n, heads = 5, 3, 4, 2
  mask = attention.CausalMask()
  rng = np.random.default_rng(1)
  table = jnp.asarray(rng.standard_normal((heads, t * n, 20)), jnp.float32)
  keep = np.stack([np.sort(rng.permutation(20)[:k]) for _ in range(2)])
  bias = attention.QueryOnTokenBias(table, jnp.asarray(keep, jnp.int32))
  x = jnp.asarray(rng.standard_normal((2, k + t * n, 16)), jnp.float32)
  ref = transformer(False, name='blockwise')
  params = tiny_configs.init_params(ref, jax.random.key(0), x, mask,
                                    train=False, bias=bias)
  want = loss_and_grads(ref, params, x, mask, bias)
  got = loss_and_grads(transformer(True, 'full', name='blockwise'), params,
                       x, mask, bias)
  test_attention.assert_close(want, got, scale=10.)


def test_scan_dropout_draws_per_layer():
  x = jnp.asarray(np.random.default_rng(2).standard_normal((2, 9, 16)),
                  jnp.float32)
  module = transformer(True, 'full', dropout=0.5)
  params = tiny_configs.init_params(module, jax.random.key(0), x, train=False)
  y = [module.apply(params, x, train=True,
                    rngs={'dropout': jax.random.key(s)}) for s in (0, 1)]
  assert np.all(np.isfinite(np.asarray(y[0])))
  assert not np.allclose(np.asarray(y[0]), np.asarray(y[1]))
  # train=False ignores dropout: equal to the unrolled blocks.
  want = transformer(False, dropout=0.5).apply(params, x, train=False)
  np.testing.assert_allclose(
      np.asarray(module.apply(params, x, train=False)), np.asarray(want),
      atol=1e-5)


def test_config_option_picks_the_transformers():
  cfg = pretrain.get_config('tiny').model
  assert not vit.block_options(cfg, 'decoder')['scan_layers']
  with cfg.unlocked():
    cfg.scan_layers = 'decoder'
  assert vit.block_options(cfg, 'decoder')['scan_layers']
  assert not vit.make_encoder(cfg).scan_layers
  with cfg.unlocked():
    cfg.scan_layers = 'all'
  assert vit.make_encoder(cfg).scan_layers
  with cfg.unlocked():
    cfg.scan_layers = 'yes'
  with pytest.raises(ValueError, match='model.scan_layers'):
    vit.block_options(cfg)


def temp_bytes(scan):
  """Compiled temporaries of a remat'd 4-block value_and_grad (CPU)."""
  module = transformer(scan, 'full', depth=4, width=64)
  x = jax.ShapeDtypeStruct((1, 512, 64), jnp.float32)
  params = jax.eval_shape(functools.partial(module.init, train=False),
                          jax.random.key(0), x)
  def loss(params, x):
    return jnp.sum(module.apply(params, x, train=False)**2)
  compiled = jax.jit(jax.grad(loss)).lower(params, x).compile()
  return compiled.memory_analysis().temp_size_in_bytes


@pytest.mark.skipif(jax.default_backend() != 'cpu', reason='CPU schedule')
def test_scan_keeps_one_layer_of_recomputed_activations():
  unrolled, scanned = temp_bytes(False), temp_bytes(True)
  # One block's MLP activations are [512, 256] floats = 0.5 MB.
  assert scanned < 0.75 * unrolled, (scanned, unrolled)


@pytest.mark.slow
@pytest.mark.parametrize('scan', ['decoder', 'all'])
def test_model_scan_equals_unrolled(monkeypatch, scan):
  """The tiny Video-GMAE (causal, locality-biased decoder, blockwise
  attention, remat 'full'): the loss and parameter gradients of xla/none."""
  ref_loss, ref_grads = test_attention.model_loss_and_grads(
      monkeypatch, attention='xla', remat='none')
  loss, grads = test_attention.model_loss_and_grads(
      monkeypatch, attention='blockwise', remat='full', scan_layers=scan)
  assert jax.tree.structure(grads) == jax.tree.structure(ref_grads)
  np.testing.assert_allclose(float(loss), float(ref_loss),
                             rtol=test_attention.TOL)
  largest = max(float(jnp.abs(g).max()) for g in jax.tree.leaves(ref_grads))
  test_attention.assert_close(ref_grads, grads, scale=max(largest, 1.))


def test_bad_scan_layers_names_the_field():
  config = pretrain.get_config('tiny').model
  with config.unlocked():
    config.scan_layers = 'encoder'
  with pytest.raises(ValueError, match=r"^model.scan_layers: expected one of "
                     r"\('none', 'decoder', 'all'\), got 'encoder'$"):
    vit.block_options(config)
