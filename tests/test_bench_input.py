"""benchmarks/bench_input.py at tiny sizes, so that it cannot rot."""
import json

import pytest

from benchmarks import bench_input

TINY = ['--files=2', '--frames=20', '--width=64', '--height=48',
        '--num_frames=4', '--image_size=32', '--local_batch=2', '--steps=2']


def test_tiny_run_reports_every_reader_and_worker_count(tmp_path, capsys):
  path = tmp_path / 'input.json'
  result = bench_input.main(TINY + ['--workers=1,2', '--gpu_clips_per_s=50',
                                    f'--json={path}'])
  out = capsys.readouterr().out
  assert [(r['reader'], r['workers'], r['frames'])
          for r in result['records']] == [
              ('video_files', 1, 20), ('video_files', 2, 20),
              ('clip_shards', 1, 20), ('clip_shards', 2, 20)]
  for r in result['records']:
    assert r['clips'] == 4 and r['hosts'] == 2 and r['local_batch'] == 2
    assert r['batch_dtype'] == 'float32'
    assert r['cpu_s_per_clip'] > 0 and r['clips_per_s'] > 0
    assert r['clips_per_cpu_s'] == pytest.approx(1 / r['cpu_s_per_clip'])
    assert r['cores_per_gpu'] == pytest.approx(50 * r['cpu_s_per_clip'])
  stages = result['stage_cpu_s_per_clip']['20']
  assert set(stages) == {'frame count', 'decode', 'resize + crop',
                         'to float'}
  # FFmpeg's CPU time is counted (it runs in child processes).
  assert stages['frame count'] > 0 and stages['decode'] > 0
  assert set(result['shard_stage_cpu_s_per_clip']['20']) == {
      'record read', 'JPEG decode', 'crop', 'to float'}
  conversion = result['conversion']['20']
  assert conversion['videos'] == 2 and conversion['frames'] == 40
  assert conversion['short_side'] == 32 and conversion['cpu_s_per_video'] > 0
  assert result['gpu_rate_source'] == '--gpu_clips_per_s'
  assert out.count('\n| ') == 5 and out.count('cores of decoding per GPU') == 2
  assert json.loads(path.read_text()) == json.loads(json.dumps(result))


def test_repeats_and_video_lengths_are_summarised(capsys):
  """Catches a summary that drops runs, mixes settings of two video
  lengths, or reports a median outside its runs' range."""
  result = bench_input.main(TINY + ['--readers=clip_shards', '--workers=1',
                                    '--frames=20,24', '--repeats=2'])
  out = capsys.readouterr().out
  assert [(r['frames'], r['repeat']) for r in result['records']] == [
      (20, 0), (20, 1), (24, 0), (24, 1)]
  assert [(r['frames'], r['repeats']) for r in result['summary']] == [
      (20, 2), (24, 2)]
  for row in result['summary']:
    runs = [r['cpu_s_per_clip'] for r in result['records']
            if r['frames'] == row['frames']]
    assert row['cpu_s_per_clip_range'] == (min(runs), max(runs))
    assert min(runs) <= row['cpu_s_per_clip'] <= max(runs)
  assert set(result['conversion']) == {'20', '24'}
  assert 'median, min-max of 2 runs' in out and out.count('\n| ') == 3


def test_written_videos_have_the_asked_shape(tmp_path):
  from vgmae_jax.data import video_files  # pylint: disable=g-import-not-at-top
  paths = bench_input.write_videos(str(tmp_path), 1, 18, 48, 64)
  assert video_files.count_frames(paths[0]) == 18
  clip = video_files.read_frames(paths[0], 18)
  assert clip.shape == (18, 48, 64, 3)
  assert clip[1:].std() > 30 and abs(float(clip[1].mean()) -
                                     float(clip[0].mean())) < 30


def test_estimate_is_stated():
  assert bench_input.ESTIMATED_GPU_CLIPS_PER_S == pytest.approx(
      495e12 * 0.4 / 1.66e12)


@pytest.mark.parametrize('flag, message', [
    ('--workers=0', 'argument --workers: expected comma-separated integers '
                    '>= 1'),
    ('--gpu_clips_per_s=fast', 'argument --gpu_clips_per_s: expected a '
                               'number > 0'),
    ('--frames=3', 'argument --frames: 3 frames are fewer than the clip'),
    ('--json=/no/such/dir/x.json', 'argument --json: no such directory'),
    ('--readers=mp4', 'argument --readers: expected a comma-separated subset '
                      'of video_files,clip_shards'),
    ('--steps=two', 'argument --steps: expected an integer >= 1'),
])
def test_bad_flags_are_one_line(flag, message, capsys):
  with pytest.raises(SystemExit) as exit_info:
    bench_input.main(TINY + flag.split())
  assert exit_info.value.code == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and message in err
