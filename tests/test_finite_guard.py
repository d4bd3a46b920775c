"""The finite-state guard: a non-finite update is never applied or saved.

Cases: lr = 1e30 resumed from a good checkpoint, an inf in one
parameter, a NaN gradient from one bad batch; in each the newest good
checkpoint survives and restores finite. Uses test_train's FakeDataset.
"""
import os

import jax
import numpy as np
import optax
import pytest

from vgmae_jax import models
from vgmae_jax.train import checkpointing
from vgmae_jax.train import finite_guard
from vgmae_jax.train import losses
from vgmae_jax.train import metric_writers
from vgmae_jax.train import sharding
from vgmae_jax.train import train_state
from vgmae_jax.train import trainer

import tiny_configs
from test_train import fake_pipeline  # pylint: disable=unused-import
from test_train import fake_video


def _finite(tree):
  return all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(tree))


def _restore(config, workdir):
  with checkpointing.Checkpointer(os.path.join(workdir, 'checkpoints'),
                                  read_only=True) as ckpt:
    steps = ckpt.all_steps()
    state, _ = ckpt.restore(train_state.abstract_train_state(
        config, sharding.make_mesh()))
  return steps, state


def test_codes_and_messages():
  assert finite_guard.describe(1) == 'loss'
  assert finite_guard.describe(6) == 'gradients and parameters'
  assert finite_guard.describe(7) == 'loss, gradients and parameters'
  code = finite_guard.nonfinite_code(
      np.float32(1.0), {'a': np.ones(3, np.float32)},
      {'b': np.asarray([1.0, np.inf], np.float32)})
  assert float(code) == finite_guard.PARAMS
  monitor = finite_guard.Monitor('skip', max_consecutive=1)
  rows = [{'nonfinite': 0.0}, {'nonfinite': 2.0}, {'nonfinite': 0.0},
          {'nonfinite': 4.0}]
  assert monitor.observe(rows, 5, lambda: 'hint') == [rows[0], rows[2]]
  assert monitor.skipped == 2
  # The run of skips carries over windows: step 8 + step 10 = 2 > 1.
  with pytest.raises(FloatingPointError,
                     match=r'^Non-finite loss at step 10: 2 consecutive.*hint'):
    monitor.observe([{'nonfinite': 1.0}, {'nonfinite': 1.0}], 10,
                    lambda: 'hint')
  with pytest.raises(ValueError, match='on_nonfinite'):
    finite_guard.Monitor('ignore')


@pytest.mark.slow
def test_train_step_never_applies_a_nonfinite_update(tmp_path):
  """An inf parameter and a NaN batch: params/opt_state stay, step advances."""
  config = tiny_configs.tiny_config()
  model = models.create_model(config.model_name, config.model)
  tx, lr_fn = train_state.create_optimizer(config)
  mesh = sharding.make_mesh(jax.devices()[:1])
  state = train_state.create_train_state(config, jax.random.PRNGKey(0), mesh,
                                         model=model, tx=tx)
  step = jax.jit(lambda s, b: trainer.train_step(
      s, b, model=model, loss_fn=losses.LOSSES['vgmae'], lr_fn=lr_fn))
  good = {'video': fake_video(config, 0)}
  new, metrics = step(state, good)
  assert float(metrics['nonfinite']) == 0
  assert any(not np.array_equal(a, b) for a, b in zip(
      jax.tree.leaves(new.params), jax.tree.leaves(state.params)))
  # One parameter array gets an inf.
  flat = jax.tree_util.tree_leaves_with_path(state.params)
  path0 = flat[-1][0]
  broken = state.replace(params=jax.tree_util.tree_map_with_path(
      lambda p, x: x.at[(0,) * x.ndim].set(np.inf) if p == path0 else x,
      state.params))
  new, metrics = step(broken, good)
  assert int(metrics['nonfinite']) & finite_guard.PARAMS
  assert int(new.step) == 1
  for a, b in zip(jax.tree.leaves((new.params, new.opt_state)),
                  jax.tree.leaves((broken.params, broken.opt_state))):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  # One bad batch: NaN pixel -> NaN loss and gradients.
  new, metrics = step(state, {'video': fake_video(config, 0, nan=True)})
  assert int(metrics['nonfinite']) & (finite_guard.LOSS | finite_guard.GRADS)
  for a, b in zip(jax.tree.leaves((new.params, new.opt_state)),
                  jax.tree.leaves((state.params, state.opt_state))):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  # The checkpointer refuses the broken state; the finite one survives keep=1.
  with checkpointing.Checkpointer(str(tmp_path / 'ckpt'), keep=1) as ckpt:
    ckpt.save(1, state)
    ckpt.wait_until_finished()
    with pytest.raises(FloatingPointError, match='Refusing to save step 2: 1 '
                       r'of \d+ state arrays are non-finite.*step 1'):
      ckpt.save(2, broken)
    assert ckpt.all_steps() == [1]


@pytest.mark.slow
def test_lr_1e30_from_good_checkpoint_stops_and_keeps_it(tmp_path,
                                                         fake_pipeline):
  config = tiny_configs.tiny_config(total_steps=4, checkpoint_every=2,
                                    keep_checkpoints=1)
  workdir = str(tmp_path)
  trainer.train_and_evaluate(config, workdir, stop_at_step=2)
  bad = tiny_configs.tiny_config(total_steps=8, checkpoint_every=1,
                                 keep_checkpoints=1, lr=1e30, log_every=4)
  with pytest.raises(FloatingPointError, match=(
      r"^Non-finite .*parameters at step \d+ \(config.on_nonfinite='stop'\)"
      r'.*newest verified checkpoint is step \d+ in ')) as info:
    trainer.train_and_evaluate(bad, workdir)
  assert '\n' not in str(info.value)
  steps, state = _restore(config, workdir)
  assert len(steps) == 1 and int(state.step) == steps[0] >= 2
  assert _finite(state)


@pytest.mark.slow
def test_nan_batches_skipped_not_logged_not_saved(tmp_path, fake_pipeline):
  fake_pipeline['nan_from'] = 2  # batches 2, 3 (steps 3, 4) have a NaN pixel
  config = tiny_configs.tiny_config(
      total_steps=5, checkpoint_every=1, keep_checkpoints=1, log_every=4,
      on_nonfinite='skip', max_nonfinite_skips=2)
  workdir = str(tmp_path)
  state = trainer.train_and_evaluate(config, workdir, stop_at_step=4)
  assert int(state.step) == 4 and _finite(state)
  rows = [r for r in metric_writers.read_jsonl(
      os.path.join(workdir, 'metrics.jsonl')) if 'loss' in r]
  assert [r['step'] for r in rows] == [4]
  assert rows[0]['skipped_steps'] == 2 and np.isfinite(rows[0]['loss'])
  steps, restored = _restore(config, workdir)
  assert steps == [4] and _finite(restored)
  # Params at step 4 are those after step 2: the bad updates were dropped.
  for a, b in zip(jax.tree.leaves(restored.params),
                  jax.tree.leaves(state.params)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _one_pass(tx, loss, grads, params, opt_state):
  """The update computed once, then `keep_if_nonfinite` (the reference)."""
  updates, new_opt_state = tx.update(grads, opt_state, params)
  new_params = optax.apply_updates(params, updates)
  code = finite_guard.nonfinite_code(loss, grads, new_params)
  params, opt_state = finite_guard.keep_if_nonfinite(
      code, (params, opt_state), (new_params, new_opt_state))
  return params, opt_state, optax.global_norm(updates), code


@pytest.mark.parametrize('bad', ['none', 'grads', 'params', 'loss'])
def test_guarded_update_equals_one_pass(bad):
  config = tiny_configs.tiny_config()
  tx, _ = train_state.create_optimizer(config)
  rng = np.random.default_rng(0)
  params = {'w': rng.standard_normal((5, 4)).astype(np.float32),
            'b': rng.standard_normal(4).astype(np.float32)}
  grads = jax.tree.map(lambda p: np.float32(0.3) * p, params)
  opt_state = tx.init(params)
  opt_state = tx.update(grads, opt_state, params)[1]   # non-zero moments
  loss = np.float32(np.nan if bad == 'loss' else 1.0)
  if bad == 'grads':
    grads['w'][1, 2] = np.nan
  if bad == 'params':
    params['b'][0] = np.inf
  got = jax.jit(finite_guard.guarded_update, static_argnums=0)(
      tx, loss, grads, params, opt_state)
  want = jax.jit(_one_pass, static_argnums=0)(tx, loss, grads, params,
                                              opt_state)
  assert (float(got[3]) == 0) == (bad == 'none')
  # Equal up to XLA's fusion choices (measured: 1 float32 ulp).
  for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6)


def test_guarded_update_does_not_hold_two_states():
  """Compiled temporaries with the state donated (as the train step does):
  the one-pass select keeps the new params and moments beside the old."""
  config = tiny_configs.tiny_config()
  tx, _ = train_state.create_optimizer(config)
  params = {f'w{i}': jax.ShapeDtypeStruct((256, 1024), np.float32)
            for i in range(4)}
  opt_state = jax.eval_shape(tx.init, params)

  def temp_bytes(fn):
    def step(params, opt_state, grads):
      loss = sum(jax.numpy.sum(g) for g in jax.tree.leaves(grads))
      return fn(tx, loss, grads, params, opt_state)
    compiled = jax.jit(step, donate_argnums=(0, 1)).lower(
        params, opt_state, params).compile()
    return compiled.memory_analysis().temp_size_in_bytes

  one_pass = temp_bytes(_one_pass)
  guarded = temp_bytes(finite_guard.guarded_update)
  param_bytes = 4 * 256 * 1024 * 4
  assert guarded < one_pass - param_bytes, (guarded, one_pass)


def test_clip_by_global_norm_matches_optax():
  """The multiply form of the clip: same state, values within 2 ulp."""
  rng = np.random.default_rng(1)
  grads = {'w': rng.standard_normal((64, 32)).astype(np.float32),
           'b': rng.standard_normal(32).astype(np.float32)}
  norm = float(optax.global_norm(grads))
  for max_norm in (0.1 * norm, 10 * norm):     # clipped, unchanged
    ours = train_state.clip_by_global_norm(max_norm)
    ref = optax.clip_by_global_norm(max_norm)
    assert ours.init(grads) == ref.init(grads)
    got = jax.jit(lambda g: ours.update(g, None)[0])(grads)
    want = jax.jit(lambda g: ref.update(g, None)[0])(grads)
    for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
      np.testing.assert_allclose(x, y, rtol=2.5e-7)


def test_guarded_update_stores_no_update_tree():
  """Compiled temporaries of the clipped AdamW update with the state donated
  and the gradients an argument (as in the train step): under half the
  gradients (measured: one leaf, 1.05 MB of 4.19). optax's clip (a divide
  that XLA does not duplicate into the two moments) and two reductions over
  the update (norm, finiteness) stored full trees (6.29 MB before both
  changes, 4.20 with optax's clip alone; large: docs/training.md)."""
  config = tiny_configs.tiny_config()
  assert config.grad_clip > 0
  tx, _ = train_state.create_optimizer(config)
  params = {f'w{i}': jax.ShapeDtypeStruct((256, 1024), np.float32)
            for i in range(4)}
  opt_state = jax.eval_shape(tx.init, params)

  def step(params, opt_state, grads):
    loss = sum(jax.numpy.sum(g) for g in jax.tree.leaves(grads))
    return finite_guard.guarded_update(tx, loss, grads, params, opt_state)
  compiled = jax.jit(step, donate_argnums=(0, 1)).lower(
      params, opt_state, params).compile()
  temp = compiled.memory_analysis().temp_size_in_bytes
  assert temp < 4 * 256 * 1024 * 4 / 2, temp
