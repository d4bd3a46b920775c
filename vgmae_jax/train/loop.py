"""The training loop shared by pretraining (`trainer`) and the readout.

`run_steps` runs the updates from a start step to config.total_steps:
batches sharded over the mesh, finite checks at logging steps
(`finite_guard`), metric rows (`average_rows`, `StepTimer` rates and ETA),
checkpoints, preemption and periodic held-out evaluation. No model code.
"""
import math
import time
from typing import Any, Callable, Mapping, Sequence

from absl import logging
import jax
import numpy as np

from vgmae_jax.train import finite_guard
from vgmae_jax.train import metric_writers
from vgmae_jax.train import sharding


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


def resume_hint(ckpt: Any, start_verified: bool) -> str:
  """Where a stopped run resumes from and what to change, for its error line.

  Args:
    ckpt: the run's `checkpointing.Checkpointer` (pending saves are waited
      for, so their digest records count; `rerun_step` is the step named).
    start_verified: the run started from a verified state (scratch, or a
      checkpoint / release file whose digests passed).

  Returns:
    E.g. 'the newest verified checkpoint is step 10 in DIR (rerunning
    resumes from it) (lower config.lr or raise config.warmup_steps)'; after
    an unverified start, that start is named as the likely cause instead of
    the learning rate.
  """
  ckpt.wait_until_finished()
  rerun = ckpt.rerun_step()
  if rerun is None:
    where = ('no checkpoint to resume from was saved yet (rerunning starts '
             'from config.init_from or scratch)')
  elif rerun.verified:
    where = (f'the newest verified checkpoint is step {rerun.step} in '
             f'{ckpt.directory} (rerunning resumes from it)')
  else:
    where = (f'rerunning resumes from step {rerun.step} in {ckpt.directory}, '
             'saved without digests (unverified)')
  if start_verified:
    return f'{where} (lower config.lr or raise config.warmup_steps)'
  return (f'{where}; this run started from a state without digests (a '
          'checkpoint or release file saved before them), which may be what '
          'is broken: check it before changing config.lr')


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
    logging.info('First step of this run (compile + run) took %.1f s.',
                 self._t - self._start_time)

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


def _check_window(window: list, window_start: int,
                  guard: finite_guard.Monitor,
                  hint: Callable[[], str]) -> tuple[list, int | None]:
  """The applied (finite) rows of the steps since the last check.

  Args:
    window: the steps' metrics (on device), from step `window_start` on.
    window_start: the first step of `window`.
    guard: the run's `finite_guard.Monitor` (used when the rows carry the
      train step's finite_guard code).
    hint: () -> where to resume from, for the error line.

  Returns:
    (kept rows, number of skipped steps, or None without a guard code).

  Raises:
    FloatingPointError: a non-finite step the guard does not skip.
  """
  rows = jax.device_get(window)
  if rows and finite_guard.CODE_KEY in rows[0]:
    kept = guard.observe(rows, window_start, hint)
    skipped = len(rows) - len(kept)
    return kept, skipped
  bad = first_non_finite(rows, window_start)
  if bad is not None:
    raise FloatingPointError(
        f'Non-finite {bad[1]} = {bad[2]} at step {bad[0]}: stopping. The '
        f'state was not saved; {hint()}.')
  return rows, None


def _log_row(step: int, total: int, kept: list, skipped: int | None, *,
             timer: StepTimer, batch_size: int, writer: Any,
             format_line: Callable[[int, int, Mapping[str, Any]], str],
             is_main: bool) -> dict:
  """Averages the kept rows, adds the rates, writes the row and (on the
  main process) prints its line; returns the row."""
  row = average_rows(kept)
  row.pop(finite_guard.CODE_KEY, None)
  if skipped is not None:
    row['skipped_steps'] = float(skipped)
  row.update(timer.rates(step, batch_size))
  writer.write(step, row)
  if is_main:
    line = format_line(step, total, row)
    if row.get('skipped_steps'):
      line += (f" | {int(row['skipped_steps'])} non-finite "
               'update(s) skipped')
    print(line, flush=True)
  return row


def run_steps(config: Any, state: Any, train_fn: Callable, iterator: Any, *,
              start: int, mesh: jax.sharding.Mesh, ckpt: Any, writer: Any,
              watcher: Any, timer: StepTimer, stop_at_step: int | None,
              run_eval: Callable[[int, Any], Any],
              start_verified: bool = True,
              eval_every: int | None = None,
              format_line: Callable[[int, int, Mapping[str, Any]], str] = (
                  metric_writers.format_train_line)
              ) -> tuple[Any, dict, bool]:
  """The training loop from update `start + 1` to `config.total_steps`.

  Per step: next batch -> `shard_batch` -> `train_fn`; metrics stay on device
  until a logging/checkpoint/stop step, where every step since the last
  check is tested (before anything is saved): with the train step's
  `finite_guard` code by `config.on_nonfinite` (skipped steps are left out
  of the averages and counted as 'skipped_steps'), else the loss for
  NaN/Inf; then a row is written (`writer`), and/or the state is saved
  (`ckpt`).

  Args:
    config: the run's config (total_steps, log_every, checkpoint_every,
      batch_size and, unless `eval_every` is given, eval_every); pretraining
      and the readout share this loop.
    state: the (restored or fresh) TrainState at step `start`.
    train_fn: the jitted `train.trainer.train_step` (donates `state`).
    iterator: yields this process's batches from step `start` on (None if
      start >= total_steps).
    start: the number of updates already done.
    mesh, ckpt, writer, watcher, timer: the loop's services.
    stop_at_step: save and stop at this step (or None).
    run_eval: `run_eval(step, params)` runs the held-out eval (every
      `eval_every` steps, 0 = never inside the loop).
    start_verified: whether `state` is known good (scratch, or restored
      from a checkpoint or release file whose digests passed); a
      non-finite step after an unverified start names that start as the
      likely cause instead of suggesting a lower learning rate.
    eval_every: overrides config.eval_every.
    format_line: `format_line(step, total, row)` -> the stdout line.

  Returns:
    (state, last_row, stopped): the newest state, the last logged row and
    whether the loop stopped early (preemption/stop_at_step; saved).

  Raises:
    FloatingPointError: a non-finite step under 'stop' (or too many skips);
      one line naming the step, what went non-finite and the newest
      verified checkpoint to resume from. Nothing non-finite is ever saved.
  """
  total = int(config.total_steps)
  if eval_every is None:
    eval_every = config.eval_every
  local_batch = sharding.local_batch_size(config.batch_size, mesh)
  last_saved = ckpt.latest_step()
  last_row, window, window_start = {}, [], start + 1
  is_main = jax.process_index() == 0

  guard = finite_guard.Monitor.from_config(config)

  def hint():
    return resume_hint(ckpt, start_verified)

  for step in range(start + 1, total + 1):  # step = updates done after it
    batch = next(iterator)
    if batch['video'].shape[0] != local_batch:
      raise ValueError(f"batch['video']: expected {local_batch} clips per "
                       f"process, got {batch['video'].shape}")
    state, metrics = train_fn(state, sharding.shard_batch(batch, mesh))
    window.append(metrics)
    if step == start + 1:
      jax.block_until_ready(metrics)
      timer.mark_start(step)
    is_log = step % config.log_every == 0 or step == total
    is_ckpt = step % config.checkpoint_every == 0 or step == total
    stop = step < total and (watcher.should_stop(step)
                             or step == stop_at_step)
    if is_log or is_ckpt or stop:
      kept, skipped = _check_window(window, window_start, guard, hint)
    if is_log:
      last_row = _log_row(step, total, kept, skipped, timer=timer,
                          batch_size=config.batch_size, writer=writer,
                          format_line=format_line, is_main=is_main)
      window, window_start = [], step + 1
    if (is_ckpt or stop) and last_saved != step:
      ckpt.save(step, state, config=config, data_position=step)
      last_saved = step
    if stop:
      ckpt.wait_until_finished()
      logging.info('Stopped at step %d (preemption/stop request); checkpoint '
                   'saved in %s. Rerun the same command to resume.', step,
                   ckpt.directory)
      return state, last_row, True
    if eval_every and step % eval_every == 0 and step != total:
      run_eval(step, state.params)
  return state, last_row, False


