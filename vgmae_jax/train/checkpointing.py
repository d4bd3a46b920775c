"""Checkpoints: the only module that imports `orbax.checkpoint`.

A checkpoint directory holds one sub-directory per saved step (`<dir>/<step>/`)
with two items:
  `state`: the train state pytree (params, opt_state, step, rng), saved with
    `StandardSave` (OCDBT/tensorstore, sharding-agnostic on disk);
  `meta`: JSON with the config, the data-iterator position
    (`data.start_step`, the index of the next batch to draw) and metadata
    (wall time, versions, device count at save time).
Saves are asynchronous (device->host copy is synchronous, file writes happen
in a background thread), atomic (orbax writes to a temporary directory and
renames it when complete, so a crash never leaves a half-written step that
restore would pick), and only the last `keep` steps are kept. A state with
a non-finite leaf is never saved (`save` raises), so keep-N never deletes
the newest finite checkpoint for a broken one.

Restores go into an abstract target (`jax.ShapeDtypeStruct`s carrying the
CURRENT mesh's shardings, from `jax.eval_shape`), so a checkpoint written on 4
devices restores on 1 and vice versa, and loads on a CPU-only machine.

Preemption: `PreemptionWatcher` turns SIGTERM into a flag the training loop
polls at step boundaries; on multi-host jobs it uses JAX's preemption sync
point so that all hosts save the same step.

Weights for notebooks: `export_npz` / `load_npz` (flat '/'-joined keys, no
pickle).
"""
import json
import logging as std_logging
import os
import signal
import threading
import time
from typing import Any, Mapping

from absl import logging
import flax
import jax
from jax.experimental import multihost_utils
import numpy as np
import orbax.checkpoint as ocp

from vgmae_jax.train import finite_guard

_STATE = 'state'
_META = 'meta'


class _QuietOrbax:
  """absl-logging filter: drops orbax's INFO chatter (keeps warnings)."""

  def filter(self, record) -> bool:
    return record.levelno >= std_logging.WARNING or (
        f'{os.sep}orbax{os.sep}' not in (record.pathname or ''))


logging.get_absl_logger().addFilter(_QuietOrbax())


class Checkpointer:
  """Thin wrapper over `ocp.CheckpointManager` (state + JSON metadata).

  Attributes:
    directory: absolute path of the checkpoint directory.
  """

  def __init__(self, directory: str, *, keep: int = 3,
               async_save: bool = True, read_only: bool = False):
    """Opens (or creates) a checkpoint directory.

    Args:
      directory: local path or a path orbax/epath understands (e.g. gs://).
      keep: number of most recent checkpoints kept (older ones deleted).
      async_save: write files in a background thread.
      read_only: open an existing directory without creating or deleting.
    """
    if keep < 1:
      raise ValueError(f'keep must be >= 1, got {keep}')
    if '://' not in directory:
      directory = os.path.abspath(directory)
    self.directory = directory
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep,
        create=not read_only,
        read_only=read_only,
        enable_async_checkpointing=async_save,
        cleanup_tmp_directories=not read_only,
    )
    self._manager = ocp.CheckpointManager(
        directory, item_names=(_STATE, _META), options=options)

  def latest_step(self) -> int | None:
    """The newest complete checkpoint step, or None if there is none."""
    return self._manager.latest_step()

  def all_steps(self) -> list[int]:
    """All complete checkpoint steps, ascending."""
    return sorted(self._manager.all_steps())

  def save(self, step: int, state: Any, *, config: Any = None,
           data_position: int | None = None,
           metadata: Mapping[str, Any] | None = None) -> bool:
    """Starts an (async) save of `state` at `step`.

    Args:
      step: the number of completed optimiser updates in `state`.
      state: the train-state pytree (jax.Arrays, any sharding).
      config: ml_collections ConfigDict (stored as JSON) or None.
      data_position: index of the next batch the data iterator will yield
        (defaults to `step`).
      metadata: extra JSON-serialisable values.

    Returns:
      True if a save was started (False if `step` is already saved).

    Raises:
      FloatingPointError: `state` has a non-finite floating leaf. It is not
        saved, so keep-N never deletes the newest finite checkpoint.
    """
    if step in self._manager.all_steps():
      return False
    if not finite_guard.tree_all_finite(state):
      bad, total = finite_guard.count_nonfinite_leaves(state)
      self.wait_until_finished()
      raise FloatingPointError(
          f'Refusing to save step {step}: {bad} of {total} state arrays are '
          f'non-finite; the newest finite checkpoint is step '
          f'{self.latest_step()} in {self.directory}.')
    meta = {
        'step': int(step),
        'data': {'start_step': int(step if data_position is None
                                   else data_position)},
        'config': (json.loads(config.to_json_best_effort())
                   if config is not None else None),
        'metadata': {
            'time': time.time(),
            'num_devices': jax.device_count(),
            'process_count': jax.process_count(),
            'jax_version': jax.__version__,
            **dict(metadata or {}),
        },
    }
    return self._manager.save(
        int(step),
        args=ocp.args.Composite(**{
            _STATE: ocp.args.StandardSave(state),
            _META: ocp.args.JsonSave(meta),
        }),
        force=True)

  def _step_or_latest(self, step: int | None) -> int:
    """`step`, or the newest one when None; FileNotFoundError if none."""
    if step is None:
      step = self.latest_step()
    if step is None:
      raise FileNotFoundError(f'no checkpoint in {self.directory}')
    return step

  def restore(self, abstract_state: Any,
              step: int | None = None) -> tuple[Any, dict[str, Any]]:
    """Restores `step` (default: latest) into the layout of `abstract_state`.

    Args:
      abstract_state: pytree of `jax.ShapeDtypeStruct` with `.sharding` set
        (the current mesh), e.g. from `jax.eval_shape` + shardings.
      step: the step to restore, or None for the latest.

    Returns:
      (state, meta): the restored pytree (arrays placed as in
      `abstract_state`) and the JSON metadata dict.

    Raises:
      FileNotFoundError: if there is no checkpoint.
    """
    step = self._step_or_latest(step)
    restored = self._manager.restore(
        int(step),
        args=ocp.args.Composite(**{
            _STATE: ocp.args.StandardRestore(abstract_state),
            _META: ocp.args.JsonRestore(),
        }))
    return restored[_STATE], dict(restored[_META])

  def restore_params(self, abstract_params: Any,
                     step: int | None = None) -> Any:
    """Restores only the `params` of the saved state (no optimiser state).

    For evaluation and export: the caller builds `abstract_params` from the
    model alone (`jax.eval_shape` of its init), without the optimiser.

    Args:
      abstract_params: the params pytree as `jax.ShapeDtypeStruct`s with
        `.sharding` set.
      step: the step to restore, or None for the latest.

    Returns:
      The params pytree, placed as in `abstract_params`.

    Raises:
      FileNotFoundError: if there is no checkpoint.
    """
    step = self._step_or_latest(step)
    item = {'params': abstract_params}
    restored = self._manager.restore(
        int(step),
        args=ocp.args.Composite(**{
            _STATE: ocp.args.PyTreeRestore(
                item=item,
                restore_args=ocp.checkpoint_utils.construct_restore_args(item),
                partial_restore=True),
        }))
    return restored[_STATE]['params']

  def saved_params_shapes(self, step: int | None = None) -> dict[str, Any]:
    """Shapes of the saved `params` (nested dict of tuples), read from the
    checkpoint's metadata without loading any array.

    `restore_params` places the saved arrays into the caller's shapes and
    does not check them, so callers that bring their own model compare
    these first (`train_state.load_init_params`).
    """
    step = self._step_or_latest(step)
    path = ocp.path.step.find_step_path(      # the manager's step naming
        self.directory, ocp.path.step.standard_name_format(),
        step=int(step)) / _STATE
    tree = ocp.StandardCheckpointer().metadata(path).item_metadata
    tree = getattr(tree, 'tree', tree)
    return jax.tree.map(lambda m: tuple(m.shape), dict(tree)['params'])

  def restore_meta(self, step: int | None = None) -> dict[str, Any]:
    """Reads only the JSON metadata of `step` (default: latest)."""
    step = self._step_or_latest(step)
    restored = self._manager.restore(
        int(step), args=ocp.args.Composite(**{_META: ocp.args.JsonRestore()}))
    return dict(restored[_META])

  def wait_until_finished(self) -> None:
    """Blocks until pending async saves are on disk."""
    self._manager.wait_until_finished()

  def close(self) -> None:
    """Waits for pending saves and releases resources."""
    self._manager.wait_until_finished()
    self._manager.close()

  def __enter__(self) -> 'Checkpointer':
    return self

  def __exit__(self, *exc) -> None:
    self.close()


def checkpoint_directory(path: str) -> str:
  """The checkpoint directory of `path`: `path/checkpoints` when `path` is a
  training workdir (it has one), else `path` itself."""
  inner = os.path.join(path, 'checkpoints')
  return inner if os.path.isdir(inner) else path


def abstract_with_shardings(abstract_tree: Any, shardings: Any) -> Any:
  """Attaches `shardings` (same structure) to a ShapeDtypeStruct pytree."""
  return jax.tree.map(
      lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
      abstract_tree, shardings)


class PreemptionWatcher:
  """Turns SIGTERM (and optionally other signals) into a polled flag.

  Single process: a Python signal handler sets a flag; the loop calls
  `should_stop(step)` at every step boundary, saves and exits cleanly.
  Multi-process (after `jax.distributed.initialize()`): JAX's preemption
  sync manager (it installs its own SIGTERM handler) picks a step that all
  hosts reach, and `should_stop` returns True on all of them at that step.
  `request_stop()` sets the flag programmatically (tests, notebooks).
  """

  def __init__(self, signals: tuple[int, ...] = (signal.SIGTERM,)):
    self._flag = threading.Event()
    self._previous = {}
    self._multihost = jax.process_count() > 1
    if not self._multihost and (
        threading.current_thread() is threading.main_thread()):
      for sig in signals:
        self._previous[sig] = signal.signal(sig, self._handler)

  def _handler(self, signum, frame):  # pylint: disable=unused-argument
    logging.warning('Received signal %d: will save a checkpoint and stop at '
                    'the next step boundary.', signum)
    self._flag.set()

  def request_stop(self) -> None:
    """Asks the loop to save and stop at the next step boundary."""
    self._flag.set()

  def should_stop(self, step: int) -> bool:
    """True when the loop should save at `step` and exit (same on all hosts)."""
    if self._multihost:
      try:
        if multihost_utils.reached_preemption_sync_point(int(step)):
          return True
      except RuntimeError:  # preemption service disabled
        pass
    # Multi-host: `request_stop` must be called on every host for the same
    # step (no collective here, so a one-host flag cannot deadlock the job).
    return self._flag.is_set()

  def restore_handlers(self) -> None:
    """Puts back the signal handlers that were active before."""
    for sig, previous in self._previous.items():
      signal.signal(sig, previous)
    self._previous = {}


def export_npz(params: Any, path: str) -> None:
  """Writes a params pytree as a flat `.npz` (keys joined with '/').

  Args:
    params: nested dict of arrays (e.g. `state.params`); gathered to host.
    path: output file path (`.npz` appended by numpy if missing).
  """
  params = flax.core.unfreeze(params)
  flat = flax.traverse_util.flatten_dict(params, sep='/')
  arrays = {k: np.asarray(jax.device_get(v)) for k, v in flat.items()}
  directory = os.path.dirname(os.path.abspath(path))
  os.makedirs(directory, exist_ok=True)
  tmp = path + '.tmp.npz'
  np.savez(tmp, **arrays)
  os.replace(tmp, path if path.endswith('.npz') else path + '.npz')


def load_npz(path: str) -> dict[str, Any]:
  """Reads a `.npz` written by `export_npz` back into a nested dict of numpy."""
  with np.load(path, allow_pickle=False) as data:
    flat = {k: data[k] for k in data.files}
  return flax.traverse_util.unflatten_dict(flat, sep='/')
