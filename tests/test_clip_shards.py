"""Pre-decoded JPEG shards: converter, reader and the 'clip_shards' pipeline.

Test videos are tiny H.264 mp4s written here (as in test_data_video_files):
'levels.mp4' has flat grey frames of level 10 t (which frames a clip holds
shows in its levels), 'texture.mp4' a smooth pattern moving across 64x48
frames (the JPEG round trip), 'short.mp4' 4 frames. Clips from the shards
are compared with `video_files` clips of the same mp4s: both decode the
same H.264 frames, so they differ only by the JPEG encoding.
"""
import json
import os
import subprocess
import sys

import imageio
import numpy as np
import pytest

from configs import pretrain
from vgmae_jax.data import clip_shards
from vgmae_jax.data import file_batches
from vgmae_jax.data import input_pipeline
from vgmae_jax.data import transforms
from vgmae_jax.data import video_files
from vgmae_jax.tools import encode_clip_shards

import test_data_video_files

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
N = 24  # frames per test video


def _write(path, frames):
  imageio.mimwrite(path, frames, fps=10, codec='libx264', macro_block_size=1,
                   quality=9)


def _level(clip):
  return clip.reshape(clip.shape[0], -1).mean(axis=1)


@pytest.fixture(scope='module')
def videos(tmp_path_factory):
  root = tmp_path_factory.mktemp('shard_videos')
  levels = np.zeros((N, 48, 64, 3), np.uint8)
  levels[:] = (10 * np.arange(N))[:, None, None, None]
  _write(root / 'levels.mp4', levels)
  y, x = np.mgrid[0:48, 0:64]
  texture = np.stack([np.stack([
      128 + 100 * np.sin((x + 2 * t) / 7.0) * np.cos((y + t) / 9.0),
      128 + 90 * np.cos((x - t) / 11.0),
      128 + 80 * np.sin((x + y + 3 * t) / 13.0)], -1) for t in range(N)])
  _write(root / 'texture.mp4', texture.astype(np.uint8))
  _write(root / 'short.mp4', levels[:4])
  (root / 'notes.txt').write_text('not a video')
  return root


@pytest.fixture(scope='module')
def shards(videos, tmp_path_factory):
  """The three mp4s at short side 32, quality 95, in 2 shards."""
  out = str(tmp_path_factory.mktemp('shards'))
  encode_clip_shards.encode_videos(
      video_files.list_video_files(str(videos / '*.mp4')), out,
      short_side=32, jpeg_quality=95, num_shards=2, num_workers=2,
      command='test')
  return out


def test_record_format_round_trip():
  record = clip_shards.encode_record([b'ab', b'', b'cde'], height=5, width=7,
                                     source='/x/é.mp4')
  parsed = clip_shards.parse_record(record)
  assert (parsed.num_frames, parsed.height, parsed.width) == (3, 5, 7)
  assert parsed.source == '/x/é.mp4'
  assert [bytes(parsed.jpeg(i)) for i in range(3)] == [b'ab', b'', b'cde']
  with pytest.raises(ValueError, match='not a clip shard record'):
    clip_shards.parse_record(b'XXXX' + record[4:])
  with pytest.raises(ValueError, match='version 2'):
    clip_shards.parse_record(record[:4] + b'\x02\x00' + record[6:])
  with pytest.raises(ValueError, match='offsets say'):
    clip_shards.parse_record(record[:-1])


def test_converter_writes_shards_and_index(shards, videos):
  index = json.load(open(os.path.join(shards, 'index.json')))
  assert [s['file'] for s in index['shards']] == [
      'clips-00000-of-00002.array_record', 'clips-00001-of-00002.array_record']
  assert sum(s['records'] for s in index['shards']) == 3 == index['num_videos']
  assert [(os.path.basename(v['source']), v['frames'], v['height'],
           v['width']) for v in index['videos']] == [
               ('levels.mp4', N, 32, 43), ('short.mp4', 4, 32, 43),
               ('texture.mp4', N, 32, 43)]
  assert index['short_side'] == 32 and index['jpeg_quality'] == 95
  assert index['failed'] == [] and index['version'] == clip_shards.VERSION
  reader = clip_shards.ClipShards(shards)
  assert len(reader) == 3
  assert reader.record(2).source == index['videos'][2]['source']
  with pytest.raises(ValueError, match='already holds'):
    encode_clip_shards.encode_videos([str(videos / 'short.mp4')], shards)


def test_clip_matches_the_video_files_clip_within_jpeg_error(shards, videos):
  """Round trip at quality 95: mean abs error < 3 levels, the same start
  rule (levels) as video_files for every start fraction and stride."""
  reader = clip_shards.ClipShards(shards)
  for u in (None, 0.0, 0.3, 0.99):
    kwargs = dict(num_frames=4, image_size=32, frame_stride=3,
                  start_fraction=u)
    ours = clip_shards.load_clip(reader, 2, **kwargs)
    theirs = video_files.load_clip(str(videos / 'texture.mp4'), **kwargs)
    assert ours.shape == (4, 32, 32, 3) and ours.dtype == np.uint8
    error = np.abs(ours.astype(float) - theirs)
    assert error.mean() < 3 and error.max() < 40, (u, error.mean())
    levels = clip_shards.load_clip(reader, 0, **kwargs)
    np.testing.assert_allclose(
        _level(levels), _level(video_files.load_clip(
            str(videos / 'levels.mp4'), **kwargs)), atol=2)
  for n in (30, 24, 10, 1):
    for span in {1, min(7, n), n}:
      for u in (0.0, 0.5, 0.999):
        assert video_files.clip_start(n, span, u) == min(
            int(u * (n - span + 1)), n - span)


def test_stored_larger_than_image_size_is_resized(shards, videos):
  """Stored short side 32 read at 16 (32 >= 2 * 16: PIL's draft decodes the
  JPEGs at 1/2 scale) and at 24 (a full decode, then resized)."""
  reader = clip_shards.ClipShards(shards)
  record = reader.record(2)  # texture.mp4, stored 32 x 43
  full = clip_shards.read_frames(record, 2)
  assert full.shape == (2, 32, 43, 3)
  assert clip_shards.read_frames(record, 2, image_size=16).shape == (
      2, 16, 22, 3)
  for size in (16, 24):
    ours = clip_shards.load_clip(reader, 2, num_frames=2, image_size=size)
    assert ours.shape == (2, size, size, 3)
    exact = transforms.resize_short_side_center_crop(full, size)
    error = np.abs(ours.astype(float) - exact).mean()
    assert error < 5 if size == 16 else error == 0, (size, error)
  # Resized twice (mp4 -> 32 -> 24) vs once (mp4 -> 24): close.
  theirs = video_files.load_clip(str(videos / 'texture.mp4'), num_frames=2,
                                 image_size=24)
  assert np.abs(ours.astype(float) - theirs).mean() < 3


def test_short_record_is_skipped(shards, caplog):
  reader = clip_shards.ClipShards(shards)
  assert clip_shards.load_clip(reader, 1, num_frames=5, image_size=16) is None
  assert 'fewer than the clip span' in caplog.text


def _config(shards_dir, **data):
  config = pretrain.get_config('tiny,dataset=clip_shards')
  config.data.clip_shards_dir = shards_dir
  config.model.num_frames = 3
  config.model.image_size = 16
  config.batch_size = 4
  config.data.frame_stride = 2
  config.data.num_workers = 1
  for k, v in data.items():
    config.data[k] = v
  return config


def test_pipeline_deterministic_resumable_and_parallel(shards):
  config = _config(shards)
  full = test_data_video_files.assert_full_resumable_stream(config)
  assert full[0].shape == (4, 3, 16, 16, 3)
  again = input_pipeline.create_pretrain_iterator(
      config, seed=0, process_index=0, process_count=1, prefetch=0)
  for b in full:
    np.testing.assert_array_equal(next(again)['video'], b)
  config.data.num_workers = 3
  assert file_batches.decode_workers(config) == 3
  parallel = input_pipeline.create_pretrain_iterator(
      config, seed=0, process_index=0, process_count=1, prefetch=0)
  for b in full:
    np.testing.assert_array_equal(next(parallel)['video'], b)
  assert not np.array_equal(full[0][0], full[0][1])


def test_pipeline_matches_video_files_positions(shards, videos):
  """Same videos, same seed: the 'clip_shards' batches are the
  'video_files' batches (same examples, starts, fallbacks for
  short.mp4) up to the JPEG error (at the stored size: no second resize)."""
  config = _config(shards)
  config.model.image_size = 32
  ours = next(input_pipeline.create_pretrain_iterator(
      config, seed=5, process_index=0, process_count=1, prefetch=0))['video']
  config = pretrain.get_config('tiny,dataset=video_files')
  config.data.video_glob = str(videos / '*.mp4')
  config.model.num_frames, config.model.image_size = 3, 32
  config.batch_size, config.data.frame_stride = 4, 2
  config.data.num_workers = 1
  theirs = next(input_pipeline.create_pretrain_iterator(
      config, seed=5, process_index=0, process_count=1, prefetch=0))['video']
  assert np.abs(ours - theirs).mean() < 3 / 255


def test_eval_clips_held_out_and_fallback(shards, caplog):
  config = _config(shards)
  clips = input_pipeline.create_eval_clips(config, 4)
  assert clips.shape == (4, 3, 16, 16, 3) and clips.dtype == np.float32
  assert 'not held out' in caplog.text
  np.testing.assert_array_equal(clips,
                                input_pipeline.create_eval_clips(config, 4))
  config.data.eval_clip_shards_dir = shards
  np.testing.assert_array_equal(clips,
                                input_pipeline.create_eval_clips(config, 4))


def test_bad_shard_dirs_name_the_field(shards, tmp_path):
  (tmp_path / 'empty').mkdir()
  partial = tmp_path / 'partial'
  partial.mkdir()
  first = 'clips-00000-of-00002.array_record'
  (partial / first).write_bytes(open(os.path.join(shards, first),
                                     'rb').read())
  cases = [('', 'clip_shards_dir is empty'),
           (str(tmp_path / 'missing'), 'no such directory'),
           (str(tmp_path / 'empty'), 'holds no clips-*-of-*.array_record'),
           (str(partial), 'do not make one complete set')]
  for path, message in cases:
    with pytest.raises(ValueError, match='config.data.clip_shards_dir') as e:
      input_pipeline.create_pretrain_iterator(
          _config(path), seed=0, process_index=0, process_count=1)
    assert message in str(e.value)
    assert 'encode_clip_shards' in str(e.value)
  config = _config(shards, eval_clip_shards_dir=str(tmp_path / 'missing'))
  with pytest.raises(ValueError, match='config.data.eval_clip_shards_dir'):
    input_pipeline.create_eval_clips(config, 1)


def test_non_video_file_is_skipped_and_recorded(videos, tmp_path):
  paths = [str(videos / 'notes.txt'), str(videos / 'short.mp4')]
  index = encode_clip_shards.encode_videos(paths, str(tmp_path / 'out'),
                                           short_side=224, num_workers=1)
  assert [f['source'] for f in index['failed']] == paths[:1]
  assert index['failed'][0]['error']
  assert index['num_videos'] == 1 and index['videos'][0]['height'] == 48
  assert index['shards'] == [{'file': 'clips-00000-of-00001.array_record',
                              'records': 1}]
  assert len(clip_shards.ClipShards(str(tmp_path / 'out'))) == 1


def _run(*args):
  env = {**os.environ, 'TF_CPP_MIN_LOG_LEVEL': '3'}
  return subprocess.run(
      [sys.executable, '-m', 'vgmae_jax.tools.encode_clip_shards', *args],
      cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)


def test_cli(videos, tmp_path):
  out = str(tmp_path / 'cli')
  for args, message in (
      (['--bogus=1'], 'bogus'),
      ([f'--video_glob={videos}/*.mp4', f'--out_dir={out}',
        '--jpeg_quality=100'], '--jpeg_quality: expected in [1, 95]'),
      ([f'--video_glob={tmp_path}/none*.mp4', f'--out_dir={out}'],
       '--video_glob: video spec')):
    proc = _run(*args)
    lines = [l for l in proc.stderr.splitlines() if l.strip()]
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith('error: ') and message in lines[0], lines[0]
  proc = _run(f'--video_glob={videos}/short.mp4', f'--out_dir={out}')
  assert proc.returncode == 0, proc.stderr
  assert 'wrote 1 shards of 1 videos' in proc.stdout
  index = json.load(open(os.path.join(out, 'index.json')))
  assert '--out_dir=' in index['command'] and index['short_side'] == 224
