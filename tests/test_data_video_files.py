"""Video-file readers and the 'video_files' pretraining pipeline.

The test videos are tiny H.264 mp4s written here; frame t of video k is a flat
grey of level 10 * t + 3 * k, so the decoded levels reveal which frames a clip
holds. One file is corrupt, one too short.
"""
import logging
import os

import imageio
import numpy as np
import pytest

from configs import pretrain
from vgmae_jax.data import file_batches
from vgmae_jax.data import input_pipeline
from vgmae_jax.data import video_files

LENGTHS = {'a.mp4': 12, 'b.mp4': 16, 'sub/c.mp4': 20}


def _level(clip):
  return clip.reshape(clip.shape[0], -1).mean(axis=1)


@pytest.fixture(scope='module')
def video_dir(tmp_path_factory):
  root = tmp_path_factory.mktemp('videos')
  os.makedirs(root / 'sub')
  for k, (name, n) in enumerate(sorted(LENGTHS.items())):
    frames = np.zeros((n, 24, 40, 3), np.uint8)
    frames[:] = (10 * np.arange(n) + 3 * k)[:, None, None, None]
    imageio.mimwrite(root / name, frames, fps=10, codec='libx264',
                     macro_block_size=1, quality=9)
  imageio.mimwrite(root / 'short.mp4', np.zeros((2, 24, 40, 3), np.uint8),
                   fps=10, codec='libx264', macro_block_size=1)
  (root / 'corrupt.mp4').write_bytes(os.urandom(700))
  (root / 'notes.txt').write_text('not a video')
  return root


def test_list_video_files(video_dir):
  all_files = video_files.list_video_files(str(video_dir))
  assert [os.path.relpath(f, video_dir) for f in all_files] == [
      'a.mp4', 'b.mp4', 'corrupt.mp4', 'short.mp4', 'sub/c.mp4']
  spec = f'{video_dir}/a.mp4, {video_dir}/**/c.mp4'
  assert len(video_files.list_video_files(spec)) == 2
  with pytest.raises(ValueError, match='matches no video'):
    video_files.list_video_files(str(video_dir / 'nothing*.mp4'))


def test_read_frames_takes_consecutive_strided_frames(video_dir):
  path = str(video_dir / 'b.mp4')  # 16 frames, levels 10 t + 3
  assert video_files.count_frames(path) == 16
  clip = video_files.read_frames(path, 4, stride=3, start_fraction=0.5)
  # span 10, start = floor(0.5 * 7) = 3 -> frames 3, 6, 9, 12
  np.testing.assert_allclose(_level(clip), [33, 63, 93, 123], atol=2.5)
  central = video_files.read_frames(path, 2, stride=1)  # start (16 - 2) // 2
  np.testing.assert_allclose(_level(central), [73, 83], atol=2.5)
  last = video_files.read_frames(path, 4, stride=5, start_fraction=0.99)
  np.testing.assert_allclose(_level(last), [3, 53, 103, 153], atol=2.5)


def test_load_clip_resizes_crops_and_skips_bad_files(video_dir, caplog):
  clip = video_files.load_clip(str(video_dir / 'a.mp4'), num_frames=3,
                               image_size=16)
  assert clip.shape == (3, 16, 16, 3) and clip.dtype == np.uint8
  with caplog.at_level(logging.WARNING):
    for name in ('corrupt.mp4', 'short.mp4', 'missing.mp4'):
      assert video_files.load_clip(str(video_dir / name), num_frames=3,
                                   image_size=16) is None
  assert caplog.text.count('Skipping video') == 3
  assert 'fewer than the clip span' in caplog.text


def test_generator_and_tf_dataset(video_dir):
  kwargs = dict(num_frames=4, image_size=8, frame_stride=2, seed=1)
  clips = list(video_files.video_clip_generator(str(video_dir), **kwargs))
  assert len(clips) == 3  # corrupt.mp4 and short.mp4 are skipped
  again = list(video_files.video_clip_generator(str(video_dir), **kwargs))
  for x, y in zip(clips, again):
    np.testing.assert_array_equal(x['video'], y['video'])
  shards = [[c['path'] for c in video_files.video_clip_generator(
      str(video_dir), process_index=p, process_count=2, **kwargs)]
            for p in (0, 1)]
  assert not set(shards[0]) & set(shards[1])
  assert sorted(shards[0] + shards[1]) == sorted(c['path'] for c in clips)
  ds = video_files.create_video_files_dataset(
      str(video_dir), process_index=0, process_count=1, **kwargs)
  from_tf = [ex['video'] for ex in ds.as_numpy_iterator()]
  assert len(from_tf) == 3 and from_tf[0].shape == (4, 8, 8, 3)
  for x, y in zip(clips, from_tf):
    np.testing.assert_array_equal(x['video'], y)


def _config(video_dir):
  config = pretrain.get_config('tiny,dataset=video_files')
  config.data.video_glob = str(video_dir)
  config.data.eval_video_glob = f'{video_dir}/a.mp4,{video_dir}/short.mp4'
  config.model.num_frames = 3
  config.model.image_size = 8
  config.batch_size = 4
  config.data.frame_stride = 2
  return config


def assert_full_resumable_stream(config, steps=3):
  """The first `steps` batches of `config`'s pretraining stream: float32
  [B, T, S, S, 3] in [0, 1]; `start_step=2` resumes them exactly; host 1 of
  2 gets the second half of batch 0. Returns them."""
  stream = input_pipeline.create_pretrain_iterator(
      config, seed=0, process_index=0, process_count=1)
  full = [next(stream)['video'] for _ in range(steps)]
  m = config.model
  for b in full:
    assert b.shape == (config.batch_size, m.num_frames, m.image_size,
                       m.image_size, 3) and b.dtype == np.float32
    assert 0 <= b.min() and b.max() <= 1
  resumed = input_pipeline.create_pretrain_iterator(
      config, seed=0, process_index=0, process_count=1, start_step=2)
  np.testing.assert_array_equal(next(resumed)['video'], full[2])
  host1 = input_pipeline.create_pretrain_iterator(
      config, seed=0, process_index=1, process_count=2)
  np.testing.assert_array_equal(next(host1)['video'],
                                full[0][config.batch_size // 2:])
  return full


def test_video_files_pipeline_full_batches_and_exact_resume(video_dir):
  config = _config(video_dir)
  assert_full_resumable_stream(config)
  clips = input_pipeline.create_eval_clips(config, 2)
  assert clips.shape == (2, 3, 8, 8, 3)
  # Only a.mp4 is readable in the eval list: the second clip is another
  # start in it (levels 10 t, every second frame).
  levels = np.diff(_level(clips[0] * 255))
  np.testing.assert_allclose(levels, 20, atol=3)


def test_parallel_decode_equals_serial(video_dir):
  """3 decode threads give the batches of the serial path, bit for bit,
  including the fallback draws for the corrupt and the too-short file."""
  batches = {}
  for workers in (1, 3):
    config = _config(video_dir)
    config.batch_size = 8        # 4 clips per host for the 3 threads
    config.data.num_workers = workers
    assert file_batches.decode_workers(config) == workers
    stream = input_pipeline.create_pretrain_iterator(
        config, seed=3, process_index=1, process_count=2, prefetch=0)
    batches[workers] = [next(stream)['video'] for _ in range(3)]
  for serial, parallel in zip(batches[1], batches[3]):
    np.testing.assert_array_equal(serial, parallel)
  # Different clips within a batch (a mix-up of positions would repeat one).
  assert not np.array_equal(batches[1][0][0], batches[1][0][1])
  config = _config(video_dir)
  config.data.num_workers = 0
  assert file_batches.decode_workers(config) == min(16, os.cpu_count())
  config.data.num_workers = -1
  with pytest.raises(ValueError, match='num_workers must be >= 0'):
    input_pipeline.create_pretrain_iterator(config, seed=0, process_index=0,
                                            process_count=1)


def test_frame_counts_count_each_file_once(video_dir, monkeypatch, tmp_path):
  calls = []
  count = video_files.count_frames
  monkeypatch.setattr(video_files, 'count_frames',
                      lambda p: calls.append(p) or count(p))
  counts = video_files.FrameCounts()
  path = str(video_dir / 'b.mp4')
  clips = [video_files.load_clip(path, num_frames=4, image_size=8,
                                 start_fraction=u, frame_counts=counts)
           for u in (0.1, 0.6)]  # the first call fills the empty cache
  assert calls == [path] and not np.array_equal(*clips)
  assert counts(path) == counts(path) == 16 and calls == [path]
  for name in ('corrupt.mp4', 'missing.mp4'):  # failures are not cached
    for _ in range(2):
      with pytest.raises(Exception):
        counts(str(video_dir / name))
  assert calls.count(str(video_dir / 'corrupt.mp4')) == 2 and len(counts) == 1
  # A file rewritten in place is counted again.
  copy = tmp_path / 'x.mp4'
  copy.write_bytes((video_dir / 'a.mp4').read_bytes())
  assert counts(str(copy)) == 12
  copy.write_bytes((video_dir / 'b.mp4').read_bytes())
  os.utime(copy, ns=(1, 1))
  assert counts(str(copy)) == 16


def test_pipeline_counts_each_file_once(video_dir, monkeypatch):
  calls = []
  count = video_files.count_frames
  monkeypatch.setattr(video_files, 'count_frames',
                      lambda p: calls.append(p) or count(p))
  config = _config(video_dir)
  config.data.num_workers = 1
  stream = input_pipeline.create_pretrain_iterator(
      config, seed=0, process_index=0, process_count=1, prefetch=0)
  for _ in range(3):
    next(stream)
  assert len(calls) == len(set(calls)) and len(set(calls)) >= 4


def test_miscounted_file_takes_the_last_span(video_dir):
  """A count above the decodable frames (select finds too few): the clip is
  the last span frames decoded, as before the select filter."""
  path = str(video_dir / 'b.mp4')  # 16 frames, levels 10 t + 3
  clip = video_files.read_frames(path, 3, stride=2, start_fraction=0.99,
                                 frame_counts=lambda p: 30)
  np.testing.assert_allclose(_level(clip), [113, 133, 153], atol=2.5)
  with pytest.raises(ValueError, match='decoded 16 frames, fewer than'):
    video_files.read_frames(path, 9, stride=2, frame_counts=lambda p: 30)


def test_selected_frames_equal_a_full_decode(tmp_path):
  """FFmpeg's select filter gives the frames of a full decode, bit for bit
  (textured B-frame H.264, every start and several strides)."""
  import imageio_ffmpeg  # pylint: disable=g-import-not-at-top
  from benchmarks import bench_input  # pylint: disable=g-import-not-at-top
  path = bench_input.write_videos(str(tmp_path), 1, 20, 48, 64)[0]
  gen = imageio_ffmpeg.read_frames(path)
  next(gen)
  full = np.stack([np.frombuffer(f, np.uint8) for f in gen]).reshape(
      20, 48, 64, 3)
  counts = video_files.FrameCounts()
  for num_frames, stride in ((4, 1), (3, 4), (1, 1)):
    span = (num_frames - 1) * stride + 1
    for start in range(20 - span + 1):
      u = (start + 0.5) / (20 - span + 1)
      clip = video_files.read_frames(path, num_frames, stride=stride,
                                     start_fraction=u, frame_counts=counts)
      np.testing.assert_array_equal(clip, full[start:start + span:stride])
