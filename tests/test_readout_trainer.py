"""Tests for readout training, its data pipeline and `predict_readout`.

Tiny shapes: 16x16 (or 32x32) frames, 8-px patches, 2-4 frames, the 'tiny'
encoder (D = 128), 4 tracks per video; the random-encoder path (no
pretraining checkpoint) except where init_from is tested with an .npz.
"""
import json
import os

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest

from configs import pretrain
from configs import readout as readout_config
from vgmae_jax.data import track_pipeline
from vgmae_jax import models
from vgmae_jax.readout import predict as readout_predict
from vgmae_jax.readout import trainer as readout_trainer
from vgmae_jax.tracking import windows
from vgmae_jax.train import checkpointing
from vgmae_jax.train import sharding

import tiny_configs


def tiny_config(mode='frozen', **overrides):
  config = readout_config.get_config(f'tiny,mode={mode}')
  with config.unlocked():
    config.model.image_size = 16
    config.model.num_frames = 2
    config.data.num_tracks = 4
    config.data.synthetic_resolution = 32
    config.data.synthetic_num_frames = 4
    config.data.synthetic_num_train = 4
    config.data.synthetic_num_points = 64
    config.data.prefetch = 0
    config.batch_size = 8
    config.total_steps = 4
    config.warmup_steps = 1
    config.lr = 3e-4
    config.log_every = 2
    config.checkpoint_every = 2
    config.eval.num_videos = 0
    for key, value in overrides.items():
      config[key] = value
  return config


def _state_and_step(config):
  mesh = sharding.make_mesh(jax.devices()[:1])
  model, _, init_fn, train_fn = readout_trainer.components(config, mesh)
  state = init_fn(np.asarray(jax.random.PRNGKey(0), np.uint32))
  return mesh, model, state, train_fn


def _leaves(tree):
  return [np.asarray(x) for x in jax.tree.leaves(jax.device_get(tree))]


# ------------------------------------------------------------------ loss
def test_loss_weights_hand_computed():
  # One query, two frames: frame 0 visible (error 0.1 in x, 0 in y), frame 1
  # occluded (position ignored). Logits 0 and 2.
  out = {'tracks': jnp.asarray([[[[0.6, 0.5], [0.9, 0.1]]]]),
         'occlusion_logit': jnp.asarray([[[0.0, 2.0]]])}
  batch = {'target_tracks': np.asarray([[[[0.5, 0.5], [0.2, 0.2]]]]),
           'target_occluded': np.asarray([[[False, True]]])}
  loss, metrics = readout_trainer.readout_loss(out, batch)
  huber = (0.5 * 0.1**2 + 0.0) / 2            # mean over visible coords
  bce = (np.log(2.0) + np.log1p(np.exp(-2.0))) / 2
  np.testing.assert_allclose(metrics['huber'], huber, rtol=1e-5)
  np.testing.assert_allclose(metrics['bce'], bce, rtol=1e-5)
  np.testing.assert_allclose(loss, 100.0 * huber + 0.1 * bce, rtol=1e-5)
  # Beyond delta the Huber term is linear: |e| - delta / 2.
  far = dict(out, tracks=jnp.asarray([[[[3.5, 0.5], [0.9, 0.1]]]]))
  _, m = readout_trainer.readout_loss(far, batch)
  np.testing.assert_allclose(m['huber'], (3.0 - 0.5) / 2, rtol=1e-5)
  assert float(metrics['occlusion_accuracy']) == 1.0  # logit 0 = visible


def test_config_builds_and_locks():
  for arg in ('tiny', 'base,mode=finetune', 'large,dataset=kubric',
              'tiny,runlocal'):
    config = readout_config.get_config(arg)
    assert config.batch_size == 8 or arg.startswith('tiny')
    assert config.weight_decay == 5e-2 and config.data.num_tracks == 16
    assert config.loss.huber_weight == 100.0
    assert config.loss.occlusion_weight == 0.1
    with pytest.raises(AttributeError):
      config.not_a_field = 1
  base = readout_config.get_config('base')
  assert base.total_steps == 50_000 and tuple(base.sweep_lrs) == (
      5e-5, 1e-4, 3e-4)
  assert base.model.to_dict() == pretrain.get_config('base').model.to_dict()
  with pytest.raises(ValueError, match='mode'):
    readout_config.get_config('tiny,mode=partial')
  # tiny reads out a configs/pretrain.py:tiny encoder: same scenes, for
  # training and for the held-out videos.
  tiny, pre = readout_config.get_config('tiny'), pretrain.get_config('tiny')
  for key in ('synthetic_camera_pan', 'synthetic_texture_scale'):
    assert tiny.data[key] == tiny.eval[key] == pre.data[key], key


def test_synthetic_eval_examples_use_the_eval_scene_options():
  from vgmae_jax.evals import tapvid_datasets  # pylint: disable=g-import-not-at-top
  e = readout_config.get_config('tiny').eval
  with e.unlocked():
    e.num_videos, e.synthetic_num_frames, e.synthetic_num_points = 1, 4, 6
    e.synthetic_resolution, e.resolution = 16, 32
  got = readout_predict.create_eval_examples(e)
  want = list(tapvid_datasets.create_synthetic_dataset(
      tapvid_datasets.synthetic_eval_videos(
          1, num_frames=4, resolution=16, num_points=6, camera_pan=True,
          texture_scale=0.35), e.query_mode, (32, 32)))
  assert len(got) == 1 and got[0]['video_name'] == 'synthetic_eval/0'
  for key in ('video', 'query_points', 'target_points', 'occluded'):
    np.testing.assert_array_equal(got[0][key], want[0][key])


# ------------------------------------------------------------------ data
def _point_video(height, width, frames, row, col):
  video = np.zeros((frames, height, width, 3), np.uint8)
  video[:, row, col] = 255
  return video


def test_crop_maps_a_known_point_to_the_right_pixel():
  height, width, size = 40, 60, 10
  row, col = 17, 31                       # source pixel, centre (31.5, 17.5)
  video = _point_video(height, width, 1, row, col)
  points = np.asarray([[[(col + 0.5) / width, (row + 0.5) / height]],
                       [[2.5 / width, 2.5 / height]]], np.float32)
  occluded = np.zeros((2, 1), bool)
  box = (12, 26, 20, 20)                  # (top, left, h, w): scale 0.5
  out, pts, occ = track_pipeline.crop_and_resize(video, points, occluded,
                                                 box, size)
  assert out.shape == (1, size, size, 3)
  expect = ((col + 0.5 - 26) / 20, (row + 0.5 - 12) / 20)
  np.testing.assert_allclose(pts[0, 0], expect, rtol=1e-6)
  # The brightest output pixel contains the transformed point.
  i, j = np.unravel_index(np.argmax(out[0, ..., 0]), (size, size))
  x_px, y_px = pts[0, 0] * size
  assert (j, i) == (int(x_px), int(y_px))
  assert not occ[0, 0]
  assert occ[1, 0]                         # (2.5, 2.5) is outside the box


def test_crop_example_targets_follow_the_pixels():
  rng = np.random.default_rng(0)
  height = width = 48
  row, col = 30, 20
  video = _point_video(height, width, 3, row, col)
  points = np.tile(np.asarray([[[(col + 0.5) / width, (row + 0.5) / height]]],
                              np.float32), (1, 3, 1))
  for _ in range(5):
    ex = track_pipeline.make_track_example(
        video, points, np.zeros((1, 3), bool), rng, num_frames=2,
        image_size=16, num_tracks=3, crop=True, area_range=(0.3, 0.6))
    if ex is None:           # the point fell outside the crop
      continue
    assert ex['video'].shape == (2, 16, 16, 3) and ex['video'].max() <= 1
    np.testing.assert_allclose(ex['queries'][:, 1:], ex['target_tracks'][
        :, 0, ::-1], rtol=1e-6)
    assert np.all(ex['queries'][:, 0] == 0) and not ex['target_occluded'].any()
    x, y = ex['target_tracks'][0, 1] * 16
    i, j = np.unravel_index(np.argmax(ex['video'][1, ..., 0]), (16, 16))
    assert abs(j + 0.5 - x) <= 1.0 and abs(i + 0.5 - y) <= 1.0


def test_window_start_random_takes_an_aligned_random_window():
  """Frame k of the source is filled with value 10 k and its track sits at
  x = k: the window taken is visible in both the frames and the targets."""
  src_t, size = 12, 16
  video = (np.arange(src_t, dtype=np.uint8)[:, None, None, None] * 10
           * np.ones((1, size, size, 3), np.uint8))
  points = np.stack([(np.arange(src_t, dtype=np.float32) + 0.5) / size,
                     np.full(src_t, 0.5, np.float32)], -1)[None]
  occluded = np.zeros((1, src_t), bool)
  kwargs = dict(num_frames=3, image_size=size, num_tracks=1, crop=False)
  first = track_pipeline.make_track_example(
      video, points, occluded, np.random.default_rng(0), **kwargs)
  np.testing.assert_allclose(first['video'][:, 0, 0, 0] * 255, [0, 10, 20],
                             atol=1e-3)
  starts = set()
  for seed in range(40):
    ex = track_pipeline.make_track_example(
        video, points, occluded, np.random.default_rng(seed),
        window_start='random', **kwargs)
    s = int(round(ex['video'][0, 0, 0, 0] * 25.5))
    np.testing.assert_allclose(ex['video'][:, 0, 0, 0] * 25.5,
                               [s, s + 1, s + 2], atol=1e-3)
    # Targets come from the same frames as the pixels.
    np.testing.assert_allclose(ex['target_tracks'][0, :, 0] * size - 0.5,
                               [s, s + 1, s + 2], atol=1e-4)
    starts.add(s)
  assert starts <= set(range(src_t - 3 + 1)) and len(starts) >= 6
  assert {0, src_t - 3} <= starts
  with pytest.raises(ValueError, match="window_start: expected 'first' or "
                     "'random', got 'last'"):
    track_pipeline.make_track_example(
        video, points, occluded, np.random.default_rng(0),
        window_start='last', **kwargs)


def test_crop_box_ranges():
  rng = np.random.default_rng(1)
  for _ in range(50):
    top, left, h, w = track_pipeline.sample_crop_box(rng, 64, 96)
    assert 0 <= top and top + h <= 64 and 0 <= left and left + w <= 96
    assert h * w >= 0.2 * 64 * 96
  with pytest.raises(ValueError, match='area_range'):
    track_pipeline.sample_crop_box(rng, 8, 8, area_range=(0.5, 2.0))


def test_batches_are_deterministic_and_well_formed():
  config = tiny_config()
  with config.unlocked():
    config.data.query_frame = 'first'
  a = track_pipeline.batch_at(config, 3)
  b = track_pipeline.batch_at(config, 3)
  c = track_pipeline.batch_at(config, 4)
  assert set(a) == {'video', 'queries', 'target_tracks', 'target_occluded'}
  for key in a:
    np.testing.assert_array_equal(a[key], b[key])
  assert not np.array_equal(a['video'], c['video'])
  assert a['video'].shape == (8, 2, 16, 16, 3)
  assert a['video'].dtype == np.float32
  assert a['queries'].shape == (8, 4, 3)
  assert a['target_tracks'].shape == (8, 4, 2, 2)
  assert a['target_occluded'].dtype == np.bool_
  assert not a['target_occluded'][:, :, 0].any()   # visible at frame 0
  np.testing.assert_allclose(a['queries'][..., 1:],
                             a['target_tracks'][:, :, 0, ::-1], rtol=1e-6)
  # The iterator resumes exactly.
  it = track_pipeline.create_track_iterator(config, seed=0, start_step=3,
                                            process_index=0, process_count=1)
  np.testing.assert_array_equal(next(it)['video'], a['video'])
  # Hosts split the global batch.
  with config.unlocked():
    config.data.query_frame = 'random'
  h1 = track_pipeline.create_track_iterator(config, seed=0, start_step=0,
                                            process_index=1, process_count=2)
  r = next(h1)
  assert r['video'].shape[0] == 4
  t = np.round(r['queries'][..., 0]).astype(int)    # T = 2: t_norm in {0, 1}
  occ_at_query = np.take_along_axis(r['target_occluded'], t[..., None], -1)
  assert not occ_at_query.any()


@pytest.mark.slow
def test_kubric_track_batches_and_resume(tmp_path):
  from tests import test_kubric  # pylint: disable=g-import-not-at-top
  data_dir = test_kubric.write_fake_movi_e(tmp_path / 'tfds')
  config = tiny_config()
  with config.unlocked():
    config.data.dataset = 'kubric'
    config.data.kubric_data_dir = data_dir
    config.data.kubric_candidate_tracks = 16
    config.batch_size = 2
  it = track_pipeline.create_track_iterator(config, seed=0, start_step=0,
                                            process_index=0, process_count=1)
  first, second = next(it), next(it)
  assert first['video'].shape == (2, 2, 16, 16, 3)
  assert first['target_tracks'].shape == (2, 4, 2, 2)
  assert first['queries'].min() >= 0 and first['queries'].max() <= 1
  resumed = track_pipeline.create_track_iterator(
      config, seed=0, start_step=1, process_index=0, process_count=1)
  np.testing.assert_array_equal(next(resumed)['video'], second['video'])


# --------------------------------------------------------------- training
@pytest.mark.slow
@pytest.mark.parametrize('mode', ['frozen', 'finetune'])
def test_steps_reduce_loss_and_freeze_encoder(mode):
  config = tiny_config(mode, total_steps=100, lr=3e-4)
  mesh, _, state, train_fn = _state_and_step(config)
  enc0 = _leaves(state.params['encoder'])
  head0 = _leaves(state.params['readout'])
  batch = sharding.shard_batch(track_pipeline.batch_at(config, 0), mesh)
  losses = []
  for _ in range(10):
    state, metrics = train_fn(state, batch)
    losses.append(float(metrics['loss']))
  assert losses[-1] < 0.6 * losses[0], losses
  enc1 = _leaves(state.params['encoder'])
  head1 = _leaves(state.params['readout'])
  assert any(not np.array_equal(a, b) for a, b in zip(head0, head1))
  if mode == 'frozen':
    for a, b in zip(enc0, enc1):
      np.testing.assert_array_equal(a, b)            # bit-identical
    # No optimiser state is kept for the encoder.
    n_opt = sum(x.size for x in jax.tree.leaves(state.opt_state))
    n_head = sum(x.size for x in head1)
    assert n_opt < 3 * n_head + 100
  else:
    assert any(not np.array_equal(a, b) for a, b in zip(enc0, enc1))


def test_frozen_optimizer_zeroes_encoder_updates():
  config = tiny_config('frozen')
  tx, _ = readout_trainer.create_optimizer(config)
  params = {'encoder': {'w': jnp.ones((3, 3))}, 'readout': {'w': jnp.ones((3,
                                                                          3))}}
  grads = jax.tree.map(jnp.ones_like, params)
  updates, _ = tx.update(grads, tx.init(params), params)
  assert float(jnp.abs(updates['encoder']['w']).max()) == 0.0
  assert float(jnp.abs(updates['readout']['w']).max()) > 0.0
  assert readout_trainer.param_labels(params, 'finetune')['encoder']['w'] == (
      'train')


@pytest.mark.slow
def test_train_and_evaluate_from_npz_and_resume(tmp_path):
  pre = pretrain.get_config('tiny')
  with pre.unlocked():
    pre.model.image_size, pre.model.num_frames = 16, 2
  video = jnp.zeros((1, 2, 16, 16, 3))
  pre_model = models.create_model('vgmae', pre.model)
  pre_params = tiny_configs.init_params(
      pre_model, {'params': jax.random.PRNGKey(3),
                  'masking': jax.random.PRNGKey(4)}, video,
      train=False)['params']
  npz = str(tmp_path / 'pre.npz')
  checkpointing.export_npz(pre_params, npz)
  with open(npz[:-4] + '.json', 'w') as f:
    f.write(pre.to_json_best_effort())
  config = tiny_config('frozen', init_from=npz, total_steps=4)
  with config.unlocked():
    config.eval.num_videos = 1
    config.eval.synthetic_num_frames = 5
    config.eval.synthetic_resolution = 32
    config.eval.synthetic_num_points = 16
  workdir = str(tmp_path / 'run')
  state, final = readout_trainer.train_and_evaluate(config, workdir,
                                                  stop_at_step=2)
  assert final['stopped'] and int(state.step) == 2
  np.testing.assert_array_equal(
      np.asarray(state.params['encoder']['patch_embed']['kernel']),
      np.asarray(pre_params['encoder']['patch_embed']['kernel']))
  state, final = readout_trainer.train_and_evaluate(config, workdir)
  assert final['step'] == 4
  assert 0.0 <= final['eval/readout/average_jaccard'] <= 1.0
  assert 'eval/zero_motion/average_jaccard' in final
  rows = [json.loads(l) for l in open(os.path.join(workdir, 'metrics.jsonl'))]
  assert [r['step'] for r in rows if 'loss' in r] == [2, 4]
  assert os.path.exists(os.path.join(workdir, 'final_metrics.json'))
  # Frozen from the checkpoint: the encoder is still the pretrained one.
  np.testing.assert_array_equal(
      np.asarray(state.params['encoder']['patch_embed']['kernel']),
      np.asarray(pre_params['encoder']['patch_embed']['kernel']))
  # The evaluator's loader restores the trained readout.
  loaded_config, model, params = readout_predict.load_readout(workdir)
  assert loaded_config.mode == 'frozen'
  np.testing.assert_array_equal(
      np.asarray(params['readout']['head']['kernel']),
      np.asarray(state.params['readout']['head']['kernel']))
  tracks, _ = readout_predict.predict_readout(
      model, params, np.zeros((3, 16, 16, 3), np.uint8),
      np.asarray([[0, 8.0, 8.0]]))
  assert tracks.shape == (1, 3, 2)
  # A mismatching model config is a clear error.
  bad = tiny_config('frozen', init_from=npz)
  with bad.unlocked():
    bad.model.patch_size = 4
  with pytest.raises(ValueError, match='patch_size'):
    readout_trainer.load_encoder_params(bad)


# -------------------------------------------------------------- predict
def test_chain_windows_covers_video_and_hands_over():
  calls = []

  def run(w, local_t, xy):     # moves every point by +1 px in x per frame
    calls.append(w)
    k = 3
    steps = np.arange(k)[None, :] - local_t[:, None]
    tracks = xy[:, None, :] + np.stack([steps, 0 * steps], -1)
    return tracks.astype(np.float32), np.zeros((len(xy), k), bool)

  query_t = np.asarray([0, 4, 6])
  query_xy = np.asarray([[10.0, 5.0], [20.0, 5.0], [30.0, 5.0]])
  tracks, occ = windows.chain_windows(7, 3, query_t, query_xy, run)
  assert tracks.shape == (3, 7, 2) and not occ.any()
  for q in range(3):
    expect = query_xy[q, 0] + np.arange(7) - query_t[q]
    np.testing.assert_allclose(tracks[q, :, 0], expect)


def test_predict_readout_shapes_and_scaling():
  config = tiny_config()
  _, model, state, _ = _state_and_step(config)
  video = np.random.default_rng(0).integers(0, 255, (5, 24, 40, 3), np.uint8)
  queries = np.asarray([[0, 3.0, 7.0], [4, 20.0, 39.0], [2, 12.0, 1.0]],
                       np.float32)
  tracks, occluded = readout_predict.predict_readout(model, state.params,
                                                     video, queries)
  assert tracks.shape == (3, 5, 2) and occluded.shape == (3, 5)
  assert occluded.dtype == np.bool_
  assert tracks[..., 0].max() <= 40 and tracks[..., 1].max() <= 24
  assert tracks.min() >= 0
  with pytest.raises(ValueError, match='query_points'):
    readout_predict.predict_readout(model, state.params, video,
                                    np.asarray([[9, 1.0, 1.0]]))
  tracker = readout_predict.make_readout_tracker(model, state.params)
  t2, _ = tracker(video.astype(np.float32) / 255.0, queries)
  np.testing.assert_allclose(t2, tracks, atol=1e-4)


def test_sweep_picks_the_best_lr(tmp_path, monkeypatch):
  seen = []

  def fake_train(config, workdir, *, examples=None):
    seen.append((config.lr, os.path.basename(workdir), examples))
    aj = {5e-5: 0.2, 1e-4: 0.5, 3e-4: 0.4}[config.lr]
    return None, {'eval/readout/average_jaccard': aj, 'lr': config.lr}

  monkeypatch.setattr(readout_trainer, 'train_and_evaluate', fake_train)
  summary = readout_trainer.sweep_lrs(tiny_config(), str(tmp_path),
                                    examples=['ex'])
  assert [s[:2] for s in seen] == [(5e-5, 'lr_5e-05'), (1e-4, 'lr_0.0001'),
                                   (3e-4, 'lr_0.0003')]
  assert all(s[2] == ['ex'] for s in seen)
  assert summary['best_lr'] == 1e-4
  assert summary['best_average_jaccard'] == 0.5
  with open(tmp_path / 'sweep.json') as f:
    assert json.load(f)['best_lr'] == 1e-4


def test_all_synthetic_eval_videos_is_one_fixed_set_for_both_evaluators():
  # num_videos = -1 ("all") means tapvid_datasets.SYNTHETIC_EVAL_ALL videos in
  # the readout scoring and in `python -m vgmae_jax.evals.evaluator`.
  from configs import eval_tapvid  # pylint: disable=g-import-not-at-top
  from vgmae_jax.evals import evaluator  # pylint: disable=g-import-not-at-top
  from vgmae_jax.evals import tapvid_datasets  # pylint: disable=g-import-not-at-top
  e = readout_config.get_config('tiny').eval
  with e.unlocked():
    e.num_videos, e.synthetic_num_frames, e.synthetic_num_points = -1, 2, 3
    e.synthetic_resolution, e.resolution = 8, 8
  c = eval_tapvid.get_config()
  with c.unlocked():
    c.dataset, c.num_videos, c.resolution = 'synthetic', -1, 8
    c.synthetic_num_frames, c.synthetic_num_points = 2, 3
  names = [ex['video_name'] for ex in readout_predict.create_eval_examples(e)]
  want = [f'synthetic_eval/{i}'
          for i in range(tapvid_datasets.SYNTHETIC_EVAL_ALL)]
  assert names == want
  assert [ex['video_name'] for ex in evaluator.create_examples(c)] == want
