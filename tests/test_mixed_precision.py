"""`model.dtype='bfloat16'` tracks the float32 run (docs/training.md, Memory).

The micro Video-GMAE (tests/tiny_configs.py: the tiny test config, 16x16,
2 frames, 8 Gaussians, with one 32-wide block per side so that the two CPU
compiles fit the time budget) is trained for STEPS steps twice from the same
initial state on the same batches, once with float32 blocks and once with
bfloat16 blocks. The bf16 loss must stay within LOSS_RTOL of the float32 loss
at every step, both runs must learn (the loss falls by MIN_DROP), the bf16
program must contain bf16 ops and the float32 one none (the dtype is not
ignored), and the parameters and the optimiser state of the bf16 run must
stay float32 throughout.
"""
import jax
import jax.numpy as jnp
import numpy as np

import tiny_configs
from vgmae_jax.train import losses
from vgmae_jax import models
from vgmae_jax.train import sharding
from vgmae_jax.train import train_state
from vgmae_jax.train import trainer

STEPS = 50
NUM_BATCHES = 4          # distinct batches, cycled
LOSS_RTOL = 0.01         # |loss_bf16 - loss_f32| <= 1 % of loss_f32, every step
                         # (measured: at most 0.04 %)
MIN_DROP = 0.2           # both runs end >= 20 % below their first loss


def _config(dtype):
  config = tiny_configs.micro_config(total_steps=STEPS, warmup_steps=5)
  with config.unlocked():
    config.model.dtype = dtype
  return config


def _batches(config):
  """NUM_BATCHES blocky random clips, each {'video': float32 [B, T, S, S, 3]}."""
  m = config.model
  rng = np.random.default_rng(0)
  out = []
  for _ in range(NUM_BATCHES):
    coarse = rng.random((config.batch_size, m.num_frames, 4, 4, 3))
    video = np.repeat(np.repeat(coarse, m.image_size // 4, 2),
                      m.image_size // 4, 3).astype(np.float32)
    out.append({'video': video})
  return out


def _assert_float32(state):
  for part in ('params', 'opt_state'):
    leaves = jax.tree_util.tree_leaves_with_path(getattr(state, part))
    assert leaves
    for path, leaf in leaves:
      if jnp.issubdtype(leaf.dtype, jnp.floating):
        assert leaf.dtype == jnp.float32, (part, jax.tree_util.keystr(path),
                                           leaf.dtype)


def _run(dtype, initial, mesh):
  """(per-step losses float [STEPS], final state, lowered program text)."""
  config = _config(dtype)
  model = models.create_model(config.model_name, config.model)
  tx, lr_fn = train_state.create_optimizer(config)
  abstract = train_state.abstract_train_state(config, mesh, model=model, tx=tx)
  _assert_float32(abstract)   # what this dtype's own init would create
  for want, got in zip(jax.tree.leaves(abstract), jax.tree.leaves(initial)):
    assert (want.shape, want.dtype) == (got.shape, got.dtype)
  shardings = jax.tree.map(lambda x: x.sharding, abstract)
  state = jax.device_put(initial.replace(tx=tx), shardings)  # donated below
  step_fn, _ = trainer.jit_steps(model, losses.LOSSES[config.model_name], lr_fn,
                               shardings, mesh)
  batches = [sharding.shard_batch(b, mesh) for b in _batches(config)]
  lowered = step_fn.lower(state, batches[0])
  compiled = lowered.compile(tiny_configs.FAST_CPU_COMPILE)
  found = []
  for step in range(STEPS):
    state, metrics = compiled(state, batches[step % NUM_BATCHES])
    found.append(metrics['loss'])
    if step == STEPS // 2:
      _assert_float32(state)
  return np.asarray(jax.device_get(found)), state, lowered.as_text()


def test_bfloat16_tracks_float32_and_keeps_float32_state():
  mesh = sharding.make_mesh(jax.devices()[:1])
  config = _config('float32')
  # One initial state for both runs (dtype does not change the param tree).
  initial = jax.device_get(train_state.create_train_state(
      config, jax.random.PRNGKey(0), mesh))
  loss32, _, text32 = _run('float32', initial, mesh)
  loss16, state16, text16 = _run('bfloat16', initial, mesh)
  assert np.all(np.isfinite(loss32)) and np.all(np.isfinite(loss16))
  assert 'bf16' in text16 and 'bf16' not in text32
  rel = np.abs(loss16 - loss32) / loss32
  print(f'loss f32 {loss32[0]:.4f} -> {loss32[-1]:.4f}, bf16 {loss16[0]:.4f} '
        f'-> {loss16[-1]:.4f}; max rel diff {rel.max():.4f} at step '
        f'{int(rel.argmax())}, mean {rel.mean():.4f}')
  for run in (loss32, loss16):
    assert run[-NUM_BATCHES:].mean() < (1 - MIN_DROP) * run[:NUM_BATCHES].mean(
    ), (run[:NUM_BATCHES], run[-NUM_BATCHES:])
  assert rel.max() <= LOSS_RTOL, (int(rel.argmax()), rel.max(), loss32,
                                  loss16)
  # bf16 rounding changes the loss (measured up to 4e-4 relative), far more
  # than float32 reduction order would (~1e-7).
  assert rel.max() > 1e-5
  _assert_float32(state16)
  assert int(state16.step) == STEPS
