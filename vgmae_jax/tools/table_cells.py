"""Table cells and the tables.md / tables.json writer of `paper_tables`.

Cells: readout metrics in percent, one value per metric for one seed, else
'mean ± sd' strings and a per-seed AJ cell (`seed_cells`).
"""
import json
import os
from typing import Any, Mapping, Sequence

import jax
import ml_collections
import numpy as np

from vgmae_jax.train import metric_writers

METRICS = (('AJ', 'average_jaccard'), ('<d_avg>', 'average_pts_within_thresh'),
           ('OA', 'occlusion_accuracy'))


def metric_cells(final: Mapping[str, Any], tracker: str) -> list[float]:
  """METRICS of `tracker` in a final_metrics dict, in percent."""
  return [100 * float(final[f'eval/{tracker}/{key}']) for _, key in METRICS]


def seed_cells(values: Sequence[Sequence[float]]) -> list[float | str]:
  """Table cells of per-seed metric rows [seeds][metrics]: the values for
  one seed, else 'mean ± sd' strings (sample sd) and then a last cell with
  every seed's first metric (AJ)."""
  if len(values) == 1:
    return list(values[0])
  arr = np.asarray(values, np.float64)
  return [*(f'{m:.1f} ± {sd:.1f}'
            for m, sd in zip(arr.mean(0), arr.std(0, ddof=1))),
          ', '.join(f'{v:.1f}' for v in arr[:, 0])]


def readout_cells(runs: Sequence[Mapping[str, Any]]) -> list[float | str]:
  """`seed_cells` of the readout metrics of runs (one per readout seed)."""
  return seed_cells([metric_cells(run['final'], 'readout') for run in runs])


def seed_columns(config: ml_collections.ConfigDict) -> list[str]:
  """The extra column of readout tables with several readout seeds."""
  n = int(config.readout_repeats)
  return [f'AJ per seed ({n} seeds)'] if n > 1 else []


def mean_cells(means: Mapping[str, float]) -> list[float]:
  """METRICS of a dataset-means dict (fractions), in percent."""
  return [100 * float(means[key]) for _, key in METRICS]


def psnr_cell(final: Mapping[str, Any]) -> str:
  """'<psnr> dB (floor <floor>)' of a pretraining run (else its eval loss)."""
  if 'eval/psnr' not in final:
    return f'loss {float(final.get("eval/loss", float("nan"))):.4f}'
  return (f'{float(final["eval/psnr"]):.2f} dB (floor '
          f'{float(final["eval/psnr_floor"]):.2f})')


def format_table(table: Mapping[str, Any]) -> str:
  """One table as markdown (numbers with 1 decimal)."""
  def cell(v):
    return f'{v:.1f}' if isinstance(v, float) else str(v)
  lines = [f'**{table["title"]}**', '',
           '| ' + ' | '.join(table['columns']) + ' |',
           '|' + '---|' * len(table['columns'])]
  lines += ['| ' + ' | '.join(cell(v) for v in row) + ' |'
            for row in table['rows']]
  return '\n'.join(lines)


def write_tables(workdir: str, config: ml_collections.ConfigDict,
                 results: Mapping[str, Any], command: str,
                 wall_time_s: float) -> str:
  """Writes tables.md / tables.json; returns the markdown."""
  parts = [f'# Video-GMAE comparisons (small scale)', '',
           f'Command: `{command}`', '',
           f'Wall time: {wall_time_s / 60:.1f} min on '
           f'{jax.devices()[0].device_kind} ({os.cpu_count()} cores).', '',
           results['scale'], '',
           *[format_table(t) + '\n' for t in results['tables']],
           'Runs (wall s): ' + ', '.join(
               f'{k} {v:.0f}' for k, v in results['wall'].items())]
  text = '\n'.join(parts) + '\n'
  if jax.process_index() == 0:
    os.makedirs(workdir, exist_ok=True)
    with open(os.path.join(workdir, 'tables.md'), 'w') as f:
      f.write(text)
    metric_writers.write_json(os.path.join(workdir, 'tables.json'), {
        'command': command, 'wall_time_s': wall_time_s,
        'config': json.loads(config.to_json_best_effort()), **results})
  return text
