"""paired_difference: two evaluator tables paired by video."""
import numpy as np
import pytest

from vgmae_jax import cli
from vgmae_jax.evals import result_files
from vgmae_jax.evals import tapvid_metrics
from vgmae_jax.tools import paired_difference


def write_table(outdir, tracker, values, names=None, query_mode='strided'):
  """A metrics_<tracker>.csv through the evaluator's writer; AJ = values."""
  names = names or [f'photos_test/{i}' for i in range(len(values))]
  rows = []
  for name, v in zip(names, values):
    row = {'video_name': name, 'num_queries': 4, 'num_frames': 24}
    row.update({m: 0.5 for m in tapvid_metrics.METRIC_NAMES})
    row['average_jaccard'] = v
    row['occlusion_accuracy'] = 0.9
    rows.append(row)
  means = {tracker: {m: float(np.mean([r[m] for r in rows]))
                     for m in tapvid_metrics.METRIC_NAMES}}
  header = {'protocol': 'tapvid', 'query_mode': query_mode,
            'resolution': '256x256'}
  result_files.write_metrics(str(outdir), {'header': header, 'means': means,
                                           'rows': {tracker: rows}})
  return str(outdir / f'metrics_{tracker}.csv')


def test_paired_difference_matches_numpy(tmp_path):
  a = np.array([0.10, 0.30, 0.25, 0.05, 0.40])
  b = np.array([0.08, 0.20, 0.26, 0.01, 0.30])
  path_a = write_table(tmp_path / 'a', 'readout', a)
  # b's rows in another order: pairing is by video name, not by row.
  order = [3, 0, 4, 1, 2]
  path_b = write_table(tmp_path / 'b', 'readout', b[order],
                  names=[f'photos_test/{i}' for i in order])
  result = paired_difference.compare(paired_difference.read_table(path_a, '--a'),
                                 paired_difference.read_table(path_b, '--b'))
  d = a - b
  se = lambda v: v.std(ddof=1) / np.sqrt(len(v))
  np.testing.assert_allclose(result['diff'], d.mean())
  np.testing.assert_allclose(result['diff_se'], se(d))
  np.testing.assert_allclose(result['se_a'], se(a))
  np.testing.assert_allclose(result['combined_se'],
                             np.sqrt(se(a)**2 + se(b)**2))
  assert result['wins_a'] == 4 and result['num_videos'] == 5
  text = paired_difference.format_comparison(result, 'A', 'B', 'average_jaccard')
  assert f"a - b: {100 * d.mean():+.2f} +- {100 * se(d):.2f}" in text
  assert 'a higher on 4/5' in text
  assert 'does not exceed' in text  # 4.8 < 2 x combined s.e. (~9.9)


def test_a_clear_gap_exceeds_twice_the_combined_se(tmp_path):
  base = np.linspace(0.1, 0.2, 8)
  path_a = write_table(tmp_path / 'a', 'readout', base + 0.3)
  path_b = write_table(tmp_path / 'b', 'zero_motion', base)
  result = paired_difference.compare(paired_difference.read_table(path_a, '--a'),
                                 paired_difference.read_table(path_b, '--b'))
  np.testing.assert_allclose(result['diff'], 0.3)
  assert result['wins_a'] == 8
  assert 'a - b: +30.00' in paired_difference.format_comparison(
      result, 'A', 'B', 'average_jaccard')
  assert ': exceeds it' in paired_difference.format_comparison(
      result, 'A', 'B', 'average_jaccard')


def test_mismatched_tables_are_refused(tmp_path):
  path_a = write_table(tmp_path / 'a', 'readout', [0.1, 0.2, 0.3])
  fewer = write_table(tmp_path / 'b', 'readout', [0.1, 0.2])
  other_mode = write_table(tmp_path / 'c', 'readout', [0.1, 0.2, 0.3],
                      query_mode='first')
  rows_a = paired_difference.read_table(path_a, '--a')
  with pytest.raises(ValueError, match=r"only in a: \['photos_test/2'\]"):
    paired_difference.compare(rows_a, paired_difference.read_table(fewer, '--b'))
  with pytest.raises(ValueError, match="differ in query_mode: a has "
                     r"\['strided'\], b has \['first'\]"):
    paired_difference.compare(rows_a, paired_difference.read_table(other_mode, '--b'))
  with pytest.raises(ValueError, match='metric: expected one of'):
    paired_difference.compare(rows_a, rows_a, metric='aj')


def test_a_file_that_is_not_an_evaluator_table_is_refused(tmp_path):
  path = tmp_path / 'x.csv'
  path.write_text('foo,bar\n1,2\n')
  with pytest.raises(cli.UsageError,
                     match=r"--a='.*x.csv': expected a metrics_<tracker>.csv"):
    paired_difference.read_table(str(path), '--a')


@pytest.mark.parametrize('repeated_in', ['a', 'b'])
def test_a_video_repeated_in_either_table_is_refused(tmp_path, repeated_in):
  """Same 3 videos in both tables, one of them with a fourth row repeating
  a video (so the two tables name the same set of videos).

  Would catch: no duplicate check on table a (its repeat collapsed by
  name), none on table b (before: its last row silently won), or a message
  that does not name the table and the video.
  """
  names = ['photos_test/0', 'photos_test/1', 'photos_test/2', 'photos_test/1']
  unique = write_table(tmp_path / 'u', 'readout', [0.1, 0.2, 0.3])
  twice = write_table(tmp_path / 't', 'readout', [0.1, 0.2, 0.3, 0.9],
                 names=names)
  paths = {'a': unique, 'b': unique, repeated_in: twice}
  rows = {k: paired_difference.read_table(v, f'--{k}') for k, v in paths.items()}
  with pytest.raises(ValueError) as error:
    paired_difference.compare(rows['a'], rows['b'])
  message = str(error.value)
  assert '\n' not in message
  assert message.startswith(f'table {repeated_in} scores a video more than '
                            'once'), message
  assert "['photos_test/1']" in message, message
