"""benchmarks/gpu_check.py at tiny sizes on CPU, so that it cannot rot.

One in-process run compiles the two cheapest successful rows (renderer and
the tiny pretraining step, the same `measure_step` as the base rows);
'cudnn' exercises the n/a path (CPU backend) and the skip of the larger
batch. A second run checks the one-process-per-part path (--isolate=yes).
"""
import json

import pytest

from benchmarks import gpu_check


def _by_check(records):
  return {(r['check'], r['setting']): r for r in records}


def test_tiny_run_table_and_json(tmp_path, capsys):
  path = tmp_path / 'gpu.json'
  records = gpu_check.main(['--tiny', '--attention=cudnn',
                            '--batch_sizes=2,4', f'--json={path}'])
  out = capsys.readouterr().out
  assert [r['check'] for r in records] == [
      'renderer fwd+bwd', 'tiny pretraining', 'micro train step',
      'micro train step']
  render, tiny, cudnn2, cudnn4 = records
  # Renderer: 2 clips x 2 frames per call.
  assert 'na' not in render and render['time_s'] > 0
  assert render['rate'] == pytest.approx(4 / render['time_s'])
  assert render['rate_unit'] == 'frames/s' and render['chunk'] == 2
  # Tiny step: steps/s and clips/s from the same median.
  assert 'na' not in tiny and tiny['rate_unit'] == 'steps/s'
  assert tiny['steps_per_s'] == pytest.approx(1 / tiny['time_s'])
  assert tiny['clips_per_s'] == pytest.approx(2 / tiny['time_s'])
  assert tiny['loss'] > 0 and tiny['train_flops'] > 0
  for r in (render, tiny):   # CPU has no runtime memory stats
    assert r['peak_source'] == 'compiled memory analysis'
    assert r['peak_bytes'] == r['memory']['peak_estimate_bytes'] > 0
  # cudnn cannot run on CPU: one clear reason, and batch 4 is skipped.
  assert "'cudnn'" in cudnn2['na'] and "'cpu'" in cudnn2['na']
  assert cudnn4['na'].startswith('batch 2: ValueError')
  assert 'time_s' not in cudnn2 and 'time_s' not in cudnn4
  # One table: a header, one line per record, n/a cells spelt out.
  table = out[out.index('device: cpu'):].splitlines()
  assert table[1].startswith('| check |') and len(
      [l for l in table if l.startswith('| ')]) == 1 + len(records)
  assert 'n/a (ValueError: ' in out and 'frames/s' in out
  assert 'steps/s' in out and 'compiled memory analysis' in out
  saved = json.loads(path.read_text())
  assert saved['records'] == json.loads(json.dumps(records, default=str))
  assert '--tiny' in saved['command']


def test_isolated_parts_match_in_process(tmp_path):
  """The per-part subprocess returns the rows the in-process run gives."""
  args = ['--tiny', '--parts=train', '--attention=cudnn', '--batch_sizes=2',
          '--json=']
  isolated = gpu_check.main(args + ['--isolate=yes'])
  local = gpu_check.main(args + ['--isolate=no'])
  assert [(r['check'], r['setting'], r['na']) for r in isolated] == [
      (r['check'], r['setting'], r['na']) for r in local]
  assert isolated[0]['backend'] == 'cpu'


def test_time_budget_marks_rows_not_run(capsys):
  records = gpu_check.main(['--tiny', '--budget_s=1e-9', '--json='])
  assert len(records) == 1 + 1 + 3 * 2
  assert {r['na'] for r in records} == {'not run: time budget'}
  assert capsys.readouterr().out.count('n/a (not run: time budget)') == 8


@pytest.mark.parametrize('flag, message', [
    ('--attention=flash', 'argument --attention: expected a comma-separated '
                          'subset of blockwise,cudnn,xla'),
    ('--batch_sizes=8,0', 'argument --batch_sizes: expected comma-separated '
                          'integers >= 1'),
    ('--budget_s=-5', 'argument --budget_s: expected a number > 0'),
    ('--parts=render,gpu', 'argument --parts:'),
    ('--remat=some', 'argument --remat: invalid choice'),
    ('--json=/no/such/dir/x.json', '--json: no such directory'),
    ('--frobnicate=1', 'unrecognized arguments: --frobnicate=1'),
])
def test_bad_flags_are_one_line(flag, message, capsys):
  with pytest.raises(SystemExit) as exit_info:
    gpu_check.main(['--tiny', flag])
  assert exit_info.value.code == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and err.startswith('error: ')
  assert message in err
