"""Trainer tests: device-count invariance, resume, NaN stop, SIGTERM, e2e.

Most loop tests use a FakeDataset (deterministic per step index, resumable by
start_step) patched into `vgmae_jax.data.input_pipeline`, and the real
Video-GMAE model at its smallest (16x16, 2 frames, 8 Gaussians);
`test_train_and_evaluate_synthetic` runs the real synthetic pipeline.
"""
import functools
import importlib
import json
import os
import signal
import sys
import types

import jax
import numpy as np
import optax
import pytest

from vgmae_jax.evals import post_training
from vgmae_jax import models
from vgmae_jax.train import checkpointing
from vgmae_jax.train import interruptions
from vgmae_jax.train import losses
from vgmae_jax.train import metric_writers
from vgmae_jax.train import run_status
from vgmae_jax.train import sharding
from vgmae_jax.train import train_state
from vgmae_jax.train import trainer

import tiny_configs


tiny_config = tiny_configs.tiny_config


def fake_video(config, index, nan=False):
  """Deterministic clip batch number `index`: [B, T, H, W, 3] in [0, 1]."""
  m = config.model
  rng = np.random.RandomState(1000 + index)
  colors = rng.rand(config.batch_size, 1, 1, 1, 3)
  ramp = np.linspace(0, 1, m.image_size)[None, None, None, :, None]
  video = np.clip(colors * 0.7 + 0.3 * ramp * rng.rand(
      config.batch_size, m.num_frames, 1, 1, 1), 0, 1)
  video = np.broadcast_to(video, (config.batch_size, m.num_frames,
                                  m.image_size, m.image_size, 3))
  video = video.astype(np.float32)
  if nan:
    video = video.copy()
    video[0, 0, 0, 0, 0] = np.nan
  return video


@pytest.fixture
def fake_pipeline(monkeypatch):
  """Patches create_pretrain_iterator/create_eval_clips; returns call log."""
  calls = {'start_steps': [], 'nan_from': None}

  def create_pretrain_iterator(config, *, split, seed, process_index,
                               process_count, start_step):
    del split, seed, process_index
    calls['start_steps'].append(start_step)

    def gen():
      step = start_step
      while True:
        nan = calls['nan_from'] is not None and step >= calls['nan_from']
        video = fake_video(config, step, nan)
        n = config.batch_size // process_count
        yield {'video': video[:n]}
        step += 1
    return gen()

  def create_eval_clips(config, num_clips):
    return fake_video(config, 10_000)[:num_clips]

  try:
    module = importlib.import_module('vgmae_jax.data.input_pipeline')
  except ImportError:
    module = types.ModuleType('vgmae_jax.data.input_pipeline')
    monkeypatch.setitem(sys.modules, module.__name__, module)
    monkeypatch.setattr(importlib.import_module('vgmae_jax.data'),
                        'input_pipeline', module, raising=False)
  monkeypatch.setattr(module, 'create_pretrain_iterator',
                      create_pretrain_iterator, raising=False)
  monkeypatch.setattr(module, 'create_eval_clips', create_eval_clips,
                      raising=False)
  return calls


def _train_rows(workdir):
  rows = metric_writers.read_jsonl(os.path.join(workdir, 'metrics.jsonl'))
  return [r for r in rows if 'loss' in r]


def _opt_counts(state):
  """All optax step counters in the state (AdamW count, schedule count)."""
  counts = []
  for path, leaf in jax.tree_util.tree_leaves_with_path(state.opt_state):
    if 'count' in jax.tree_util.keystr(path):
      counts.append(int(leaf))
  return counts


def test_optimizer_schedule_and_decay_mask():
  config = tiny_config(total_steps=10, warmup_steps=4, lr=1.0)
  lr_fn = train_state.create_learning_rate_fn(config)
  lrs = [float(lr_fn(s)) for s in range(11)]
  np.testing.assert_allclose(lrs[:4], [0.25, 0.5, 0.75, 1.0], rtol=1e-6)
  assert lrs[4] == pytest.approx(1.0)
  assert lrs[10] == pytest.approx(0.0, abs=1e-7)
  assert lrs[7] == pytest.approx(0.5)  # half-way through the cosine
  assert all(a >= b for a, b in zip(lrs[4:], lrs[5:]))
  # The closed form of the docstring (the hand-written schedule it replaced).
  for warmup, total in ((4, 10), (0, 5), (1, 3), (3, 3)):
    config = tiny_config(total_steps=total, warmup_steps=warmup, lr=3e-4)
    steps = np.arange(total + 2)
    progress = np.clip((steps - warmup) / max(1, total - warmup), 0, 1)
    want = np.where(
        steps < warmup, 3e-4 * (steps + 1) / max(1, warmup),
        3e-4 * 0.5 * (1 + np.cos(np.pi * progress)))
    got = [float(train_state.create_learning_rate_fn(config)(s)) for s in steps]
    np.testing.assert_allclose(got, want, rtol=1e-6, err_msg=f'{warmup=}')
  params = {'dense': {'kernel': np.ones((2, 3)), 'bias': np.ones(3)},
            'norm': {'scale': np.ones(3)}, 'embed': np.ones((4, 2, 3))}
  mask = train_state.weight_decay_mask(params)
  assert mask == {'dense': {'kernel': True, 'bias': False},
                  'norm': {'scale': False}, 'embed': True}


def test_eval_step_masked_and_unmasked_psnr():
  config = tiny_config()
  model = models.create_model(config.model_name, config.model)
  video = fake_video(config, 3)
  params = tiny_configs.init_params(
      model, {'params': jax.random.PRNGKey(0), 'masking': jax.random.PRNGKey(1)},
      video, train=False)['params']
  rng = jax.random.PRNGKey(5)
  got = trainer.eval_step(params, {'video': video}, rng, model=model,
                          loss_fn=losses.LOSSES['vgmae'])
  masked, _ = jax.jit(functools.partial(model.apply, train=False))(
      {'params': params}, video, rngs={'masking': rng})
  full, _ = jax.jit(functools.partial(model.apply, train=False,
                                      mask_ratio=0.0))({'params': params}, video)
  for key, out in (('psnr', masked), ('psnr_full', full)):
    np.testing.assert_allclose(
        got[key], losses.psnr_per_clip(np.clip(out['render'], 0, 1), video),
        rtol=1e-5, err_msg=key)
  assert not np.allclose(got['psnr'], got['psnr_full'])
  # The jitted step against eager numpy: float32 reductions in another order.
  np.testing.assert_allclose(got['psnr_floor'], [
      losses.mean_color_psnr(v[None]) for v in video], rtol=1e-5)


@pytest.mark.slow
@pytest.mark.multidevice
def test_same_update_on_1_and_4_devices():
  """One global batch on 1 and on 4 devices: same loss, gradient and update.

  The update is compared under clip + SGD, whose update is linear in the
  all-reduced gradient. (Under Adam an element whose gradient is ~0 moves by
  about lr * g / |g|, i.e. float noise of the cross-device reduction is blown up
  to lr-sized steps whose sign depends on the reduction order; that is Adam's
  arithmetic, not data parallelism, and it made this test machine-dependent.)
  """
  config = tiny_config()
  model = models.create_model(config.model_name, config.model)
  lr_fn = train_state.create_learning_rate_fn(config)
  # Learning rate 1 so that the update (= -clipped gradient) is far above the
  # float32 spacing of the parameters it is added to.
  tx = optax.chain(optax.clip_by_global_norm(config.grad_clip),
                   optax.sgd(1.0))
  batch = {'video': fake_video(config, 0)}
  results = []
  for n in (1, 4):
    mesh = sharding.make_mesh(jax.devices()[:n])
    state = train_state.create_train_state(config, jax.random.PRNGKey(0), mesh,
                                           model=model, tx=tx)
    params0 = jax.device_get(state.params)
    step_fn, _ = trainer.jit_steps(model, losses.LOSSES['vgmae'], lr_fn,
                                   jax.tree.map(lambda x: x.sharding, state),
                                   mesh)
    gbatch = sharding.shard_batch(batch, mesh)
    assert gbatch['video'].sharding.spec == jax.sharding.PartitionSpec('data')
    new_state, metrics = step_fn(state, gbatch)
    new_state = jax.device_get(new_state)
    updates = jax.tree.map(lambda a, b: a - b, new_state.params, params0)
    results.append((new_state, updates, jax.device_get(metrics)))
  (s1, u1, m1), (s4, u4, m4) = results
  assert set(m1) >= {'loss', 'psnr', 'psnr_floor', 'lr', 'l2_grads',
                     'l2_params', 'l2_updates'}
  assert m1['l2_updates'] > 0
  for k in m1:
    np.testing.assert_allclose(m1[k], m4[k], rtol=1e-5, atol=1e-7, err_msg=k)
  # Tolerance relative to the largest update anywhere (attention key biases
  # have an exact gradient of 0 and updates of float noise, ~1e-14).
  scale = max(float(np.max(np.abs(a))) for a in jax.tree.leaves(u1))
  assert scale > 0
  compared = 0
  for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(u1),
                          jax.tree.leaves(u4)):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * scale,
                               err_msg=jax.tree_util.keystr(path))
    compared += 1
  assert compared > 20
  assert int(s1.step) == 1 and int(s4.step) == 1


@pytest.mark.slow
def test_resume_matches_uninterrupted(tmp_path, fake_pipeline):
  config = tiny_config(total_steps=4, checkpoint_every=2)
  full = trainer.train_and_evaluate(config, str(tmp_path / 'full'))
  part = str(tmp_path / 'part')
  stopped = trainer.train_and_evaluate(config, part, stop_at_step=2)
  assert int(stopped.step) == 2 and set(_opt_counts(stopped)) == {2}
  assert not os.path.exists(os.path.join(part, 'final_metrics.json'))
  resumed = trainer.train_and_evaluate(config, part)
  assert fake_pipeline['start_steps'] == [0, 0, 2]
  full_rows, part_rows = _train_rows(tmp_path / 'full'), _train_rows(part)
  assert [r['step'] for r in full_rows] == [1, 2, 3, 4]
  assert [r['step'] for r in part_rows] == [1, 2, 3, 4]
  for a, b in zip(full_rows, part_rows):
    for key in ('loss', 'psnr', 'lr', 'l2_grads'):
      assert a[key] == pytest.approx(b[key], rel=1e-6, abs=1e-8), (a, b)
  assert int(resumed.step) == int(full.step) == 4
  assert _opt_counts(resumed) == _opt_counts(full) and set(
      _opt_counts(full)) == {4}
  for a, b in zip(jax.tree.leaves(full.params),
                  jax.tree.leaves(resumed.params)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6,
                               atol=1e-7)
  final = json.load(open(os.path.join(part, 'final_metrics.json')))
  assert final['step'] == 4 and 'eval/psnr' in final


@pytest.mark.slow
def test_nan_stops_and_keeps_last_good_checkpoint(tmp_path, fake_pipeline):
  # Batch index 3 -> the 4th update is NaN; step 4 is a checkpoint step
  # (the last), which must not be saved.
  fake_pipeline['nan_from'] = 3
  config = tiny_config(total_steps=4, checkpoint_every=2, log_every=3)
  workdir = str(tmp_path)
  with pytest.raises(FloatingPointError, match=r'Non-finite loss.* step 4.*'
                     r'newest verified checkpoint is step 2'):
    trainer.train_and_evaluate(config, workdir)
  with checkpointing.Checkpointer(os.path.join(workdir, 'checkpoints'),
                                  read_only=True) as ckpt:
    assert ckpt.all_steps() == [2]
    mesh = sharding.make_mesh()
    state, _ = ckpt.restore(train_state.abstract_train_state(config, mesh))
  assert int(state.step) == 2
  assert all(np.isfinite(np.asarray(x)).all()
             for x in jax.tree.leaves(state.params))


@pytest.mark.slow
def test_sigterm_saves_and_resumes(tmp_path, fake_pipeline):
  config = tiny_config(total_steps=4, checkpoint_every=100)
  workdir = str(tmp_path)
  watcher = interruptions.PreemptionWatcher()
  try:
    os.kill(os.getpid(), signal.SIGTERM)  # handled: sets the flag
    state = trainer.train_and_evaluate(config, workdir, preemption=watcher)
  finally:
    watcher.restore_handlers()
  assert int(state.step) == 1
  with checkpointing.Checkpointer(os.path.join(workdir, 'checkpoints'),
                                  read_only=True) as ckpt:
    assert ckpt.all_steps() == [1]
    assert ckpt.restore_meta()['data']['start_step'] == 1
  state = trainer.train_and_evaluate(config, workdir)
  assert int(state.step) == 4
  assert fake_pipeline['start_steps'] == [0, 1]
  assert [r['step'] for r in _train_rows(workdir)] == [1, 2, 3, 4]


@pytest.mark.slow
def test_train_and_evaluate_synthetic(tmp_path):
  """2 steps end to end on the real tiny synthetic pipeline."""
  pytest.importorskip('vgmae_jax.data.input_pipeline')
  config = tiny_config(total_steps=2, log_every=1, checkpoint_every=2,
                       eval_every=1)
  with config.unlocked():
    config.data.synthetic_resolution = 16
    config.data.synthetic_num_frames = 4
    config.data.synthetic_num_train = 8
    config.data.synthetic_num_eval = 8
    config.data.data_dir = str(tmp_path / 'tfds')
    config.track_eval.enabled = True
  workdir = str(tmp_path / 'run')
  state = trainer.train_and_evaluate(
      config, workdir, after_training=post_training.evaluate_after_training)
  assert int(state.step) == 2
  with open(os.path.join(workdir, 'final_metrics.json')) as f:
    final = json.load(f)
  assert 'track_eval/zero_shot/average_jaccard' in final, sorted(final)
  rows = metric_writers.read_jsonl(os.path.join(workdir, 'metrics.jsonl'))
  train_rows = [r for r in rows if 'loss' in r]
  assert [r['step'] for r in train_rows] == [1, 2]
  for row in train_rows:
    assert np.isfinite(row['loss']) and {'psnr', 'psnr_floor'} <= set(row)
  eval_rows = [r for r in rows if 'eval/psnr' in r]
  assert [r['step'] for r in eval_rows] == [1, 2]  # eval_every=1 + final
  assert all(np.isfinite(r['eval/psnr_floor']) and np.isfinite(
      r['eval/psnr_full']) for r in eval_rows)
  for name in ('final_metrics.json', 'training_curve.png', 'reconstruction.png',
               'config.json'):
    assert os.path.exists(os.path.join(workdir, name)), name
  final = json.load(open(os.path.join(workdir, 'final_metrics.json')))
  assert 'track_eval/error' not in final, final.get('track_eval/error')
  for metric in ('average_jaccard', 'average_pts_within_thresh',
                 'occlusion_accuracy'):
    for tracker in ('zero_shot', 'zero_motion'):
      value = final[f'track_eval/{tracker}/{metric}']
      assert np.isfinite(value), (tracker, metric, value)
  assert os.listdir(os.path.join(workdir, 'tensorboard'))


def test_post_training_hook_is_the_callback():
  config = tiny_config()
  state = types.SimpleNamespace(params={'w': 1}, step=3)
  calls = []

  def after(cfg, workdir, params):
    calls.append((cfg, workdir, params))
    return {'track_eval/zero_shot/average_jaccard': 0.5}

  assert run_status.run_post_training_eval(config, 'w', state, after) is None
  assert not calls  # track_eval.enabled is False in the tiny config
  with config.unlocked():
    config.track_eval.enabled = True
  assert run_status.run_post_training_eval(config, 'w', state) is None
  out = run_status.run_post_training_eval(config, 'w', state, after)
  assert out == {'track_eval/zero_shot/average_jaccard': 0.5}
  assert calls == [(config, 'w', {'w': 1})]

  def broken(*_):
    raise RuntimeError('boom')

  with pytest.raises(run_status.TrackEvalError, match='RuntimeError: boom'):
    run_status.run_post_training_eval(config, 'w', state, broken)
