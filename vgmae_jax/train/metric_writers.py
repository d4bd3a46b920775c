"""Metric writers for the training loop: stdout, TensorBoard, JSONL, JSON.

Only process 0 writes (other processes get no-op writers). Files in `workdir`:
  `metrics.jsonl`: one JSON object per logging step (train rows: `step`,
    `loss`, `psnr`, `psnr_floor`, `lr`, `l2_grads`, ..., `steps_per_s`;
    eval rows: `step`, `eval/psnr`, `eval/psnr_floor`, ...);
  `tensorboard/`: TensorBoard scalars (tag `train/<key>` or `eval/<key>`),
    written by `flax.metrics.tensorboard.SummaryWriter` (needs tensorflow and
    tensorboard, the `train` extra; without them a warning, no events);
  `final_metrics.json` and other result files: `write_json` (atomic);
  (`training_curve.png` is drawn from `read_jsonl(metrics.jsonl)` by
  `viz.plots.plot_training_curves`.)
"""
import json
import math
import os
from typing import Any, Mapping

from absl import logging
import numpy as np


def json_safe(value: Any) -> Any:
  """`value` with numpy / JAX arrays and scalars as Python values, for JSON.

  Dicts, lists and tuples are cleaned recursively (tuples become lists);
  arrays become nested lists, numpy scalars Python scalars; non-finite
  floats become the strings 'nan', 'inf', '-inf' (JSON has no NaN/Inf; the
  string keeps it readable). Everything else is returned as is.
  """
  if isinstance(value, Mapping):
    return {k: json_safe(v) for k, v in value.items()}
  if isinstance(value, (list, tuple)):
    return [json_safe(v) for v in value]
  if isinstance(value, np.generic) or hasattr(value, '__array__'):
    value = np.asarray(value).tolist()
    if isinstance(value, list):
      return json_safe(value)
  if isinstance(value, float) and not math.isfinite(value):
    return str(value)
  return value


def format_duration(seconds: float) -> str:
  """'1h02m', '3m05s' or '12s'."""
  if not math.isfinite(seconds) or seconds < 0:
    return '?'
  seconds = int(round(seconds))
  hours, rest = divmod(seconds, 3600)
  minutes, secs = divmod(rest, 60)
  if hours:
    return f'{hours}h{minutes:02d}m'
  if minutes:
    return f'{minutes}m{secs:02d}s'
  return f'{secs}s'


def format_train_line(step: int, total_steps: int,
                      row: Mapping[str, Any]) -> str:
  """The readable stdout line for one logging step."""
  def get(key, fmt):
    value = row.get(key)
    if value is None or not math.isfinite(float(value)):
      return '-'
    return format(value, fmt)
  return (f'step {step:>6d}/{total_steps} | loss {get("loss", ".4f")} | '
          f'psnr {get("psnr", ".2f")} dB (floor {get("psnr_floor", ".2f")}) | '
          f'lr {get("lr", ".2e")} | grad {get("l2_grads", ".3f")} | '
          f'{get("steps_per_s", ".2f")} steps/s, '
          f'{get("examples_per_s", ".1f")} clips/s | '
          f'ETA {format_duration(row.get("eta_s", float("nan")))}')


class MetricWriter:
  """Writes metric rows to stdout, TensorBoard and `metrics.jsonl`."""

  def __init__(self, workdir: str, *, enabled: bool = True,
               tensorboard: bool = True):
    """Creates the writer.

    Args:
      workdir: the run directory.
      enabled: False makes every method a no-op (non-zero processes).
      tensorboard: also write TensorBoard event files (the `train` extra).
    """
    self.enabled = enabled
    self.workdir = workdir
    self.jsonl_path = os.path.join(workdir, 'metrics.jsonl')
    self._tb = None
    if not enabled:
      return
    os.makedirs(workdir, exist_ok=True)
    if tensorboard:
      try:
        import tensorflow as tf  # pylint: disable=g-import-not-at-top
        tf.config.set_visible_devices([], 'GPU')   # TF must not take GPU memory
        # pylint: disable-next=g-import-not-at-top
        from flax.metrics import tensorboard as flax_tensorboard
        self._tb = flax_tensorboard.SummaryWriter(
            os.path.join(workdir, 'tensorboard'), auto_flush=False)
      except Exception as e:  # pylint: disable=broad-except
        logging.warning('TensorBoard writer disabled (%s).', e)

  def truncate_after(self, step: int) -> None:
    """Drops JSONL rows with `step` > `step` (rows of a run that is resumed).

    After a crash or preemption the previous run may have logged steps past
    its last checkpoint; the resumed run logs them again.
    """
    if not self.enabled or not os.path.exists(self.jsonl_path):
      return
    kept = [row for row in read_jsonl(self.jsonl_path)
            if int(row.get('step', 0)) <= step]
    tmp = self.jsonl_path + '.tmp'
    with open(tmp, 'w') as f:
      for row in kept:
        f.write(json.dumps(row) + '\n')
    os.replace(tmp, self.jsonl_path)

  def write(self, step: int, scalars: Mapping[str, Any], *,
            prefix: str = 'train') -> None:
    """Appends one JSON row and writes TensorBoard scalars.

    Args:
      step: the training step (number of completed updates).
      scalars: flat dict of scalars. Keys already containing '/' (e.g.
        'eval/psnr') are kept; others get `prefix/` in TensorBoard only.
      prefix: TensorBoard tag prefix for keys without '/'.
    """
    if not self.enabled:
      return
    row = {'step': int(step)}
    row.update({k: json_safe(v) for k, v in scalars.items()})
    with open(self.jsonl_path, 'a') as f:
      f.write(json.dumps(row) + '\n')
    if self._tb is not None:
      for key, value in scalars.items():
        if np.ndim(value) == 0:
          tag = key if '/' in key else f'{prefix}/{key}'
          self._tb.scalar(tag, np.float32(value), int(step))
      self._tb.flush()

  def close(self) -> None:
    if self._tb is not None:
      self._tb.close()
      self._tb = None


def read_jsonl(path: str) -> list[dict[str, Any]]:
  """Reads `metrics.jsonl` (skips malformed lines of an interrupted write)."""
  rows = []
  if not os.path.exists(path):
    return rows
  with open(path) as f:
    for line in f:
      line = line.strip()
      if not line:
        continue
      try:
        rows.append(json.loads(line))
      except json.JSONDecodeError:
        logging.warning('Skipping malformed line in %s: %r', path, line[:80])
  return rows


def write_json(path: str, obj: Mapping[str, Any]) -> None:
  """Atomically writes a JSON file (cleaned by `json_safe`)."""
  tmp = path + '.tmp'
  with open(tmp, 'w') as f:
    json.dump(json_safe(dict(obj)), f, indent=2, sort_keys=True)
  os.replace(tmp, path)
