"""Tests for benchmarks/bench_budget.py (the render part at toy sizes)."""
import numpy as np
import pytest

from benchmarks import bench_budget


def test_scene_sizes_follow_their_law():
  """'coverage' shrinks the scales as 1 / sqrt(n) and 'fixed' keeps them (a
  swapped or missing law would make the growth figures meaningless)."""
  small = bench_budget.make_scene(64, 'coverage')
  large = bench_budget.make_scene(4096, 'coverage')
  ratio = float(np.median(small[1]) / np.median(large[1]))
  assert 7.0 < ratio < 9.0  # sqrt(4096 / 64) = 8.
  fixed = bench_budget.make_scene(4096, 'fixed')
  assert 0.9 < float(np.median(fixed[1]) / np.median(small[1])) < 1.1
  assert small[0].shape == (64, 3) and large[3].shape == (4096,)
  with pytest.raises(ValueError, match='sizing'):
    bench_budget.make_scene(4, 'huge')


@pytest.mark.slow
def test_render_part_records():
  """A render case gets times, memory, list lengths and windows."""
  (record,) = bench_budget.bench_render_cases(['coverage'], [16], [8], [32],
                                              repeats=1)
  assert (record['sizing'], record['size'], record['tile_size'],
          record['n']) == ('coverage', 16, 8, 32)
  assert record['fwd_ms'] > 0 and record['fwd_bwd_ms'] > 0
  assert record['fwd_bwd_temp_mib'] > 0 and record['windows'] >= 1
  assert record['pairs_per_tile'] > 0


def test_cases_default_k_to_one():
  assert bench_budget.case_list('64:256,128:1024:4') == [(64, 256, 1),
                                                        (128, 1024, 4)]
  assert bench_budget.budget_list('256,1024:4') == [(256, 1), (1024, 4)]


def test_render_table_ratios_are_to_n_256_of_the_same_group():
  """Each row's ratio divides by the n = 256 row of its own (sizing, S,
  tile) group: 2.00 for the row twice as slow, 1.00 for 256 itself."""
  def record(sizing, n, ms):
    return dict(sizing=sizing, size=64, tile_size=16, n=n, fwd_ms=ms,
                fwd_bwd_ms=ms, fwd_bwd_cpu_ms=ms, fwd_bwd_temp_mib=1.0,
                pairs_per_tile=1.0, windows=1)
  records = [record('coverage', 256, 10.0), record('coverage', 4096, 20.0),
             record('fixed', 256, 40.0), record('fixed', 4096, 20.0)]
  rows = bench_budget.format_render(records).splitlines()[2:]
  assert [row.split('|')[6].strip() for row in rows] == [
      '1.00', '2.00', '1.00', '0.50']


@pytest.mark.parametrize('flag, message', [
    ('--tiny_cases=64x64', 'argument --tiny_cases: expected comma-separated '
                           'S:n or S:n:k cases'),
    ('--tiny_cases=64:8:2:1', 'argument --tiny_cases: expected'),
    ('--base_num_gaussians=256:0', 'argument --base_num_gaussians: expected '
                                   'comma-separated n or n:k cases'),
    ('--tiny_cases=64:0', 'argument --tiny_cases: expected'),
    ('--sizings=coverage,huge', 'argument --sizings: expected a '
                                'comma-separated subset of coverage,fixed'),
    ('--parts=render,gpu', 'argument --parts:'),
    ('--repeats=0', 'argument --repeats: expected an integer >= 1'),
])
def test_bad_flags_are_one_line(flag, message, capsys):
  """Bad flags exit 2 with one line naming the flag (before any work)."""
  with pytest.raises(SystemExit) as exit_info:
    bench_budget.main([flag])
  assert exit_info.value.code == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and message in err


@pytest.mark.slow
def test_tiny_part_runs_at_a_toy_size():
  """The tiny part end to end at 16 x 16 with 8 Gaussians: the step, its
  memory and the renderer's share of it.

  Catches: the part reading a config field that no longer exists, or a
  share that is not the renderer's time over the step's."""
  record = bench_budget.bench_tiny_case(16, 8, 1, per_query=2)
  assert record['size'] == 16 and record['n'] == 8
  assert record['per_query'] == 2
  assert record['time_s'] > 0 and record['render_s'] > 0
  np.testing.assert_allclose(record['renderer_share'],
                             record['render_s'] / record['time_s'])
  assert record['memory']['temp_size_in_bytes'] > 0
  assert bench_budget.format_tiny([record]).count('\n') >= 2
