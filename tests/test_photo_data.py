"""Tests for the real-photo videos: disjoint splits, consumers.

The generator's exact tracks (colour along visible tracks, depth-order
occlusion) are checked for every family in tests/test_photo_families.py.
Consumer checks run every place the synthetic set plugs in (pretraining
batches and held-out clips, the tfds builder, the readout's track batches,
the evaluator and the trainer's hook) on tiny photo videos.
"""
import sys

import numpy as np
import pytest

pytest.importorskip('skimage')
pytest.importorskip('sklearn')

# pylint: disable=g-import-not-at-top,wrong-import-position
from configs import common
from configs import eval_tapvid
from configs import pretrain
from configs import readout as readout_configs
from vgmae_jax import cli
from vgmae_jax.data import input_pipeline
from vgmae_jax.data import photo_scenes
from vgmae_jax.data import photo_sets
from vgmae_jax.data import track_pipeline
from vgmae_jax.evals import evaluator
from vgmae_jax.evals import loading
from vgmae_jax.evals import post_training
from vgmae_jax.readout import predict as readout_predict
from vgmae_jax.readout import trainer as readout_trainer
import tiny_configs


def bilinear(image, x, y):
  """image [H, W, C] sampled at raster (x, y) [P] (pixel centres at +0.5)."""
  h, w = image.shape[:2]
  u, v = np.clip(x - 0.5, 0, w - 1), np.clip(y - 0.5, 0, h - 1)
  j0, i0 = np.floor(u).astype(int), np.floor(v).astype(int)
  j1, i1 = np.minimum(j0 + 1, w - 1), np.minimum(i0 + 1, h - 1)
  a, b = (u - j0)[:, None], (v - i0)[:, None]
  return ((1 - a) * (1 - b) * image[i0, j0] + a * (1 - b) * image[i0, j1]
          + (1 - a) * b * image[i1, j0] + a * b * image[i1, j1])


def test_splits_share_no_photo_and_videos_use_their_split():
  splits = photo_scenes.PHOTO_SPLITS
  assert set(splits) == {'train', 'validation', 'test'}
  for a in splits:
    for b in splits:
      if a < b:
        assert not set(splits[a]) & set(splits[b]), (a, b)
  for split in splits:
    for index in range(2):
      scene = photo_scenes.generate_video(
          photo_scenes.split_seed(split, index), split=split, resolution=8,
          num_frames=2, num_points=1, return_aux=True)['aux']['scene']
      used = {scene['background']} | {s['photo'] for s in scene['sprites']}
      assert used <= set(splits[split]), (split, used)
  seeds = {s: {photo_scenes.split_seed(s, i) for i in range(50)}
           for s in splits}
  assert not seeds['train'] & seeds['validation'] & seeds['test']
  with pytest.raises(ValueError, match="split: expected one of.*got 'eval'"):
    photo_scenes.split_seed('eval', 0)


def test_extra_split_holds_out_the_photos_only_pool_all_trains_on():
  """'extra' (pool 'original' only) shows the two new photos of pool 'all'
  (not the stereo partner of a training photo): in no 'original' split,
  in 'all''s train split, with their own seeds; its video names map back
  to their backgrounds; training configs hold no size for it."""
  extra = set(photo_scenes.EXTRA_SPLIT_PHOTOS)
  assert extra == {'cell', 'grace_hopper'}
  assert photo_scenes.pool_photos('extra') == {
      'backgrounds': ('cell', 'grace_hopper'),
      'sprites': ('cell', 'grace_hopper')}
  for split in photo_scenes.SPLITS:
    assert not extra & set(photo_scenes.pool_photos(split)['sprites']), split
  assert extra < set(photo_scenes.pool_photos('train', 'all')['backgrounds'])
  with pytest.raises(ValueError, match="split 'extra': expected pool "
                     "'original'.*got 'all'"):
    photo_scenes.pool_photos('extra', 'all')
  with pytest.raises(ValueError, match="split 'extra'"):
    photo_scenes.generate_video(0, split='extra', pool='all', resolution=8,
                                num_frames=2, num_points=1)
  seeds = [photo_scenes.split_seed('extra', i) for i in (0, 999_999_999)]
  others = [photo_scenes.split_seed(s, i) for s in photo_scenes.SPLITS
            for i in (0, 999_999_999)]
  assert seeds[0] > max(others)
  used = set()
  backgrounds = []
  for index in range(6):
    scene = photo_scenes.generate_video(
        photo_scenes.split_seed('extra', index), split='extra', resolution=8,
        num_frames=2, num_points=1, num_sprites=(2, 2),
        return_aux=True)['aux']['scene']
    used |= {scene['background']} | {s['photo'] for s in scene['sprites']}
    backgrounds.append(scene['background'])
    assert photo_sets.video_background(
        f'photos_extra_hard/{index}') == scene['background']
  assert used == extra and set(backgrounds) == extra
  with pytest.raises(ValueError, match="no 'extra' size"):
    photo_sets.split_size(photo_pretrain_config().data, 'extra')


def test_check_held_out_refuses_extra_for_a_pool_all_model():
  trained = {'dataset': 'photos', 'photo_pool': 'all'}
  with pytest.raises(ValueError, match="--config.checkpoint was trained on "
                     "photo pool 'all'"):
    photo_sets.check_held_out('extra', trained, '--config.checkpoint')
  for split, data in (('validation', trained), ('test', trained),
                      ('extra', dict(trained, photo_pool='original')),
                      ('extra', dict(trained, photo_pool=None)),
                      ('extra', dict(trained, dataset='synthetic')),
                      ('extra', None)):
    photo_sets.check_held_out(split, data, 'm')  # no error
  config = readout_configs.get_config('tiny,dataset=photos')
  with config.unlocked():
    config.eval.dataset = 'photos'
    config.eval.photo_split = 'extra'
    readout_trainer.check_config(config)  # pool 'original': held out
    config.data.photo_pool = 'all'
  with pytest.raises(cli.UsageError, match="--config.eval.photo_split: split "
                     "'extra': the readout .--config.data. was trained on"):
    readout_trainer.check_config(config)


def test_evaluator_scores_extra_and_refuses_a_pool_all_model(tmp_path,
                                                             monkeypatch):
  config = photo_eval_config('zero_motion', 'extra', num_videos=2)
  evaluation = evaluator.evaluate(config, str(tmp_path / 'ok'))
  names = [r['video_name'] for r in evaluation['rows']['zero_motion']]
  assert names == ['photos_extra/0', 'photos_extra/1']
  trained = photo_pretrain_config()
  with trained.unlocked():
    trained.data.photo_pool = 'all'
  monkeypatch.setattr(evaluator.loading, 'load_model',
                      lambda *a, **k: (trained, None, None))
  monkeypatch.setattr(evaluator.readout_predict, 'load_readout',
                      lambda *a, **k: (trained, None, None))
  for trackers, flag in (('zero_shot', '--config.checkpoint'),
                         ('readout', '--config.readout_checkpoint')):
    with config.unlocked():
      config.trackers = trackers
      config.checkpoint = config.readout_checkpoint = 'stub'
    with pytest.raises(ValueError, match=f"{flag} was trained on photo pool"):
      evaluator.evaluate(config, str(tmp_path / trackers))


def test_missing_photo_package_gives_one_line(monkeypatch):
  monkeypatch.setitem(sys.modules, 'skimage', None)
  with pytest.raises(ImportError) as info:
    photo_scenes.load_photo.__wrapped__('astronaut')  # bypass the cache
  message = str(info.value)
  assert '\n' not in message and 'vgmae_jax[photos]' in message


# ------------------------------------------------------------- consumers
TINY_PHOTOS = dict(resolution=16, num_frames=4, num_points=8)


def photo_eval_config(trackers, split, *, num_videos):
  """The evaluator on `num_videos` tiny photo videos of `split` (32 x 32)."""
  config = eval_tapvid.get_config('dataset=photos,query_mode=first,runlocal')
  with config.unlocked():
    config.trackers = trackers
    config.num_videos = num_videos
    config.resolution = 32
    config.photo_split = split
    common.add_photo_fields(config, split_sizes=False, resolution=32,
                            num_frames=4, num_points=8)
  return config


def photo_pretrain_config():
  config = tiny_configs.tiny_config()
  with config.unlocked():
    config.data.dataset = 'photos'
    common.add_photo_fields(config.data, num_train=2, num_eval=1,
                            **TINY_PHOTOS)
    config.batch_size = 2
  return config


def test_pretraining_batches_clips_and_tracks():
  config = photo_pretrain_config()
  it = input_pipeline.create_pretrain_iterator(
      config, seed=0, process_index=0, process_count=1, data_dir='',
      prefetch=0)
  batch = next(it)
  assert batch['video'].shape == (2, 2, 16, 16, 3)
  assert batch['video'].dtype == np.float32
  train = photo_sets.load_photo_arrays('train', 2, **photo_sets.
                                       generator_kwargs(config.data))
  # Every clip is two consecutive frames of a train-split photo video.
  clip = np.round(batch['video'][0] * 255).astype(np.uint8)
  assert any(np.array_equal(clip, v[s:s + 2]) for v in train['video']
             for s in range(3))
  clips = input_pipeline.create_eval_clips(config, 2, data_dir='')
  validation = photo_scenes.generate_video(
      photo_scenes.split_seed('validation', 0), split='validation',
      **photo_sets.generator_kwargs(config.data))
  np.testing.assert_array_equal(
      np.round(clips[0] * 255).astype(np.uint8), validation['video'][:2])
  tracks = input_pipeline.create_eval_tracks(config, 1, data_dir='')
  np.testing.assert_array_equal(tracks[0]['points'], validation['points'])


@pytest.mark.slow
def test_tfds_builder_matches_in_memory(tmp_path):
  config = photo_pretrain_config()
  kwargs = photo_sets.generator_kwargs(config.data)
  built = photo_sets.load_photo_arrays(
      'validation', 1, data_dir=str(tmp_path), with_tracks=True,
      process_index=0, counts=(1, 1, 1), **kwargs)
  direct = photo_sets.load_photo_arrays('validation', 1, with_tracks=True,
                                        **kwargs)
  for key in ('video', 'points', 'occluded'):
    np.testing.assert_array_equal(built[key], direct[key])
  assert (tmp_path / 'photo_videos').is_dir()


def test_readout_track_batches_on_photos():
  config = readout_configs.get_config('tiny,dataset=photos,runlocal')
  with config.unlocked():
    common.add_photo_fields(config.data, num_train=2, **TINY_PHOTOS)
    config.model.image_size = 16
    config.model.patch_size = 8
    config.model.num_frames = 2
    config.data.num_tracks = 4
    config.batch_size = 2
  batch = track_pipeline.batch_at(config, 0)
  assert batch['video'].shape == (2, 2, 16, 16, 3)
  assert batch['target_tracks'].shape == (2, 4, 2, 2)
  with config.unlocked():
    config.eval.dataset = 'photos'
    config.eval.resolution = 16
    common.add_photo_fields(config.eval, split_sizes=False, **TINY_PHOTOS)
  examples = readout_predict.create_eval_examples(config.eval)
  assert len(examples) == 1 and examples[0]['video'].shape[1] == 4
  validation = photo_scenes.generate_video(
      photo_scenes.split_seed('validation', 0), split='validation',
      **photo_sets.generator_kwargs(config.eval))
  # Validation video 0 of the eval section's photo_* fields.
  np.testing.assert_allclose(examples[0]['video'][0],
                             validation['video'] / 255. * 2 - 1, atol=1e-6)


def test_readout_batches_tracks_follow_the_frames_content():
  # What the readout is trained on: random 2-frame windows of the photo
  # videos, cropped and resized. Its targets must follow the content: the
  # colour at a query equals the colour at its target in the other frame
  # (up to interpolation), not the colour at the query's own position.
  config = readout_configs.get_config('tiny,dataset=photos')
  with config.unlocked():
    config.model.num_frames = 2
    config.data.photo_num_train = 8
    config.data.prefetch = 0
  along, still = [], []
  for step in range(6):
    batch = track_pipeline.batch_at(config, step)
    size = batch['video'].shape[2]
    for video, queries, tracks, occluded in zip(
        batch['video'], batch['queries'], batch['target_tracks'] * size,
        batch['target_occluded']):
      frame = np.round(queries[:, 0]).astype(int)   # t_norm: 0 or 1
      np.testing.assert_allclose(queries[:, [2, 1]] * size,
                                 tracks[np.arange(len(frame)), frame],
                                 atol=1e-3)
      for q, t in enumerate(frame):
        if occluded[q].any():
          continue
        ref = bilinear(video[t], tracks[q:q + 1, t, 0], tracks[q:q + 1, t, 1])
        o = 1 - t
        along.append(np.abs(bilinear(video[o], tracks[q:q + 1, o, 0],
                                     tracks[q:q + 1, o, 1]) - ref).mean())
        still.append(np.abs(bilinear(video[o], tracks[q:q + 1, t, 0],
                                     tracks[q:q + 1, t, 1]) - ref).mean())
  along, still = np.asarray(along), np.asarray(still)
  assert len(along) > 300
  assert along.mean() < 0.02 and still.mean() > 3 * along.mean()


def test_evaluator_on_photo_test_videos_with_lk(tmp_path):
  pytest.importorskip('cv2')
  config = photo_eval_config('zero_motion,lucas_kanade', 'test', num_videos=1)
  evaluation = evaluator.evaluate(config, str(tmp_path))
  assert list(evaluation['means']) == ['zero_motion', 'lucas_kanade']
  assert evaluation['rows']['lucas_kanade'][0]['num_frames'] == 4
  assert (tmp_path / 'photos_tapvid_first_32x32' / 'metrics.json').is_file()


def test_trainer_hook_scores_photo_validation_videos(tmp_path):
  config = photo_pretrain_config()
  with config.unlocked():
    config.track_eval.num_videos = 1
    config.track_eval.trackers = 'zero_motion'
  out = post_training.evaluate_after_training(config, str(tmp_path),
                                              params=None)
  assert set(out) >= {'track_eval/zero_motion/average_jaccard'}
  assert (tmp_path / 'track_eval' / 'photos_tapvid_strided_256x256' /
          'metrics.json').is_file()


def test_photos_recipe_is_dataset_photos():
  config = pretrain.get_config('tiny,scene=photos')
  assert config.data.dataset == 'photos'
  assert config.data.photo_num_train == 768
  assert config.data.photo_num_eval == 16
  assert 'synthetic_scene' not in config.data


def test_stored_synthetic_scene_photos_reads_as_dataset_photos():
  stored = pretrain.get_config('tiny').to_dict()
  stored['data'].update(synthetic_scene='photos', synthetic_num_train=768,
                        photo_max_pan=0.5)  # unused by the old route
  config = loading.read_stored_config(stored)
  fresh = pretrain.get_config('tiny,scene=photos').data
  assert config.data.dataset == 'photos'
  assert 'synthetic_scene' not in config.data
  assert (photo_sets.generator_kwargs(config.data)
          == photo_sets.generator_kwargs(fresh))
  assert config.data.photo_num_train == 768
  stored['data']['synthetic_scene'] = 'shapes'
  assert loading.read_stored_config(stored).data.dataset == 'synthetic'
  stored['data']['synthetic_scene'] = 'clouds'
  with pytest.raises(ValueError, match='synthetic_scene'):
    loading.read_stored_config(stored)


@pytest.mark.slow
def test_tfds_builder_without_test_videos(tmp_path):
  # The trainer builds (train, validation, 0): tfds cannot write an empty
  # split, so the build leaves it out and reading it says it holds none.
  config = photo_pretrain_config()
  kwargs = photo_sets.generator_kwargs(config.data)
  built = photo_sets.load_photo_arrays(
      'validation', 1, data_dir=str(tmp_path), process_index=0,
      counts=(1, 1, 0), **kwargs)
  direct = photo_sets.load_photo_arrays('validation', 1, **kwargs)
  np.testing.assert_array_equal(built['video'], direct['video'])
  with pytest.raises(ValueError, match="split 'test' of .* holds 0 videos"):
    photo_sets.load_photo_arrays('test', 1, data_dir=str(tmp_path),
                                 process_index=0, counts=(1, 1, 0), **kwargs)
