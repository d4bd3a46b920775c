"""compare_evals: two evaluator workdirs compared table by table."""
import numpy as np
import pytest
from test_paired_difference import write_table  # pylint: disable=g-bad-import-order

from vgmae_jax.data import photo_scenes
from vgmae_jax.data import photo_sets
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


def test_rows_split_by_background_photo(tmp_path):
  """`split_by_background`: after a photo table's row, one row per
  background photo, each the paired comparison of exactly that photo's
  videos; the photo is read from the family's own generated video (so the
  family must not change it). A table of other videos gets no extra row.

  Catches: videos grouped under the wrong photo, a group that mixes in
  other videos or loses some, rows for tables that are not photo videos."""
  tag, other = 'photos_tapvid_first_256x256', 'davis_tapvid_first_256x256'
  names = [f'photos_validation_lighting/{i}' for i in range(6)]
  a = np.array([0.30, 0.10, 0.25, 0.05, 0.40, 0.20])
  b = np.array([0.20, 0.12, 0.21, 0.01, 0.30, 0.26])
  for side, values in (('A', a), ('B', b)):
    write_table(tmp_path / side / tag, 'zero_shot', values, names=names,
                query_mode='first')
    write_table(tmp_path / side / other, 'zero_shot', values,
                names=[f'davis/{i}' for i in range(6)], query_mode='first')
  results = compare_evals.compare_workdirs(
      str(tmp_path / 'A'), str(tmp_path / 'B'), 'zero_shot', 'zero_shot',
      split_by_background=True)
  photos = np.array([photo_scenes.generate_video(
      photo_scenes.split_seed('validation', i), split='validation',
      num_frames=3, resolution=16, num_points=2, return_aux=True,
      **photo_sets.family_kwargs('lighting'))['aux']['scene']['background']
                     for i in range(6)])
  assert len(set(photos)) >= 2  # these six videos show more than one photo
  expected = [other, tag] + [f'{tag} / {p}' for p in sorted(set(photos))]
  assert [t for t, _ in results] == expected
  for (t, r), photo in zip(results[2:], sorted(set(photos))):
    pick = photos == photo
    assert r['num_videos'] == pick.sum(), t
    np.testing.assert_allclose(r['diff'], (a - b)[pick].mean())
    np.testing.assert_allclose(r['mean_a'], a[pick].mean())
  assert len(compare_evals.compare_workdirs(
      str(tmp_path / 'A'), str(tmp_path / 'B'), 'zero_shot',
      'zero_shot')) == 2  # off by default


def test_video_background_reads_only_held_out_photo_names():
  assert photo_sets.video_background('photos_test/3') == (
      photo_scenes.generate_video(
          photo_scenes.split_seed('test', 3), split='test', num_frames=2,
          resolution=16, num_points=1, pool='all',
          return_aux=True)['aux']['scene']['background'])
  assert photo_sets.video_background('photos_test/3') in (
      photo_scenes.PHOTO_SPLITS['test'])
  for name in ('davis/0', 'photos_train/0', 'photos_test_nosuch/0',
               'photos_test/x', 'photos_validation/1/2'):
    assert photo_sets.video_background(name) is None, name
