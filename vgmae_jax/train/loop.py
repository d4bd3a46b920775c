"""Helpers for `vgmae_jax.train` (no model code here).

The step loop (`run_steps`), held-out evaluation over clips
(`evaluate_clips`), finite checks, step timing / ETA, metric averaging,
`config.init_from` loading and JSON output.
"""
import json
import math
import os
import time
from typing import Any, Callable, Mapping, Sequence

from absl import logging
import flax
import jax
import jax.numpy as jnp
import numpy as np

from vgmae_jax import checkpointing
from vgmae_jax import finite_guard
from vgmae_jax import metric_writers
from vgmae_jax import sharding
from vgmae_jax import viz
from vgmae_jax import viz_figures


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
    shapes = [(k, np.shape(flat_loaded[k]), flat_abstract[k].shape)
              for k in wrong[:5]]
    raise ValueError(
        f'config.init_from={source!r} does not match the model: missing '
        f'{missing[:5]}, unexpected {unexpected[:5]}, wrong shapes {shapes}')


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
    def place(value, target):  # every process has the whole file
      value = np.asarray(value, target.dtype)
      return jax.make_array_from_callback(value.shape, target.sharding,
                                          lambda index: value[index])
    arrays = [place(flat[k], flat_target[k]) for k in flat_target]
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
  """Prints (process 0) and returns the eval line: PSNR next to the floor.

  'eval @ step s: reconstruction PSNR x dB vs mean-colour floor y dB (+z dB)'
  and, where present, '; unmasked x' dB (+z' dB)' (`eval/psnr_full`).
  """
  if 'eval/psnr' not in metrics:
    loss = metrics.get('eval/loss', float('nan'))
    line = f'eval @ step {step}: loss {loss:.4f}'
  else:
    psnr, floor = metrics['eval/psnr'], metrics['eval/psnr_floor']
    line = (f'eval @ step {step}: reconstruction PSNR {psnr:.2f} dB vs '
            f'mean-colour floor {floor:.2f} dB ({psnr - floor:+.2f} dB)')
    if 'eval/psnr_full' in metrics:
      full = metrics['eval/psnr_full']
      line += f'; unmasked {full:.2f} dB ({full - floor:+.2f} dB)'
  if jax.process_index() == 0:
    print(line, flush=True)
  return line


def evaluate_clips(eval_fn: Callable, params: Any, clips: np.ndarray,
                   mesh: jax.sharding.Mesh, rng: jax.Array,
                   batch_size: int) -> dict[str, float]:
  """Means of `eval_fn` per-clip metrics over `clips` [n, T, H, W, 3].

  Every process holds all clips (deterministic); chunks are padded to a
  multiple of the device count and the padding is dropped.
  """
  ndev = mesh.devices.size
  chunk = max(ndev, -(-min(batch_size, len(clips)) // ndev) * ndev)
  data_sharding = sharding.data_sharding(mesh)
  sums, count = {}, 0
  for i, start in enumerate(range(0, len(clips), chunk)):
    part = np.asarray(clips[start:start + chunk], np.float32)
    valid = len(part)
    if valid < chunk:
      part = np.concatenate([part, np.repeat(part[:1], chunk - valid, 0)])
    video = jax.make_array_from_callback(part.shape, data_sharding,
                                         lambda idx, p=part: p[idx])
    key = sharding.replicate(jax.device_get(jax.random.fold_in(rng, i)), mesh)
    out = jax.device_get(eval_fn(params, {'video': video}, key))
    for k, v in out.items():
      sums[k] = sums.get(k, 0.0) + float(np.sum(v[:valid]))
    count += valid
  return {f'eval/{k}': v / max(count, 1) for k, v in sums.items()}


def run_steps(config: Any, state: Any, train_fn: Callable, iterator: Any, *,
              start: int, mesh: jax.sharding.Mesh, ckpt: Any, writer: Any,
              watcher: Any, timer: StepTimer, stop_at_step: int | None,
              run_eval: Callable[[int, Any], Any],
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
    train_fn: the jitted `train.train_step` (donates `state`).
    iterator: yields this process's batches from step `start` on (None if
      start >= total_steps).
    start: the number of updates already done.
    mesh, ckpt, writer, watcher, timer: the loop's services.
    stop_at_step: save and stop at this step (or None).
    run_eval: `run_eval(step, params)` runs the held-out eval (every
      `eval_every` steps, 0 = never inside the loop).
    eval_every: overrides config.eval_every.
    format_line: `format_line(step, total, row)` -> the stdout line.

  Returns:
    (state, last_row, stopped): the newest state, the last logged row and
    whether the loop stopped early (preemption/stop_at_step; saved).

  Raises:
    FloatingPointError: a non-finite step under 'stop' (or too many skips);
      one line naming the step, what went non-finite and the checkpoint to
      resume from. Nothing non-finite is ever saved.
  """
  total = int(config.total_steps)
  if eval_every is None:
    eval_every = config.eval_every
  local_batch = sharding.local_batch_size(config.batch_size, mesh)
  last_saved = ckpt.latest_step()
  last_row, window, window_start = {}, [], start + 1
  is_main = jax.process_index() == 0

  guard = finite_guard.Monitor.from_config(config)

  def resume_hint():
    ckpt.wait_until_finished()
    latest = ckpt.latest_step()
    if latest is None:
      return ('no checkpoint was saved yet (rerunning starts from '
              'config.init_from or scratch)')
    return (f'the last good checkpoint is step {latest} in {ckpt.directory} '
            '(rerunning resumes from it)')

  def check_window():
    """The applied (finite) rows of the window; raises on a bad state."""
    rows = jax.device_get(window)
    if rows and finite_guard.CODE_KEY in rows[0]:
      kept = guard.observe(rows, window_start, resume_hint)
      skipped = len(rows) - len(kept)
      return kept, skipped
    bad = first_non_finite(rows, window_start)
    if bad is not None:
      raise FloatingPointError(
          f'Non-finite {bad[1]} = {bad[2]} at step {bad[0]}: stopping. The '
          f'state was not saved; {resume_hint()} (lower config.lr or raise '
          'config.warmup_steps).')
    return rows, None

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
      kept, skipped = check_window()
    if is_log:
      last_row = average_rows(kept)
      last_row.pop(finite_guard.CODE_KEY, None)
      if skipped is not None:
        last_row['skipped_steps'] = float(skipped)
      last_row.update(timer.rates(step, config.batch_size))
      writer.write(step, last_row)
      if is_main:
        line = format_line(step, total, last_row)
        if last_row.get('skipped_steps'):
          line += (f" | {int(last_row['skipped_steps'])} non-finite "
                   'update(s) skipped')
        print(line, flush=True)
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


def save_reconstruction_png(model: Any, params: Any, clips: np.ndarray,
                            path: str, *, rng: jax.Array,
                            num_clips: int = 2) -> None:
  """Writes held-out input frames next to their masked input and renders.

  Args:
    model: the pretraining model (vgmae: `out['render']`; other models are
      skipped).
    params: its params (replicated or host-local).
    clips: float32 [n, T, S, S, 3] in [0, 1] held-out clips.
    path: output PNG.
    rng: masking key (the training mask ratio is used, as in eval).
    num_clips: how many clips (rows of panels) to draw.
  """
  video = jnp.asarray(clips[:num_clips])
  out, aux = jax.jit(lambda p, v: model.apply(
      {'params': p}, v, train=False, rngs={'masking': rng}))(params, video)
  if 'render' not in out:
    logging.info('No render to draw for this model; skipping %s.', path)
    return
  renders = np.clip(np.asarray(jax.device_get(out['render'])), 0., 1.)
  mask = np.asarray(jax.device_get(aux['mask']))
  side = clips.shape[2] // model.config.patch_size
  panels = []
  for i in range(renders.shape[0]):
    masked = viz.mask_video(clips[i], mask[i], grid=(clips.shape[1], side,
                                                     side))
    panels.append(viz_figures.reconstruction_figure(
        clips[i], renders[i], masked=masked, title=f'held-out clip {i}'))
  viz.save_png(viz.image_grid([[p] for p in panels]), path)
