r"""Two trackers' TAP-Vid results on the same videos, paired by video.

Reads two per-video metric tables written by `vgmae_jax.evals.evaluator`
(`<workdir>/<tag>/metrics_<tracker>.csv`, one row per video), e.g. the
frozen readouts of two encoders evaluated in separate runs, and prints each
one's mean +- s.e. over videos and their paired difference (a - b):

  python -m vgmae_jax.tools.paired_difference \
      --a=OUT_A/photos_tapvid_strided_256x256/metrics_readout.csv \
      --b=OUT_B/photos_tapvid_strided_256x256/metrics_readout.csv \
      [--metric=average_jaccard]

Printed in percent: per table the metric's mean +- s.e. (sample sd /
sqrt(n)) and its occlusion accuracy; the difference's mean +- paired s.e.,
on how many videos a is higher, and whether the difference exceeds twice
the combined s.e. sqrt(se_a^2 + se_b^2) (the test the paper's Table 1
claim is held to here). Both tables must have the same protocol, query
mode, resolution and videos (matched by `video_name`).
"""
import csv
from typing import Mapping, Sequence

from absl import flags
import numpy as np

from vgmae_jax import cli
from vgmae_jax.evals import tapvid_metrics

SETTINGS = ('protocol', 'query_mode', 'resolution')

FLAGS = flags.FLAGS


def read_table(path: str, flag: str) -> list[dict[str, str]]:
  """Rows of a metrics_<tracker>.csv; `flag` names the argument in errors."""
  with open(path, newline='') as f:
    rows = list(csv.DictReader(f))
  need = set(SETTINGS) | {'tracker', 'video_name'}
  if not rows or not need <= set(rows[0]):
    raise cli.UsageError(
        f'{flag}={path!r}: expected a metrics_<tracker>.csv of '
        f'vgmae_jax.evals.evaluator (columns {sorted(need)} and the TAP-Vid '
        f'metrics, one row per video), got '
        f'{"no rows" if not rows else sorted(rows[0])}')
  return rows


def _column(rows: Sequence[Mapping[str, str]], metric: str,
            order: Sequence[str]) -> np.ndarray:
  by_name = {r['video_name']: float(r[metric]) for r in rows}
  return np.asarray([by_name[name] for name in order], np.float64)


def _repeated_names(rows: Sequence[Mapping[str, str]]) -> list[str]:
  """The `video_name`s that occur in more than one row, sorted."""
  seen, repeated = set(), set()
  for row in rows:
    name = row['video_name']
    (repeated if name in seen else seen).add(name)
  return sorted(repeated)


def _mean_se(values: np.ndarray) -> tuple[float, float]:
  se = (values.std(ddof=1) / np.sqrt(len(values)) if len(values) > 1
        else float('nan'))
  return float(values.mean()), float(se)


def compare(rows_a: Sequence[Mapping[str, str]],
            rows_b: Sequence[Mapping[str, str]],
            metric: str = 'average_jaccard') -> dict[str, float]:
  """Paired comparison of two per-video tables (fractions, not percent).

  Returns:
    {'num_videos', 'mean_a', 'se_a', 'mean_b', 'se_b', 'oa_a', 'oa_b',
     'diff', 'diff_se' (paired), 'combined_se' (sqrt(se_a^2 + se_b^2)),
     'wins_a' (videos where a > b)}.

  Raises:
    ValueError: a table repeats a `video_name`, the tables differ in
      protocol, query mode, resolution or videos, or `metric` is not a
      TAP-Vid metric.
  """
  if metric not in tapvid_metrics.METRIC_NAMES:
    raise ValueError(f'metric: expected one of '
                     f'{list(tapvid_metrics.METRIC_NAMES)}, got {metric!r}')
  for key in SETTINGS:
    va, vb = {r[key] for r in rows_a}, {r[key] for r in rows_b}
    if va != vb:
      raise ValueError(f'the two tables differ in {key}: a has '
                       f'{sorted(va)}, b has {sorted(vb)}')
  for label, rows in (('a', rows_a), ('b', rows_b)):
    repeated = _repeated_names(rows)
    if repeated:
      raise ValueError(
          f'table {label} scores a video more than once (every video must '
          f'have one row): {len(repeated)} repeated video_name(s), e.g. '
          f'{repeated[:3]}')
  names_a = [r['video_name'] for r in rows_a]
  names_b = {r['video_name'] for r in rows_b}
  if set(names_a) != names_b:
    only_a = sorted(set(names_a) - names_b)[:3]
    only_b = sorted(names_b - set(names_a))[:3]
    raise ValueError(
        f'the two tables must score the same videos: a has '
        f'{len(names_a)} rows, b {len(rows_b)}; only in a: {only_a}, only '
        f'in b: {only_b}')
  a, b = _column(rows_a, metric, names_a), _column(rows_b, metric, names_a)
  oa_a = _column(rows_a, 'occlusion_accuracy', names_a)
  oa_b = _column(rows_b, 'occlusion_accuracy', names_a)
  (mean_a, se_a), (mean_b, se_b) = _mean_se(a), _mean_se(b)
  diff, diff_se = _mean_se(a - b)
  return {'num_videos': len(a), 'mean_a': mean_a, 'se_a': se_a,
          'mean_b': mean_b, 'se_b': se_b, 'oa_a': float(oa_a.mean()),
          'oa_b': float(oa_b.mean()), 'diff': diff, 'diff_se': diff_se,
          'combined_se': float(np.hypot(se_a, se_b)),
          'wins_a': int(np.sum(a > b))}


def exceeds(result: Mapping[str, float]) -> bool:
  """Whether |a - b| of a `compare` result exceeds twice the combined s.e."""
  return abs(result['diff']) > 2 * result['combined_se']


def format_comparison(result: Mapping[str, float], label_a: str,
                      label_b: str, metric: str) -> str:
  """The printed lines (percent)."""
  p = {k: 100 * v for k, v in result.items()
       if k not in ('num_videos', 'wins_a')}
  n = result['num_videos']
  return '\n'.join([
      f"a: {label_a}: {metric} {p['mean_a']:.2f} +- {p['se_a']:.2f} "
      f"(OA {p['oa_a']:.1f})",
      f"b: {label_b}: {metric} {p['mean_b']:.2f} +- {p['se_b']:.2f} "
      f"(OA {p['oa_b']:.1f})",
      f"a - b: {p['diff']:+.2f} +- {p['diff_se']:.2f} (paired s.e., {n} "
      f"videos; a higher on {result['wins_a']}/{n}); twice the combined "
      f"s.e. = {2 * p['combined_se']:.2f}: "
      f"{'exceeds' if exceeds(result) else 'does not exceed'} it"])


def main(argv):
  del argv  # cli.run rejects extra arguments
  tables = {}
  for flag in ('a', 'b'):
    path = cli.require_file(flag, getattr(FLAGS, flag),
                            'metrics_<tracker>.csv')
    tables[flag] = read_table(path, f'--{flag}')
  try:
    result = compare(tables['a'], tables['b'], FLAGS.metric)
  except ValueError as e:
    raise cli.UsageError(f'--a / --b: {e}') from e
  labels = [f"{rows[0]['tracker']} ({getattr(FLAGS, flag)})"
            for flag, rows in tables.items()]
  print(format_comparison(result, *labels, FLAGS.metric))


if __name__ == '__main__':
  flags.DEFINE_string('a', None, "first table (a metrics_<tracker>.csv)")
  flags.DEFINE_string('b', None, 'second table, same videos and settings')
  flags.DEFINE_string('metric', 'average_jaccard', 'TAP-Vid metric compared')
  flags.mark_flag_as_required('a')
  flags.mark_flag_as_required('b')
  cli.run(main)
