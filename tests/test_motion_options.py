"""Tests for the motion-learning options: coarse-to-fine loss, the delta
head's own learning rate, the delta-kernel rescale after init_from."""
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from configs import pretrain as pretrain_config
from vgmae_jax.train import delta_head
from vgmae_jax.train import losses
from vgmae_jax.train import train_state


def test_pyramid_mse_one_level_is_mse_and_levels_average():
  rng = np.random.default_rng(0)
  a = jnp.asarray(rng.random((2, 3, 8, 8, 3)), jnp.float32)
  b = jnp.asarray(rng.random((2, 3, 8, 8, 3)), jnp.float32)
  np.testing.assert_allclose(losses.pyramid_mse(a, b, 1),
                             jnp.mean((a - b)**2), rtol=1e-6)
  pooled = lambda v: v.reshape(2, 3, 4, 2, 4, 2, 3).mean((3, 5))
  expected = 0.5 * (jnp.mean((a - b)**2) + jnp.mean((pooled(a) - pooled(b))**2))
  np.testing.assert_allclose(losses.pyramid_mse(a, b, 2), expected, rtol=1e-6)
  with pytest.raises(ValueError, match='loss_pyramid_levels'):
    losses.pyramid_mse(a, b, 0)
  with pytest.raises(ValueError, match='divisible'):
    losses.avg_pool_frames(a[..., :7, :, :], 2)


def _blob(x0):
  """A 1-pixel-wide bright square at column x0 on a 16x16 image, [1,1,16,16,3]."""
  u = jnp.arange(16.) + 0.5
  img = jnp.exp(-0.5 * ((u[None, :] - x0) / 0.7)**2) * jnp.ones((16, 1))
  return jnp.broadcast_to(img[None, None, :, :, None], (1, 1, 16, 16, 3))


def test_coarse_to_fine_loss_pulls_a_far_misplaced_blob():
  # A blob 5 px from its target: the plain MSE gradient w.r.t. its position
  # is ~0 (no overlap), the 3-level pyramid's points toward the target.
  target = _blob(3.0)
  grad = lambda levels: jax.grad(
      lambda x: losses.pyramid_mse(_blob(x), target, levels))(8.0)
  plain, coarse = float(grad(1)), float(grad(3))
  assert coarse > 1e-4                # descent moves x toward 3
  assert coarse > 100 * abs(plain)


def test_loss_fn_binds_levels_and_keeps_full_res_metric():
  cfg = pretrain_config.get_config().model
  cfg.loss_pyramid_levels = 2
  assert cfg.flow_loss_weight == 0 and cfg.gaussian_motion_weight == 0
  fn = losses.make_loss_fn('vgmae', cfg)
  rng = np.random.default_rng(1)
  render = jnp.asarray(rng.random((1, 2, 4, 4, 3)), jnp.float32)
  video = jnp.asarray(rng.random((1, 2, 4, 4, 3)), jnp.float32)
  loss, metrics = fn({'render': render}, {}, {'video': video})
  np.testing.assert_allclose(loss, losses.pyramid_mse(render, video, 2),
                             rtol=1e-6)
  np.testing.assert_allclose(metrics['loss_rgb'], jnp.mean((render - video)**2),
                             rtol=1e-6)
  with pytest.raises(ValueError, match='loss_pyramid_levels'):
    cfg.loss_pyramid_levels = 0
    losses.make_loss_fn('vgmae', cfg)


def _opt_config(mult):
  return ml_collections.ConfigDict(dict(
      lr=1e-2, warmup_steps=0, total_steps=10,
      weight_decay=0.5, b1=0.9, b2=0.95, grad_clip=0.0, delta_lr_mult=mult))


def test_delta_lr_mult_scales_delta_head_updates_without_weight_decay():
  params = {'delta_head': {'kernel': jnp.ones((3, 6))},
            'gaussian_head': {'kernel': jnp.ones((3, 14))}}
  zero = jax.tree.map(jnp.zeros_like, params)
  grads = jax.tree.map(jnp.ones_like, params)
  tx1, _ = train_state.create_optimizer(_opt_config(1.0))
  tx5, _ = train_state.create_optimizer(_opt_config(5.0))
  up1, _ = tx1.update(grads, tx1.init(params), params)
  up5, _ = tx5.update(grads, tx5.init(params), params)
  # Other params: unchanged behaviour.
  np.testing.assert_allclose(up5['gaussian_head']['kernel'],
                             up1['gaussian_head']['kernel'], rtol=1e-6)
  # Delta head: 5x the Adam step and no weight decay (a zero gradient
  # leaves it where it is).
  np.testing.assert_allclose(up5['delta_head']['kernel'], -5e-2, rtol=1e-4)
  still, _ = tx5.update(zero, tx5.init(params), params)
  np.testing.assert_allclose(still['delta_head']['kernel'], 0., atol=1e-12)
  assert float(jnp.abs(still['gaussian_head']['kernel']).max()) > 0
  with pytest.raises(ValueError, match='delta_lr_mult'):
    train_state.create_optimizer(_opt_config(0.0))


def test_scale_delta_head_touches_only_delta_kernels():
  params = {'delta_head': {'kernel': jnp.full((2, 6), 2.)},
            'decoder': {'delta_head_like': jnp.ones(3)},
            'gaussian_head': {'kernel': jnp.ones((2, 14))}}
  out = delta_head.scale_delta_head(params, 0.25)
  np.testing.assert_allclose(out['delta_head']['kernel'], 0.5)
  np.testing.assert_allclose(out['gaussian_head']['kernel'], 1.)
  np.testing.assert_allclose(out['decoder']['delta_head_like'], 1.)
