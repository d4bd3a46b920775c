"""Tests of the synthetic dataset, its tfds builder and the pretrain pipeline.

Transforms and video-file readers: tests/test_data_transforms.py and
tests/test_data_video_files.py.
"""
import numpy as np
import pytest

from configs import pretrain
from vgmae_jax.data import input_pipeline
from vgmae_jax.data import positions
from vgmae_jax.data import synthetic
from vgmae_jax.data import synthetic_builder

R, T, N = 40, 10, 96  # small videos keep the tests fast


def _video(seed, **kwargs):
  kwargs = {'num_frames': T, 'resolution': R, 'num_points': N,
            'return_aux': True, **kwargs}
  return synthetic.generate_video(seed, **kwargs)


def _nearest_pixels(video, points):
  """Colours [N, T, 3] in [0, 1] of the pixels under (x, y) points [N, T, 2]."""
  _, h, w, _ = video.shape
  j = np.clip(np.floor(points[..., 0] * w).astype(int), 0, w - 1)
  i = np.clip(np.floor(points[..., 1] * h).astype(int), 0, h - 1)
  return video[np.arange(points.shape[1])[None], i, j] / 255.0


# ------------------------------------------------------------ generation
def test_generate_video_layout():
  ex = synthetic.generate_video(3, num_frames=T, resolution=(R, R + 8),
                                num_points=N)
  assert set(ex) == {'video', 'points', 'occluded'}
  assert ex['video'].shape == (T, R, R + 8, 3)
  assert ex['video'].dtype == np.uint8
  assert ex['points'].shape == (N, T, 2) and ex['points'].dtype == np.float32
  assert ex['occluded'].shape == (N, T) and ex['occluded'].dtype == bool
  inside = ~ex['occluded']
  assert np.all((ex['points'][inside] >= 0) & (ex['points'][inside] < 1))
  assert inside.mean() > 0.5
  assert ex['video'].std() > 10  # textured, not flat


def test_generate_video_deterministic():
  a, b = _video(7), _video(7)
  for key in ('video', 'points', 'occluded'):
    np.testing.assert_array_equal(a[key], b[key])
  c = _video(8)
  assert not np.array_equal(a['video'], c['video'])
  # The number of tracks does not change the scene.
  d = _video(7, num_points=5)
  np.testing.assert_array_equal(a['video'], d['video'])


@pytest.mark.parametrize('seed,pan', [(0, False), (1, True), (2, True)])
def test_tracks_keep_their_texture_colour_exactly(seed, pan):
  """The scene colour at a visible track point equals its material colour."""
  ex = _video(seed, camera_pan=pan)
  aux = ex['aux']
  x, y = ex['points'][..., 0], ex['points'][..., 1]
  t = np.broadcast_to(np.arange(T)[None], x.shape)
  # Paint the scene at the (sub-pixel) track positions.
  colour, layer = synthetic._render_at(aux['scene'], t, x.astype(np.float64),
                                       y.astype(np.float64))
  visible = ~ex['occluded']
  np.testing.assert_allclose(
      colour[visible], np.broadcast_to(aux['colour'][:, None], colour.shape)
      [visible], atol=1e-4)
  # Occlusion flags == "in frame and the front-most layer is the track's".
  in_frame = (x >= 0) & (x < 1) & (y >= 0) & (y < 1)
  np.testing.assert_array_equal(
      visible, in_frame & (layer == aux['owner'][:, None]))
  # Each track is visible where it was sampled, at a pixel centre.
  q = aux['query_frame']
  assert visible[np.arange(N), q].all()
  np.testing.assert_allclose((ex['points'][np.arange(N), q] * R) % 1, 0.5,
                             atol=1e-4)
  # Both foreground and background tracks, and some real motion.
  assert 0.3 < (aux['owner'] >= 0).mean() < 0.7
  assert np.abs(ex['points'][:, -1] - ex['points'][:, 0]).max() * R > 2.0


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_tracks_follow_the_rendered_video(seed):
  """On the uint8 video: visible tracks sit on their own colour and layer."""
  ex = _video(seed, camera_pan=True, textures=synthetic.SMOOTH_TEXTURES,
              backgrounds=synthetic.SMOOTH_TEXTURES)
  aux, visible = ex['aux'], ~ex['occluded']
  want = aux['colour'][:, None]
  err = np.abs(_nearest_pixels(ex['video'], ex['points']) - want).max(-1)
  # Control: points frozen at their query position.
  q = aux['query_frame']
  frozen = np.repeat(ex['points'][np.arange(N), q][:, None], T, axis=1)
  err0 = np.abs(_nearest_pixels(ex['video'], frozen) - want).max(-1)
  assert (err[visible] < 0.1).mean() > 0.9
  assert err[visible].mean() < 0.5 * err0[visible].mean()
  # The painter's layer map at the nearest pixel agrees with the flags
  # (up to sub-pixel disagreements along edges).
  j = np.clip(np.floor(ex['points'][..., 0] * R).astype(int), 0, R - 1)
  i = np.clip(np.floor(ex['points'][..., 1] * R).astype(int), 0, R - 1)
  layer = aux['layer'][np.arange(T)[None], i, j]
  in_frame = np.all((ex['points'] >= 0) & (ex['points'] < 1), axis=-1)
  own = in_frame & (layer == aux['owner'][:, None])
  assert (own == visible).mean() > 0.95


def test_occlusion_by_shapes_and_frame_exit():
  occluded_by_shape, left_frame = 0, 0
  for seed in range(6):
    ex = _video(seed, camera_pan=True)
    pts = ex['points']
    out = ~np.all((pts >= 0) & (pts < 1), axis=-1)
    assert ex['occluded'][out].all()
    left_frame += out.sum()
    occluded_by_shape += (ex['occluded'] & ~out).sum()
  assert occluded_by_shape > 0 and left_frame > 0


def test_generate_video_rejects_bad_arguments():
  with pytest.raises(ValueError, match='shapes'):
    synthetic.generate_video(0, shapes=('star',))
  with pytest.raises(ValueError, match='resolution'):
    synthetic.generate_video(0, resolution=0)
  with pytest.raises(ValueError, match='split'):
    synthetic.split_seed('val_set', 0)
  assert synthetic.split_seed('train', 5) != synthetic.split_seed('eval', 5)


# --------------------------------------------------------- tfds builder
SIZES = dict(resolution=16, num_frames=6, num_train=6, num_eval=3,
             num_points=8, camera_pan=False)


@pytest.fixture(scope='module')
def tfds_dir(tmp_path_factory):
  data_dir = str(tmp_path_factory.mktemp('tfds'))
  synthetic_builder.prepare_synthetic(data_dir, process_index=0, **SIZES)
  return data_dir


@pytest.mark.slow
def test_tfds_builder_matches_in_memory_generation(tfds_dir):
  builder = synthetic_builder.prepare_synthetic(tfds_dir, process_index=1,
                                                wait_timeout_s=0, **SIZES)
  assert builder.info.splits['train'].num_examples == SIZES['num_train']
  assert builder.info.splits['eval'].num_examples == SIZES['num_eval']
  ds = synthetic_builder.load_synthetic(tfds_dir, 'eval', as_numpy=True,
                                        **SIZES)
  examples = list(ds)
  assert [int(e['seed']) for e in examples] == [
      synthetic.split_seed('eval', i) for i in range(SIZES['num_eval'])]
  for key in ('train', 'eval'):
    from_disk = synthetic_builder.load_synthetic_arrays(
        key, data_dir=tfds_dir, with_tracks=True, **SIZES)
    in_memory = synthetic_builder.load_synthetic_arrays(
        key, data_dir=None, with_tracks=True, **SIZES)
    for name in ('video', 'points', 'occluded'):
      np.testing.assert_array_equal(from_disk[name], in_memory[name])
  tracks = list(synthetic_builder.synthetic_tracks_iterator(
      data_dir=tfds_dir, start=1, num_videos=2, **{
          k: v for k, v in SIZES.items()}))
  assert len(tracks) == 2
  np.testing.assert_array_equal(tracks[0]['video'],
                                from_disk['video'][1])


def test_non_zero_process_waits_for_process_zero(tmp_path):
  with pytest.raises(TimeoutError, match='process 1'):
    synthetic_builder.prepare_synthetic(str(tmp_path), process_index=1,
                                        wait_timeout_s=0.2, poll_s=0.1,
                                        **SIZES)


# -------------------------------------------------------------- pipeline
def _config(**data):
  config = pretrain.get_config('tiny')
  config.model.num_frames = 4
  config.model.image_size = 16
  config.batch_size = 4
  config.data.synthetic_resolution = 16
  config.data.synthetic_num_frames = 6
  config.data.synthetic_num_train = 6
  config.data.synthetic_num_eval = 3
  for key, value in data.items():
    config.data[key] = value
  return config


def _take(iterator, n):
  return [next(iterator)['video'] for _ in range(n)]


def test_pretrain_batches_shape_range_and_determinism():
  config = _config()
  a = input_pipeline.create_pretrain_iterator(
      config, seed=0, process_index=0, process_count=1)
  batches = _take(a, 3)
  for b in batches:
    assert b.shape == (4, 4, 16, 16, 3) and b.dtype == np.float32
    assert 0 <= b.min() and b.max() <= 1
  again = _take(input_pipeline.create_pretrain_iterator(
      config, seed=0, process_index=0, process_count=1, prefetch=0), 3)
  np.testing.assert_array_equal(np.stack(batches), np.stack(again))
  other = _take(input_pipeline.create_pretrain_iterator(
      config, seed=1, process_index=0, process_count=1), 3)
  assert not np.array_equal(np.stack(batches), np.stack(other))
  assert a.step == 3


def test_pretrain_resume_is_exact():
  config = _config()
  full = _take(input_pipeline.create_pretrain_iterator(
      config, seed=3, process_index=0, process_count=1), 7)
  resumed = input_pipeline.create_pretrain_iterator(
      config, seed=3, process_index=0, process_count=1, start_step=4)
  assert resumed.step == 4
  np.testing.assert_array_equal(np.stack(full[4:]),
                                np.stack(_take(resumed, 3)))


def test_pretrain_host_shards_are_disjoint_slices_of_the_global_batch():
  config = _config()
  config.data.synthetic_num_train = 8
  single = _take(input_pipeline.create_pretrain_iterator(
      config, seed=0, process_index=0, process_count=1), 2)
  hosts = [_take(input_pipeline.create_pretrain_iterator(
      config, seed=0, process_index=p, process_count=2), 2) for p in (0, 1)]
  for step in range(2):
    assert hosts[0][step].shape[0] == 2
    np.testing.assert_array_equal(
        np.concatenate([hosts[0][step], hosts[1][step]]), single[step])
  # Within a step the two hosts see different videos; over an epoch every
  # training video is used exactly once.
  idx = [positions.example_index(0, g, 8) for g in range(8)]
  assert sorted(idx) == list(range(8))
  with pytest.raises(ValueError, match='divisible'):
    input_pipeline.create_pretrain_iterator(config, seed=0, process_index=0,
                                            process_count=3)


def test_pretrain_resizes_when_generated_at_another_size():
  config = _config()
  config.data.synthetic_resolution = 32
  batch = next(input_pipeline.create_pretrain_iterator(
      config, seed=0, process_index=0, process_count=1))['video']
  assert batch.shape == (4, 4, 16, 16, 3)


def test_eval_clips_fixed_and_held_out():
  config = _config()
  clips = input_pipeline.create_eval_clips(config, 5)
  assert clips.shape == (5, 4, 16, 16, 3) and clips.dtype == np.float32
  np.testing.assert_array_equal(clips,
                                input_pipeline.create_eval_clips(config, 5))
  train = input_pipeline._synthetic_videos(
      'train', '', 16, 0, **input_pipeline._synthetic_kwargs(config))
  train = train.astype(np.float32) / 255
  for clip in clips[:3]:
    assert min(np.abs(v[:4] - clip).max() for v in train) > 0.1
  tracks = input_pipeline.create_eval_tracks(config, 2)
  assert len(tracks) == 2 and tracks[0]['video'].shape == (6, 16, 16, 3)
  with pytest.raises(ValueError, match='dataset'):
    input_pipeline.create_eval_clips(_config(dataset='imagenet'), 1)


@pytest.mark.slow
def test_pretrain_from_tfds_data_dir_equals_in_memory(tfds_dir):
  config = _config(data_dir=tfds_dir)
  config.data.synthetic_num_train = SIZES['num_train']
  from_disk = _take(input_pipeline.create_pretrain_iterator(
      config, seed=0, process_index=0, process_count=1), 2)
  in_memory = _take(input_pipeline.create_pretrain_iterator(
      config, seed=0, process_index=0, process_count=1, data_dir=''), 2)
  np.testing.assert_array_equal(np.stack(from_disk), np.stack(in_memory))


def test_kubric_stream_resumes_exactly(monkeypatch):
  import tensorflow as tf  # pylint: disable=g-import-not-at-top
  from vgmae_jax.data import kubric  # pylint: disable=g-import-not-at-top
  videos = np.random.default_rng(0).integers(0, 256, (10, 4, 16, 16, 3),
                                             dtype=np.uint8)
  calls = []

  def fake(data_dir, split, num_frames, image_size, **kwargs):
    calls.append((data_dir, split, num_frames, image_size, kwargs))
    return tf.data.Dataset.from_tensor_slices({'video': videos})

  monkeypatch.setattr(kubric, 'create_kubric_pretrain_dataset', fake)
  config = _config(dataset='kubric', data_dir='/nowhere',
                   shuffle_buffer=4)
  full = _take(input_pipeline.create_pretrain_iterator(
      config, seed=0, process_index=0, process_count=1), 5)
  assert full[0].shape == (4, 4, 16, 16, 3) and full[0].dtype == np.float32
  resumed = _take(input_pipeline.create_pretrain_iterator(
      config, seed=0, process_index=0, process_count=1, start_step=2), 3)
  np.testing.assert_array_equal(np.stack(full[2:]), np.stack(resumed))
  assert calls[0][2:4] == (4, 16)
