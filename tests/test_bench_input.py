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
  assert [(r['reader'], r['loader'], r['workers'], r['frames'])
          for r in result['records']] == [
              ('video_files', 'threads', 1, 20),
              ('video_files', 'threads', 2, 20),
              ('clip_shards', 'threads', 1, 20),
              ('clip_shards', 'threads', 2, 20)]
  for r in result['records']:
    assert r['clips'] == 4 and r['hosts'] == 2 and r['local_batch'] == 2
    assert r['batch_dtype'] == 'float32'
    assert r['cpu_s_per_clip'] > 0 and r['clips_per_s'] > 0
    assert r['clips_per_cpu_s'] == pytest.approx(1 / r['cpu_s_per_clip'])
    assert r['cores_per_gpu'] == pytest.approx(50 * r['cpu_s_per_clip'])
  stages = result['stage_cpu_s_per_clip']['20']
  assert set(stages) == {'frame count', 'decode', 'resize + crop',
                         'flip + to float'}
  # FFmpeg's CPU time is counted (it runs in child processes).
  assert stages['frame count'] > 0 and stages['decode'] > 0
  assert set(result['shard_stage_cpu_s_per_clip']['20']) == {
      'record read', 'JPEG decode', 'crop', 'flip + to float'}
  conversion = result['conversion']['20']
  assert conversion['videos'] == 2 and conversion['frames'] == 40
  assert conversion['short_side'] == 32 and conversion['cpu_s_per_video'] > 0
  assert result['gpu_rate_source'] == '--gpu_clips_per_s'
  assert out.count('\n| ') == 5 and out.count('cores of decoding per GPU') == 2
  assert json.loads(path.read_text()) == json.loads(json.dumps(result))


@pytest.mark.slow
def test_grain_workers_cpu_is_counted(capsys):
  """Catches CPU time of grain's live worker processes left out (getrusage
  counts only reaped children): the grain loader decodes the same clips as
  the thread loader, so its CPU-s per clip cannot be a fraction of it."""
  result = bench_input.main(TINY + ['--readers=clip_shards', '--workers=1',
                                    '--loaders=threads,grain',
                                    '--frames=20,24'])
  capsys.readouterr()
  records = {(r['loader'], r['frames']): r for r in result['records']}
  assert sorted(records) == [('grain', 20), ('grain', 24), ('threads', 20),
                             ('threads', 24)]
  for frames in (20, 24):
    threads, grain = records['threads', frames], records['grain', frames]
    assert grain['clips'] == threads['clips'] == 4
    assert grain['cpu_s_per_clip'] > 0.5 * threads['cpu_s_per_clip']
  assert set(result['conversion']) == {'20', '24'}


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
    ('--loaders=grain --readers=video_files',
     'argument --loaders: grain reads clip_shards only'),
    ('--loaders=tf', 'argument --loaders: expected a comma-separated subset '
                     'of threads,grain'),
    ('--steps=two', 'argument --steps: expected an integer >= 1'),
])
def test_bad_flags_are_one_line(flag, message, capsys):
  with pytest.raises(SystemExit) as exit_info:
    bench_input.main(TINY + flag.split())
  assert exit_info.value.code == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and message in err
