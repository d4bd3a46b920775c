"""Tests for gradient accumulation (vgmae_jax/train/grad_accum.py)."""
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import tiny_configs
from vgmae_jax import models
from vgmae_jax.train import grad_accum
from vgmae_jax.train import losses
from vgmae_jax.train import sharding
from vgmae_jax.train import train_state
from vgmae_jax.train import trainer


def test_value_and_grad_equals_the_full_batch():
  rng = np.random.default_rng(0)
  batch = {'x': jnp.asarray(rng.standard_normal((8, 3)), jnp.float32),
           'y': jnp.asarray(rng.standard_normal((8,)), jnp.float32)}
  params = {'w': jnp.asarray([0.5, -1., 2.]), 'b': jnp.asarray(0.3)}

  def loss_fn(p, mb, index):
    del index
    err = mb['x'] @ p['w'] + p['b'] - mb['y']
    return jnp.mean(err**2), {'mae': jnp.mean(jnp.abs(err))}
  full = grad_accum.value_and_grad(loss_fn, params, batch, 1)
  for steps in (2, 4):
    got = grad_accum.value_and_grad(loss_fn, params, batch, steps)
    np.testing.assert_allclose(got[0][0], full[0][0], rtol=1e-6)
    for a, b in zip(jax.tree.leaves(got[1]), jax.tree.leaves(full[1])):
      np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)


def test_check_batch_says_what_does_not_divide():
  assert grad_accum.check_batch(128, 4, 8) == 32
  with pytest.raises(ValueError, match=r'grad_accum_steps x devices = 3 x '
                                       r'4 = 12, got batch_size=8'):
    grad_accum.check_batch(8, 3, 4)
  with pytest.raises(ValueError, match='grad_accum_steps'):
    grad_accum.check_batch(8, 0, 1)


def test_train_step_accumulated_equals_full_batch():
  """Tiny Video-GMAE, nothing masked (so the masks do not depend on how the
  batch is split): 1 x 8 clips and 4 x 2 clips give the same update."""
  config = tiny_configs.tiny_config()
  with config.unlocked():
    config.model.mask_ratio = 0.
  model = models.create_model(config.model_name, config.model)
  lr_fn = train_state.create_learning_rate_fn(config)
  tx = optax.chain(optax.clip_by_global_norm(config.grad_clip),
                   optax.sgd(1.0))
  mesh = sharding.make_mesh(jax.devices()[:1])
  m = config.model
  batch = {'video': np.random.default_rng(0).random(
      (8, m.num_frames, m.image_size, m.image_size, 3), dtype=np.float32)}
  results = []
  for steps in (1, 4):
    state = train_state.create_train_state(config, jax.random.PRNGKey(0), mesh,
                                           model=model, tx=tx)
    step_fn, _ = trainer.jit_steps(model, losses.LOSSES['vgmae'], lr_fn,
                                   jax.tree.map(lambda x: x.sharding, state),
                                   mesh, grad_accum_steps=steps)
    new_state, metrics = step_fn(state, sharding.shard_batch(batch, mesh))
    results.append(jax.device_get((new_state.params, metrics)))
  (p1, m1), (p4, m4) = results
  np.testing.assert_allclose(m1['loss'], m4['loss'], rtol=1e-5)
  np.testing.assert_allclose(m1['l2_grads'], m4['l2_grads'], rtol=1e-4)
  for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(p4)):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
