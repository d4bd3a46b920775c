"""Every command-line entry answers bad input in one line (real subprocesses).

Each case runs `python -m vgmae_jax.<tool> ...` and checks the exit code
(2 = usage error) and that stderr is exactly one line `error: ...`. The
errors are found before any model is built or compiled, so each case costs
only the imports. Library-level contracts (empty query lists, queries
outside the video) are tested in-process at the end.
"""
import os
import subprocess
import sys

import numpy as np
import pytest

from vgmae_jax import cli
from vgmae_jax.evals import tapvid_metrics
from vgmae_jax import tracker
from vgmae_jax.viz import media_io

import tiny_configs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NPZ = os.path.join(ROOT, 'pretrained', 'tiny_2frame.npz')


def run_cli(*args):
  env = {**os.environ, 'TF_CPP_MIN_LOG_LEVEL': '3', 'JAX_PLATFORMS': 'cpu'}
  env['XLA_FLAGS'] = tiny_configs.one_device_xla_flags()
  return subprocess.run([sys.executable, '-m', *args], cwd=ROOT, env=env,
                        capture_output=True, text=True, timeout=300)


def assert_one_line(proc, code, pattern):
  lines = [l for l in proc.stderr.splitlines() if l.strip()]
  assert proc.returncode == code, (proc.returncode, proc.stderr[-2000:])
  assert len(lines) == 1, proc.stderr[-2000:]
  assert lines[0].startswith('error: '), lines
  assert pattern in lines[0], lines[0]
  assert 'Traceback' not in proc.stderr and 'ffmpeg version' not in (
      proc.stderr)


@pytest.fixture(scope='module')
def files(tmp_path_factory):
  """A 64x64 6-frame video, a corrupt one, and points CSVs."""
  d = tmp_path_factory.mktemp('cli')
  good = str(d / 'good.mp4')
  media_io.save_video(np.stack([np.full((64, 64, 3), 40 * i, np.uint8)
                                for i in range(6)]), good, fps=8)
  (d / 'corrupt.mp4').write_bytes(np.random.RandomState(0).bytes(3000))
  (d / 'empty.csv').write_text('t,x,y\n')
  (d / 'outside.csv').write_text('t,x,y\n0,500,500\n')
  return {'good': good, 'corrupt': str(d / 'corrupt.mp4'),
          'empty': str(d / 'empty.csv'), 'outside': str(d / 'outside.csv'),
          'dir': str(d)}


MAIN = ('vgmae_jax.main', '--config=configs/pretrain.py:tiny')


@pytest.mark.parametrize('args,pattern', [
    (('--config.nonexistent=1', '--workdir=W'),
     "--config.nonexistent: 'configs/pretrain.py:tiny' has no field"),
    (('--config.model.num_gausians=3', '--workdir=W'),
     'did you mean --config.model.num_gaussians?'),
    ((), 'Flag --workdir must have a value other than None'),
])
def test_main_usage_errors(args, pattern):
  assert_one_line(run_cli(*MAIN, *args), 2, pattern)


@pytest.mark.slow
@pytest.mark.parametrize('args,pattern', [
    (('vgmae_jax.main', '--config=configs/nope.py', '--workdir=W'),
     "--config: no such config file: 'configs/nope.py'"),
    ((*MAIN, '--workdir=W', '--config.lr=abc'), 'flag --config.lr=abc'),
    ((*MAIN, '--workdir=W', '--nonflag=1'),
     "Unknown command line flag 'nonflag'"),
    (('vgmae_jax.evals.evaluator', '--config=configs/eval_tapvid.py:dataset=davis',
      '--workdir=W', '--config.trackers=zero_motion'),
     '--config.davis_path: not set'),
    (('vgmae_jax.evals.evaluator',
      '--config=configs/eval_tapvid.py:dataset=synthetic', '--workdir=W'),
     '--config.checkpoint: not set'),
    (('vgmae_jax.evals.evaluator',
      '--config=configs/eval_tapvid.py:dataset=synthetic', '--workdir=W',
      '--config.top_kk=3'), 'did you mean --config.top_k?'),
    (('vgmae_jax.readout.trainer', '--config=configs/readout.py:tiny',
      '--workdir=W', '--config.init_from=/nope'),
     "--config.init_from: no such pretraining checkpoint"),
    (('vgmae_jax.tools.paper_tables', '--config=configs/paper_tables.py:quick',
      '--workdir=W', '--config.base_checkpoint=/nope.npz'),
     "--config.base_checkpoint: no such checkpoint: '/nope.npz'"),
    (('vgmae_jax.tools.export', '--checkpoint=/nope', '--out=W/x.npz'),
     "--checkpoint: no such training workdir"),
    (('vgmae_jax.tools.gaussian_motion_probe', '--checkpoint=/nope'),
     "--checkpoint: no such training workdir"),
    (('vgmae_jax.tools.readout_motion_probe', '--readout=/nope'),
     "--readout: no such readout workdir"),
    (('vgmae_jax.tools.paired_difference', '--a=/nope.csv', '--b=/nope.csv'),
     "--a: no such metrics_<tracker>.csv: '/nope.csv'"),
    (('vgmae_jax.tools.compare_evals', '--a=/nope', '--b=/nope'),
     "--a: no such evaluator workdir: '/nope'"),
    (('vgmae_jax.tools.tracking_ceiling', f'--checkpoint={NPZ}',
      '--fit_steps=-1'), '--fit_steps: expected >= 0, got -1'),
    (('vgmae_jax.tools.export', '--checkpoint=/nope', '--out=W/x.npz', 'extra'),
     "unexpected arguments ['extra']"),
    (('vgmae_jax.tools.encode_clip_shards', '--video_glob=/nope/*.mp4',
      '--out_dir=W/shards'),
     "--video_glob: video spec '/nope/*.mp4' matches no video files"),
])
def test_every_entry_usage_errors(args, pattern):
  assert_one_line(run_cli(*args), 2, pattern)


@pytest.mark.parametrize('which,pattern', [
    ('nope', "--video: no such video file"),
    pytest.param('corrupt', 'is not a video ffmpeg can decode',
                 marks=pytest.mark.slow),
    pytest.param('empty', 'has a header but no query rows',
                 marks=pytest.mark.slow),
    ('outside', '--points: 1 of 1 queries lie outside the 64x64 video with '
     '6 frames (first: #0 t=0, x=500, y=500'),
    ('fit', '--fit_steps: expected >= 0, got -3'),
    ('group', '--fit_window_group: expected an integer >= 1, got 0'),
    ('beta', '--beta: expected a blend in [0, 1], got 1.5'),
])
def test_track_video_bad_input(files, which, pattern):
  video = {'nope': '/nope.mp4', 'corrupt': files['corrupt']}.get(
      which, files['good'])
  args = ['vgmae_jax.tools.track_video', f'--checkpoint={NPZ}', f'--video={video}',
          f"--out={files['dir']}/out"]
  if which in ('empty', 'outside'):
    args.append(f'--points={files[which]}')
  if which == 'fit':
    args.append('--fit_steps=-3')
  if which == 'group':
    args.append('--fit_window_group=0')
  if which == 'beta':
    args.append('--beta=1.5')
  proc = run_cli(*args)
  assert_one_line(proc, 2, pattern)
  assert 'os.fork()' not in proc.stderr


@pytest.mark.slow
def test_verbose_shows_the_traceback():
  proc = run_cli('vgmae_jax.tools.export', '--checkpoint=/nope', '--out=/tmp/x.npz',
                 '--verbose')
  assert proc.returncode == 2 and 'Traceback' in proc.stderr


def test_nearest_field_and_one_line():
  fields = ['lr', 'model', 'model.num_gaussians', 'model.mask_ratio']
  assert cli.nearest_field('model.num_gausians', fields) == (
      'model.num_gaussians')
  assert cli.nearest_field('lrr', fields) == 'lr'
  assert cli.nearest_field('zzzzzz', fields) is None
  assert cli.one_line('a\n  b\n\nc') == 'a b c'
  assert cli.exit_code(ValueError()) == 2
  assert cli.exit_code(FloatingPointError()) == 1


def test_queries_outside_the_video_error_or_clip():
  inside = np.asarray([[0, 0, 0], [5, 64, 64], [2.4, 10, 20]], np.float32)
  np.testing.assert_array_equal(
      tracker.check_queries(inside, 6, 64, 64), inside)
  for bad in ([0, 0, 64.5], [0, -1, 3], [6, 3, 3], [-0.6, 3, 3],
              [0, np.nan, 3]):
    with pytest.raises(ValueError, match='lie outside the 64x64 video'):
      tracker.check_queries(np.asarray([bad]), 6, 64, 64)
  clipped = tracker.check_queries(np.asarray([[9, 500, -3]]), 6, 64, 64,
                                      clip=True)
  np.testing.assert_array_equal(clipped, [[5, 64, 0]])
  with pytest.raises(ValueError, match='no query points'):
    tracker.check_queries(np.zeros((0, 3)), 6, 64, 64)


def test_empty_query_list_is_nan_in_the_library():
  """As the TAP-Vid reference: zero queries -> NaN metrics, no error."""
  metrics = tapvid_metrics.compute_tapvid_metrics(
      np.zeros((1, 0, 3)), np.zeros((1, 0, 4), bool), np.zeros((1, 0, 4, 2)),
      np.zeros((1, 0, 4), bool), np.zeros((1, 0, 4, 2)), 'strided')
  assert set(metrics) == set(tapvid_metrics.METRIC_NAMES)
  assert all(np.isnan(v).all() for v in metrics.values())


def test_backend_probe_info_is_hidden_and_warnings_kept():
  """Catches the silencing aimed at the wrong logger (JAX moved the probe):
  the 'Unable to initialize backend' INFO line of every platform JAX fails
  to start comes from the logger cli.run raises to WARNING, whose warnings
  (e.g. a GPU seen without a CUDA jaxlib) still show."""
  import inspect  # pylint: disable=g-import-not-at-top
  import logging  # pylint: disable=g-import-not-at-top
  from jax._src import xla_bridge  # pylint: disable=g-import-not-at-top
  assert xla_bridge.logger.name == cli.BACKEND_PROBE_LOGGER
  assert 'Unable to initialize backend' in inspect.getsource(xla_bridge)
  probe = logging.getLogger(cli.BACKEND_PROBE_LOGGER)
  before = probe.level
  try:
    cli.quiet_backend_probes()
    assert not probe.isEnabledFor(logging.INFO)
    assert probe.isEnabledFor(logging.WARNING)
  finally:
    probe.setLevel(before)
