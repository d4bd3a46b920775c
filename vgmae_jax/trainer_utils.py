"""Helpers for the training loop in `vgmae_jax.train` (no model code here).

Finite checks, step timing / ETA, metric averaging, `config.init_from`
loading and the final-metrics file.
"""
import json
import math
import os
import time
from typing import Any, Mapping, Sequence

from absl import logging
import flax
import jax
import numpy as np

from vgmae_jax import checkpointing


def average_rows(rows: Sequence[Mapping[str, Any]]) -> dict[str, float]:
  """Per-key mean of host metric dicts (NaN/Inf propagate)."""
  keys = rows[0].keys() if rows else ()
  return {k: float(np.mean([np.asarray(r[k], np.float64) for r in rows]))
          for k in keys}


def first_non_finite(rows: Sequence[Mapping[str, Any]], first_step: int,
                     keys: Sequence[str] = ('loss',)) -> tuple[int, str,
                                                              float] | None:
  """(step, key, value) of the first non-finite `keys` entry, or None.

  Args:
    rows: per-step host metrics; rows[i] belongs to update `first_step + i`
      (1-based step numbers: the state after that update).
    first_step: the step of rows[0].
    keys: metric names to check.
  """
  for i, row in enumerate(rows):
    for key in keys:
      if key in row and not math.isfinite(float(row[key])):
        return first_step + i, key, float(row[key])
  return None


class StepTimer:
  """Steps/s between logging steps, excluding the first (compiling) step."""

  def __init__(self, total_steps: int):
    self.total_steps = total_steps
    self._t = None
    self._step = None
    self._start_time = time.time()

  def mark_start(self, step: int) -> None:
    """Call once the first step (compilation) of this run has finished."""
    self._t, self._step = time.time(), step

  def rates(self, step: int, batch_size: int) -> dict[str, float]:
    """{'steps_per_s', 'examples_per_s', 'eta_s'} since the last call."""
    now = time.time()
    if self._t is None or step <= self._step:
      rate = float('nan')
    else:
      rate = (step - self._step) / max(now - self._t, 1e-9)
    self._t, self._step = now, step
    eta = (self.total_steps - step) / rate if rate > 0 else float('nan')
    return {'steps_per_s': rate, 'examples_per_s': rate * batch_size,
            'eta_s': eta}

  def elapsed(self) -> float:
    return time.time() - self._start_time


def _check_same_structure(loaded: Any, abstract: Any, source: str) -> None:
  flat_loaded = flax.traverse_util.flatten_dict(flax.core.unfreeze(loaded),
                                                sep='/')
  flat_abstract = flax.traverse_util.flatten_dict(
      flax.core.unfreeze(abstract), sep='/')
  missing = sorted(set(flat_abstract) - set(flat_loaded))
  unexpected = sorted(set(flat_loaded) - set(flat_abstract))
  wrong = sorted(k for k in set(flat_abstract) & set(flat_loaded)
                 if tuple(np.shape(flat_loaded[k]))
                 != tuple(flat_abstract[k].shape))
  if missing or unexpected or wrong:
    raise ValueError(
        f'config.init_from={source!r} does not match the model: missing '
        f'{missing[:5]}, unexpected {unexpected[:5]}, wrong shapes '
        f'{[(k, np.shape(flat_loaded[k]), flat_abstract[k].shape) for k in wrong[:5]]}')


def load_init_params(path: str, abstract_state: Any) -> Any:
  """Params for `config.init_from`, placed like `abstract_state.params`.

  Args:
    path: an `.npz` from `checkpointing.export_npz`, a checkpoint directory,
      or a workdir containing `checkpoints/` (the newest step is used; its
      state must have the structure of `abstract_state`).
    abstract_state: TrainState of ShapeDtypeStructs with shardings.

  Returns:
    The params pytree (jax.Arrays in the abstract shardings).
  """
  target = abstract_state.params
  if path.endswith('.npz'):
    loaded = checkpointing.load_npz(path)
    _check_same_structure(loaded, target, path)
    flat = flax.traverse_util.flatten_dict(flax.core.unfreeze(loaded),
                                           sep='/')
    flat_target = flax.traverse_util.flatten_dict(
        flax.core.unfreeze(target), sep='/')
    arrays = [jax.device_put(np.asarray(flat[k], flat_target[k].dtype),
                             flat_target[k].sharding) for k in flat_target]
    return flax.traverse_util.unflatten_dict(dict(zip(flat_target, arrays)),
                                             sep='/')
  ckpt_dir = path
  if os.path.isdir(os.path.join(path, 'checkpoints')):
    ckpt_dir = os.path.join(path, 'checkpoints')
  with checkpointing.Checkpointer(ckpt_dir, read_only=True) as ckpt:
    state, _ = ckpt.restore(abstract_state)
  return state.params


def write_json(path: str, obj: Mapping[str, Any]) -> None:
  """Atomically writes a JSON file (non-finite floats become strings)."""
  def clean(v):
    if isinstance(v, dict):
      return {k: clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
      return [clean(x) for x in v]
    if isinstance(v, (np.floating, np.integer, np.ndarray)):
      v = np.asarray(v).tolist()
    if isinstance(v, float) and not math.isfinite(v):
      return str(v)
    return v
  tmp = path + '.tmp'
  with open(tmp, 'w') as f:
    json.dump(clean(dict(obj)), f, indent=2, sort_keys=True)
  os.replace(tmp, path)


def log_eval_side_by_side(step: int, metrics: Mapping[str, float]) -> str:
  """Prints (process 0) and returns 'eval PSNR x dB vs mean-colour floor y dB (+z dB)'."""
  if 'eval/psnr' not in metrics:
    line = f'eval @ step {step}: loss {metrics.get("eval/loss", float("nan")):.4f}'
  else:
    psnr, floor = metrics['eval/psnr'], metrics['eval/psnr_floor']
    line = (f'eval @ step {step}: reconstruction PSNR {psnr:.2f} dB vs '
            f'mean-colour floor {floor:.2f} dB ({psnr - floor:+.2f} dB)')
  if jax.process_index() == 0:
    print(line, flush=True)
  return line
