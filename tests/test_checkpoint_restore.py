"""A restore brings back every leaf of a state whose optimiser has stepped.

The state is stepped (AdamW moments and counters non-zero, params moved,
step and data position advanced) before saving, so a restore that drops or
zeroes any of them fails here.
"""
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from vgmae_jax.train import checkpointing
from vgmae_jax.train import sharding
from vgmae_jax.train import train_state

import tiny_configs


def _stepped_state(config, mesh, steps=3):
  state = train_state.create_train_state(config, jax.random.PRNGKey(7), mesh)
  state = jax.device_get(state)
  rng = np.random.RandomState(0)
  params, opt_state = state.params, state.opt_state
  for _ in range(steps):
    grads = jax.tree.map(
        lambda p: jnp.asarray(rng.randn(*np.shape(p)), p.dtype), params)
    updates, opt_state = state.tx.update(grads, opt_state, params)
    params = optax.apply_updates(params, updates)
  return state.replace(step=jnp.asarray(steps, jnp.int32), params=params,
                       opt_state=opt_state)


def _leaves(tree):
  return {jax.tree_util.keystr(p): np.asarray(x)
          for p, x in jax.tree_util.tree_leaves_with_path(tree)}


def _assert_same(a, b):
  la, lb = _leaves(a), _leaves(b)
  assert la.keys() == lb.keys()
  for key in la:
    np.testing.assert_array_equal(la[key], lb[key], err_msg=key)


@pytest.mark.slow
def test_stepped_state_restores_leaf_for_leaf(tmp_path):
  config = tiny_configs.tiny_config(total_steps=10)
  mesh = sharding.make_mesh(jax.devices()[:1])
  state = _stepped_state(config, mesh)
  leaves = _leaves(state.opt_state)
  moments = [v for k, v in leaves.items() if '.mu' in k or '.nu' in k]
  counts = [v for k, v in leaves.items() if 'count' in k]
  assert moments and all(np.abs(m).sum() > 0 for m in moments)
  assert counts and all(int(c) == 3 for c in counts)
  with checkpointing.Checkpointer(str(tmp_path / 'ckpt'), keep=2) as ckpt:
    ckpt.save(3, state, config=config, data_position=3)
  with checkpointing.Checkpointer(str(tmp_path / 'ckpt'),
                                  read_only=True) as ckpt:
    restored, meta = ckpt.restore(
        train_state.abstract_train_state(config, mesh))
  assert meta['data']['start_step'] == 3 and meta['step'] == 3
  _assert_same(state, restored)   # params, mu, nu, counts, step, rng
  assert int(restored.step) == 3
  np.testing.assert_array_equal(restored.rng, state.rng)
  # The comparison sees a restore that zeroes the moments.
  zeroed = restored.replace(opt_state=jax.tree_util.tree_map_with_path(
      lambda p, x: jnp.zeros_like(x) if '.mu' in jax.tree_util.keystr(p)
      else x, restored.opt_state))
  with pytest.raises(AssertionError):
    _assert_same(state, zeroed)
