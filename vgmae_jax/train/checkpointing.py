"""Checkpoints: the only module that imports `orbax.checkpoint`.

A checkpoint directory holds one sub-directory per saved step (`<dir>/<step>/`)
with two items and a digest record:
  `state`: the train state pytree (params, opt_state, step, rng), saved with
    `StandardSave` (OCDBT/tensorstore, sharding-agnostic on disk);
  `meta`: JSON with the config, the data-iterator position
    (`data.start_step`, the index of the next batch to draw), the name of
    the digest record and metadata (wall time, versions, device count);
  `digests.json`: the sha256 of every array (taken in memory at save time,
    the RNG key and step included) and of every file of the step, with the
    data position (`checkpoint_digests`). Process 0 writes it only after
    orbax has committed the step, so a torn or interrupted save has none.
Saves are asynchronous (device->host copy is synchronous, file writes and
the digests happen in background threads), atomic (orbax writes to a
temporary directory and renames it when complete); the last `keep` steps
are kept, plus the newest verified one (keep-N never deletes the last
verified checkpoint to make room); a non-finite state is never saved.

Every restore (`restore`, `restore_params`, `restore_meta`,
`saved_params_shapes`) checks the step first: its record is there and its
files have their recorded sizes and sha256, then the restored arrays and
data position match the record. A step that fails, or whose files cannot be
read, is never used: with no step given, the newest that passes is used
(one line names it and each skipped step's file and failure; skipped steps
go to `<dir>/unverified/`, never deleted, unless read-only); none passing is
one line (`NoVerifiedCheckpointError`). A step from before digests (its meta
names no record) loads unverified with a one-line warning.

Restores go into an abstract target (`jax.ShapeDtypeStruct`s with the
CURRENT mesh's shardings, from `jax.eval_shape`): a checkpoint written on 4
devices restores on 1 and vice versa, and on a CPU-only machine.

Weights for notebooks: `export_npz` / `load_npz` (flat '/'-joined keys, no
pickle; `load_npz` checks the digest in the `.json`: `verify_release`).
"""
import json
import logging as std_logging
import os
import threading
import time
from typing import Any, Callable, Mapping

from absl import logging
import flax
import jax
from jax.experimental import multihost_utils
import numpy as np
import orbax.checkpoint as ocp

from vgmae_jax import cli
from vgmae_jax.train import checkpoint_digests as digests
from vgmae_jax.train import finite_guard

_STATE = 'state'
_META = 'meta'


class _QuietOrbax:
  """absl-logging filter: drops orbax's INFO chatter (keeps warnings)."""

  def filter(self, record) -> bool:
    return record.levelno >= std_logging.WARNING or (
        f'{os.sep}orbax{os.sep}' not in (record.pathname or ''))


logging.get_absl_logger().addFilter(_QuietOrbax())


class _KeepNewestVerified(ocp.checkpoint_managers.PreservationPolicy):
  """Preserves the newest `keep` steps and the newest verified one, so
  keep-N never deletes the last verified checkpoint to make room."""

  def __init__(self, keep: int, newest_verified: Callable[[], int | None]):
    self._keep = keep
    self._newest_verified = newest_verified

  def should_preserve(self, checkpoints, *, context):
    del context
    protected = self._newest_verified()
    n = len(checkpoints)
    return [i >= n - self._keep or info.step == protected
            for i, info in enumerate(checkpoints)]


class Checkpointer:
  """Thin wrapper over `ocp.CheckpointManager` (state + JSON metadata),
  with digests checked on every restore (module docstring).

  Attributes:
    directory: absolute path of the checkpoint directory.
    last_restore: `checkpoint_digests.RestoreInfo` (step, verified) of
      the last restore, or None.
  """

  def __init__(self, directory: str, *, keep: int = 3,
               async_save: bool = True, read_only: bool = False):
    """Opens (or creates) a checkpoint directory.

    Args:
      directory: a filesystem path (local, NFS, a gcsfuse mount): the
        digests are files next to orbax's.
      keep: most recent checkpoints kept (and the newest verified one).
      async_save: write files in a background thread.
      read_only: never create, delete or move anything.
    """
    if keep < 1:
      raise ValueError(f'keep must be >= 1, got {keep}')
    if '://' in directory:
      raise ValueError(f'checkpoint directory {directory!r}: expected a '
                       'filesystem path (mount the bucket, e.g. with gcsfuse)')
    self.directory = os.path.abspath(directory)
    self._read_only = read_only
    self._keep = keep
    self._pending = None       # the thread recording the last save's digests
    self._recorded = None      # (step, record written) of that thread
    self._verified = None      # steps with a record (verified_steps)
    self._files_ok = set()     # steps whose files passed (no re-hashing)
    self._warned_legacy = set()
    self.last_restore = None
    options = ocp.CheckpointManagerOptions(
        preservation_policy=None if read_only else _KeepNewestVerified(
            keep, self.latest_verified_step),
        create=not read_only,
        read_only=read_only,
        enable_async_checkpointing=async_save,
        cleanup_tmp_directories=not read_only,
    )
    self._manager = ocp.CheckpointManager(
        self.directory, item_names=(_STATE, _META), options=options)

  def latest_step(self) -> int | None:
    """The newest complete checkpoint step (verified or not), or None."""
    return self._manager.latest_step()

  def all_steps(self) -> list[int]:
    """All complete checkpoint steps, ascending (verified or not)."""
    return sorted(self._manager.all_steps())

  def _step_dir(self, step: int) -> str:
    """`<dir>/<step>` in orbax's step naming (it may not exist yet)."""
    return os.fspath(ocp.path.step.build_step_path(
        self.directory, ocp.path.step.standard_name_format(), int(step)))

  def verified_steps(self) -> list[int]:
    """Steps whose digest record was written, ascending (cheap: the record
    is checked against the files on restore).

    Steps found on disk are looked at once; a save of this Checkpointer
    counts once process 0 has written its record (process 0 tells the
    others), so every process has the same list whatever its filesystem
    cache shows.
    """
    if self._verified is None:
      self._verified = {s for s in self.all_steps()
                        if digests.has_record(self._step_dir(s))}
    return [s for s in self.all_steps() if s in self._verified]

  def latest_verified_step(self) -> int | None:
    """The newest step with a digest record, or None."""
    steps = self.verified_steps()
    return steps[-1] if steps else None

  def rerun_step(self) -> digests.RestoreInfo | None:
    """The step a rerun would resume from without reading it: the newest
    with a digest record, or from before digests (unverified); None if
    none (torn saves, whose meta names a missing record, are skipped)."""
    for step in reversed(self.all_steps()):
      if step in self.verified_steps():
        return digests.RestoreInfo(step, True)
      try:
        if not self._expects_record(step):
          return digests.RestoreInfo(step, False)
      except Exception:  # pylint: disable=broad-except
        continue
    return None

  def save(self, step: int, state: Any, *, config: Any = None,
           data_position: int | None = None,
           metadata: Mapping[str, Any] | None = None) -> bool:
    """Starts an (async) save of `state` (its digests are taken now, the
    record written once orbax has committed the step).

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
      FloatingPointError: `state` has a non-finite floating leaf (not saved).
    """
    self._finish_pending()
    if step in self._manager.all_steps():
      return False
    if not finite_guard.tree_all_finite(state):
      bad, total = finite_guard.count_nonfinite_leaves(state)
      self.wait_until_finished()
      raise FloatingPointError(
          f'Refusing to save step {step}: {bad} of {total} state arrays are '
          f'non-finite; the newest verified checkpoint is step '
          f'{self.latest_verified_step()} in {self.directory}.')
    position = int(step if data_position is None else data_position)
    meta = {
        'step': int(step),
        'data': {'start_step': position},
        'digests': digests.DIGEST_FILE,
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
    # Host copies before `state` is donated (process 0 hashes them).
    leaves = digests.host_leaves(state, keep=jax.process_index() == 0)
    started = self._manager.save(
        int(step),
        args=ocp.args.Composite(**{
            _STATE: ocp.args.StandardSave(state),
            _META: ocp.args.JsonSave(meta),
        }),
        force=True)
    if started:
      self._recorded = (int(step), False)
      self._pending = threading.Thread(
          target=self._record, args=(int(step), position, leaves),
          name=f'checkpoint-digests-{step}', daemon=True)
      self._pending.start()
    return started

  def _record(self, step: int, position: int,
              leaves: list[tuple[str, np.ndarray]]) -> None:
    """Waits for orbax's commit of `step`, then writes its digest record
    (process 0). A save that did not commit gets none (it is never used)."""
    try:
      self._manager.wait_until_finished()
      if jax.process_index() != 0:
        return
      step_dir = self._step_dir(step)
      if not ocp.path.step.is_path_finalized(step_dir):
        raise RuntimeError(f'{step_dir} is not a committed checkpoint')
      arrays = digests.tree_digests(leaves)
      digests.write_record(step_dir, digests.make_record(
          step, position, arrays, step_dir))
      self._recorded = (step, True)
    except Exception as e:  # pylint: disable=broad-except
      logging.warning('Checkpoint step %d in %s has no digest record (%s: '
                      '%s): it will not be used.', step, self.directory,
                      type(e).__name__, cli.one_line(e))

  def _finish_pending(self) -> None:
    """Joins the digest thread of the last save, shares whether its record
    was written (process 0's word, to every process), then deletes the
    steps keep-N no longer needs: all but the newest `keep` and the newest
    verified one."""
    if self._pending is None:
      return
    self._pending.join()
    self._pending = None
    step, written = self._recorded
    if jax.process_count() > 1:
      written = bool(multihost_utils.broadcast_one_to_all(np.int32(written)))
    self.verified_steps()  # the steps found on disk, before adding this one
    if written:
      self._verified.add(step)
    steps = self.all_steps()
    protected = self.latest_verified_step()
    for old in steps[:-self._keep]:
      if old != protected:
        self._manager.delete(old)

  def _read_meta(self, step: int) -> dict[str, Any]:
    restored = self._manager.restore(
        int(step), args=ocp.args.Composite(**{_META: ocp.args.JsonRestore()}))
    return dict(restored[_META])

  def _expects_record(self, step: int) -> bool:
    """True if `step` was saved with digests (its meta names the record)."""
    return 'digests' in self._read_meta(step)

  def _checked(self, step: int, read: Callable[[int], Any],
               tree_of: Callable[[Any], Any] | None = None,
               position_of: Callable[[Any], int] | None = None
               ) -> tuple[Any, bool]:
    """`checkpoint_digests.check_step` of `step` (result, verified)."""
    self._finish_pending()
    result, verified = digests.check_step(
        self._step_dir(step), step, read,
        saved_with_digests=self._expects_record, tree_of=tree_of,
        position_of=position_of, files_ok=self._files_ok)
    if not verified and step not in self._warned_legacy:
      self._warned_legacy.add(step)
      logging.warning('Checkpoint step %d in %s was saved without digests '
                      '(an older version): loaded unverified.', step,
                      self.directory)
    return result, verified

  def _first_good(self, step: int | None, read: Callable[[int], Any],
                  **checks) -> Any:
    """`_checked` on `step`, or on the newest step that passes (step None):
    each failing one is reported in one line and moved aside (unless
    read-only)."""
    if step is not None:
      step = int(step)
      try:
        result, verified = self._checked(step, read, **checks)
      except digests.IntegrityError as e:
        raise digests.IntegrityError(
            f'checkpoint step {step} in {self.directory} failed its '
            f'integrity check: {e.what}', step=step, what=e.what) from e
      self.last_restore = digests.RestoreInfo(step, verified)
      return result
    steps = self.all_steps()
    if not steps:
      raise FileNotFoundError(f'no checkpoint in {self.directory}')
    failed = []
    for candidate in reversed(steps):
      error = None
      try:
        result, verified = self._checked(candidate, read, **checks)
      except digests.IntegrityError as e:
        error = e
      if not digests.all_processes(error is None) and error is None:
        error = digests.IntegrityError('failed on another process',
                                       step=candidate)
      if error is None:
        self.last_restore = digests.RestoreInfo(candidate, verified)
        if failed:
          logging.warning('Using checkpoint step %d in %s: %s.', candidate,
                          self.directory, '; '.join(failed))
        return result
      failed.append(self._set_aside(candidate, error))
    what_to_do = ('pass --step with a good checkpoint or copy one back' if
                  self._read_only else 'rerun to start from config.init_from '
                  'or scratch, or copy a good checkpoint back into it')
    raise digests.NoVerifiedCheckpointError(
        f'no checkpoint in {self.directory} passes its integrity check: '
        f"{'; '.join(failed)}; {what_to_do}")

  def _set_aside(self, step: int, error: digests.IntegrityError) -> str:
    """Moves a failing step to `<dir>/unverified/` (never deletes it);
    returns the phrase that reports it (in the line naming the step used,
    or in the error when none passes)."""
    said = f'step {step} failed its integrity check ({error.what})'
    if self._read_only:
      return said + ' (left in place: read-only)'
    target = digests.aside_path(self.directory, step)
    if jax.process_index() == 0:
      os.makedirs(os.path.dirname(target), exist_ok=True)
      os.rename(self._step_dir(step), target)
    if jax.process_count() > 1:
      multihost_utils.sync_global_devices(f'vgmae_set_aside_{step}')
    self._manager.reload()
    self._files_ok.discard(step)
    self._verified = None
    return f'{said}, moved to {target} (not deleted)'

  def restore(self, abstract_state: Any,
              step: int | None = None) -> tuple[Any, dict[str, Any]]:
    """Restores and checks `step` (default: the newest that passes).

    Args:
      abstract_state: pytree of `jax.ShapeDtypeStruct` with `.sharding` set
        (the current mesh), e.g. from `jax.eval_shape` + shardings.
      step: the step to restore, or None for the newest that passes its
        check (failing ones are reported and moved aside unless read-only).

    Returns:
      (state, meta): the restored pytree (arrays placed as in
      `abstract_state`) and the JSON metadata dict. `last_restore` says
      which step and whether it was verified.

    Raises:
      FileNotFoundError: if there is no checkpoint.
      checkpoint_digests.IntegrityError: `step` fails its check.
      checkpoint_digests.NoVerifiedCheckpointError: no step passes.
    """
    def read(s):
      restored = self._manager.restore(
          s, args=ocp.args.Composite(**{
              _STATE: ocp.args.StandardRestore(abstract_state),
              _META: ocp.args.JsonRestore(),
          }))
      return restored[_STATE], dict(restored[_META])

    return self._first_good(
        step, read, tree_of=lambda result: result[0],
        position_of=lambda result: result[1]['data']['start_step'])

  def restore_params(self, abstract_params: Any,
                     step: int | None = None) -> Any:
    """Restores and checks only the `params` of the saved state (as
    `restore`; for evaluation and export: `abstract_params` comes from the
    model alone, `jax.eval_shape` of its init, without the optimiser).

    Returns:
      The params pytree, placed as in `abstract_params`.
    """
    item = {'params': abstract_params}

    def read(s):
      restored = self._manager.restore(
          s, args=ocp.args.Composite(**{
              _STATE: ocp.args.PyTreeRestore(
                  item=item,
                  restore_args=ocp.checkpoint_utils.construct_restore_args(
                      item),
                  partial_restore=True),
          }))
      return restored[_STATE]['params']

    return self._first_good(step, read,
                            tree_of=lambda params: {'params': params})

  def saved_params_shapes(self, step: int | None = None) -> dict[str, Any]:
    """Shapes of the saved `params` (nested dict of tuples) from the
    metadata, no array loaded (after the file check): `restore_params` fits
    arrays into the caller's shapes unchecked, so callers with their own
    model compare these first (`train_state.load_init_params`)."""
    def read(s):
      path = os.path.join(self._step_dir(s), _STATE)
      tree = ocp.StandardCheckpointer().metadata(path).item_metadata
      return getattr(tree, 'tree', tree)

    tree = self._first_good(step, read)
    return jax.tree.map(lambda m: tuple(m.shape), dict(tree)['params'])

  def restore_meta(self, step: int | None = None) -> dict[str, Any]:
    """The JSON metadata of `step` (default: the newest that passes)."""
    return self._first_good(step, self._read_meta)

  def usable_step(self, step: int | None = None) -> int:
    """`step` after its file check, or the newest step that passes."""
    self.restore_meta(step)
    return self.last_restore.step

  def wait_until_finished(self) -> None:
    """Blocks until pending async saves are on disk with their digests."""
    self._manager.wait_until_finished()
    self._finish_pending()

  def close(self) -> None:
    """Waits for pending saves and releases resources."""
    self.wait_until_finished()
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
  """Reads a `.npz` written by `export_npz` back into a nested dict of
  numpy, after `checkpoint_digests.verify_release`."""
  digests.verify_release(path)
  with np.load(path, allow_pickle=False) as data:
    flat = {k: data[k] for k in data.files}
  return flax.traverse_util.unflatten_dict(flat, sep='/')
