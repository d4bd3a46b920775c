r"""Two evaluator workdirs compared table by table, paired by video.

`vgmae_jax.evals.evaluator` writes one per-video table per dataset setting
and tracker: `<workdir>/<tag>/metrics_<tracker>.csv` (tag e.g.
`photos_tapvid_strided_256x256`). This tool finds every tag both workdirs
scored and, for each, pairs tracker `--tracker_a` of `--a` with tracker
`--tracker_b` of `--b` (`tools.paired_difference.compare`), printing one row
per tag:

  python -m vgmae_jax.tools.compare_evals --a=OUT_VGMAE --b=OUT_PIXEL \
      --tracker_a=readout --tracker_b=readout [--metric=average_jaccard]
  # a readout against zero motion scored in the same run:
  python -m vgmae_jax.tools.compare_evals --a=OUT --b=OUT \
      --tracker_a=readout --tracker_b=zero_motion

Columns (percent): the videos paired, each side's mean +- s.e. over videos
(and its occlusion accuracy), the paired difference a - b +- its s.e., on
how many videos a is higher, twice the combined s.e. sqrt(se_a^2 + se_b^2)
and whether |a - b| exceeds it (the test the paper's Table 1 claim is held
to here). `--format=markdown` prints the same rows as a Markdown table.
`--by_background` adds, after each table of held-out photo videos, one row
per background photo (`photo_sets.video_background`; validation and test
each draw on three photos, so a difference can belong to one of them):

  python -m vgmae_jax.tools.compare_evals --a=OUT_A --b=OUT_B \
      --tracker_a=zero_shot --tracker_b=zero_shot --by_background
  # rows 'photos_tapvid_first_256x256', 'photos_tapvid_first_256x256 /
  # chelsea', ... (s.e. nan where a photo is behind one video)
"""
import glob
import os
from typing import Mapping, Sequence

from absl import flags

from vgmae_jax import cli
from vgmae_jax.data import photo_sets
from vgmae_jax.tools import paired_difference

FLAGS = flags.FLAGS

COLUMNS = ('table', 'videos', 'a', 'b', 'a - b', 'a higher',
           '2 x combined s.e.', 'exceeds')


def find_tables(workdir: str, tracker: str) -> dict[str, str]:
  """tag -> path of `<workdir>/<tag>/metrics_<tracker>.csv`."""
  pattern = os.path.join(glob.escape(workdir), '*',
                         f'metrics_{glob.escape(tracker)}.csv')
  return {os.path.basename(os.path.dirname(p)): p
          for p in sorted(glob.glob(pattern))}


def by_background(tag: str, rows_a: Sequence[Mapping[str, str]],
                  rows_b: Sequence[Mapping[str, str]],
                  metric: str = 'average_jaccard'
                  ) -> list[tuple[str, dict[str, float]]]:
  """('<tag> / <photo>', comparison of that photo's videos) per photo.

  Videos whose name is not a held-out photo video's
  (`photo_sets.video_background` is None) are left out; no photo video,
  no row. The two tables must already compare (the same videos).
  """
  names = {}
  for row in rows_a:
    photo = photo_sets.video_background(row['video_name'])
    if photo is not None:
      names.setdefault(photo, set()).add(row['video_name'])
  results = []
  for photo in sorted(names):
    picked = [[r for r in rows if r['video_name'] in names[photo]]
              for rows in (rows_a, rows_b)]
    results.append((f'{tag} / {photo}',
                    paired_difference.compare(*picked, metric)))
  return results


def compare_workdirs(workdir_a: str, workdir_b: str, tracker_a: str,
                     tracker_b: str, metric: str = 'average_jaccard',
                     split_by_background: bool = False
                     ) -> list[tuple[str, dict[str, float]]]:
  """(tag, `paired_difference.compare` result) for each tag both score.

  With `split_by_background`, each tag's row is followed by its
  `by_background` rows.

  Raises:
    ValueError: a workdir has no table of its tracker, the two share no
      tag (naming what each has), or a pair of tables cannot be compared
      (naming the tag).
  """
  found = {}
  for label, workdir, tracker in (('a', workdir_a, tracker_a),
                                  ('b', workdir_b, tracker_b)):
    found[label] = find_tables(workdir, tracker)
    if not found[label]:
      raise ValueError(
          f'--{label}={workdir!r}: no <tag>/metrics_{tracker}.csv in it '
          f'(an evaluator workdir that ran tracker {tracker!r})')
  tags = sorted(set(found['a']) & set(found['b']))
  if not tags:
    raise ValueError(f'--a and --b share no evaluated table: a has '
                     f'{sorted(found["a"])}, b has {sorted(found["b"])}')
  results = []
  for tag in tags:
    rows = [paired_difference.read_table(found[label][tag], f'--{label}')
            for label in ('a', 'b')]
    try:
      results.append((tag, paired_difference.compare(*rows, metric)))
    except ValueError as e:
      raise ValueError(f'table {tag}: {e}') from e
    if split_by_background:
      results.extend(by_background(tag, *rows, metric))
  return results


def format_rows(results: Sequence[tuple[str, Mapping[str, float]]]
                ) -> list[tuple[str, ...]]:
  """One tuple of COLUMNS strings per compared table (percent)."""
  rows = []
  for tag, r in results:
    p = {k: 100 * v for k, v in r.items()
         if k not in ('num_videos', 'wins_a')}
    n = r['num_videos']
    rows.append((
        tag, str(n),
        f"{p['mean_a']:.2f} +- {p['se_a']:.2f} (OA {p['oa_a']:.1f})",
        f"{p['mean_b']:.2f} +- {p['se_b']:.2f} (OA {p['oa_b']:.1f})",
        f"{p['diff']:+.2f} +- {p['diff_se']:.2f}",
        f"{r['wins_a']}/{n}", f"{2 * p['combined_se']:.2f}",
        'yes' if paired_difference.exceeds(r) else 'no'))
  return rows


def render(rows: Sequence[Sequence[str]], fmt: str) -> str:
  """The table as aligned text ('text') or Markdown ('markdown')."""
  table = [COLUMNS] + [tuple(r) for r in rows]
  if fmt == 'markdown':
    lines = ['| ' + ' | '.join(r) + ' |' for r in table]
    lines.insert(1, '|' + '---|' * len(COLUMNS))
    return '\n'.join(lines)
  widths = [max(len(r[i]) for r in table) for i in range(len(COLUMNS))]
  return '\n'.join('  '.join(c.ljust(w) for c, w in zip(r, widths)).rstrip()
                   for r in table)


def main(argv):
  del argv  # cli.run rejects extra arguments
  if FLAGS.format not in ('text', 'markdown'):
    raise cli.UsageError(f"--format: expected 'text' or 'markdown', got "
                         f'{FLAGS.format!r}')
  for flag in ('a', 'b'):
    path = cli.require_path(flag, getattr(FLAGS, flag), 'evaluator workdir')
    if not os.path.isdir(path):
      raise cli.UsageError(f'--{flag}: expected an evaluator workdir (a '
                           f'directory), got a file: {path!r}')
  try:
    results = compare_workdirs(FLAGS.a, FLAGS.b, FLAGS.tracker_a,
                               FLAGS.tracker_b, FLAGS.metric,
                               FLAGS.by_background)
  except ValueError as e:
    raise cli.UsageError(str(e)) from e
  print(f'a: {FLAGS.tracker_a} in {FLAGS.a}\nb: {FLAGS.tracker_b} in '
        f'{FLAGS.b}\nmetric: {FLAGS.metric} (percent; mean +- s.e. over '
        'videos, paired difference)')
  print(render(format_rows(results), FLAGS.format))


if __name__ == '__main__':
  flags.DEFINE_string('a', None, 'first evaluator workdir')
  flags.DEFINE_string('b', None, 'second evaluator workdir (may be --a)')
  flags.DEFINE_string('tracker_a', 'readout', "--a's tracker compared")
  flags.DEFINE_string('tracker_b', 'readout', "--b's tracker compared")
  flags.DEFINE_string('metric', 'average_jaccard', 'TAP-Vid metric compared')
  flags.DEFINE_string('format', 'text', "'text' or 'markdown'")
  flags.DEFINE_bool('by_background', False,
                    'also one row per background photo of held-out photo '
                    'videos')
  flags.mark_flag_as_required('a')
  flags.mark_flag_as_required('b')
  cli.run(main)
