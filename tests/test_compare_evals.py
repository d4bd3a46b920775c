"""compare_evals: two evaluator workdirs compared table by table."""
import numpy as np
import pytest
from test_paired_difference import write_table  # pylint: disable=g-bad-import-order

from vgmae_jax.tools import compare_evals


def _write(workdir, tag, tracker, values, query_mode='strided'):
  """`<workdir>/<tag>/metrics_<tracker>.csv` through the evaluator's writer."""
  write_table(workdir / tag, tracker, values, query_mode=query_mode)


def test_each_shared_table_is_paired_and_only_those(tmp_path):
  a = np.array([0.10, 0.30, 0.25, 0.05])
  b = np.array([0.08, 0.20, 0.26, 0.01])
  _write(tmp_path / 'A', 'photos_tapvid_strided_256x256', 'readout', a)
  _write(tmp_path / 'A', 'photos_tapvid_first_256x256', 'readout', a + 0.3,
         query_mode='first')
  _write(tmp_path / 'A', 'davis_tapvid_first_256x256', 'readout', a,
         query_mode='first')  # not in B: left out
  _write(tmp_path / 'B', 'photos_tapvid_strided_256x256', 'zero_motion', b)
  _write(tmp_path / 'B', 'photos_tapvid_first_256x256', 'zero_motion', b,
         query_mode='first')
  _write(tmp_path / 'B', 'photos_tapvid_strided_256x256', 'readout', b + 1)
  results = compare_evals.compare_workdirs(
      str(tmp_path / 'A'), str(tmp_path / 'B'), 'readout', 'zero_motion')
  assert [tag for tag, _ in results] == ['photos_tapvid_first_256x256',
                                         'photos_tapvid_strided_256x256']
  first, strided = (r for _, r in results)
  np.testing.assert_allclose(strided['diff'], (a - b).mean())
  np.testing.assert_allclose(first['diff'], (a + 0.3 - b).mean())
  d = a - b
  np.testing.assert_allclose(strided['diff_se'],
                             d.std(ddof=1) / np.sqrt(len(d)))
  rows = compare_evals.format_rows(results)
  assert rows[0][-1] == 'yes' and rows[1][-1] == 'no'
  assert rows[1][4] == f'{100 * d.mean():+.2f} +- {100 * d.std(ddof=1) / 2:.2f}'
  assert rows[1][5] == '3/4'
  markdown = compare_evals.render(rows, 'markdown').splitlines()
  assert markdown[0].startswith('| table | videos |') and len(markdown) == 4
  assert markdown[1] == '|' + '---|' * len(compare_evals.COLUMNS)


def test_workdirs_without_shared_tables_are_refused(tmp_path):
  _write(tmp_path / 'A', 'photos_tapvid_strided_256x256', 'readout', [0.1, 0.2])
  _write(tmp_path / 'B', 'photos_tapvid_first_256x256', 'readout', [0.1, 0.2],
         query_mode='first')
  with pytest.raises(ValueError, match=r"share no evaluated table: a has "
                     r"\['photos_tapvid_strided_256x256'\], b has "
                     r"\['photos_tapvid_first_256x256'\]"):
    compare_evals.compare_workdirs(str(tmp_path / 'A'), str(tmp_path / 'B'),
                                   'readout', 'readout')
  with pytest.raises(ValueError, match=r"--b='.*B': no <tag>/metrics_"
                     r"zero_shot.csv in it"):
    compare_evals.compare_workdirs(str(tmp_path / 'A'), str(tmp_path / 'B'),
                                   'readout', 'zero_shot')


def test_tables_that_score_other_videos_name_the_table(tmp_path):
  tag = 'photos_tapvid_strided_256x256'
  _write(tmp_path / 'A', tag, 'readout', [0.1, 0.2, 0.3])
  _write(tmp_path / 'B', tag, 'readout', [0.1, 0.2])
  with pytest.raises(ValueError, match=f"table {tag}: the two tables must "
                     'score the same videos'):
    compare_evals.compare_workdirs(str(tmp_path / 'A'), str(tmp_path / 'B'),
                                   'readout', 'readout')
