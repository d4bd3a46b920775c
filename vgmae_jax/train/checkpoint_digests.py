"""Digests that prove a checkpoint holds what was saved (no orbax here).

A checkpoint step directory `<dir>/<step>/` gets one more file, DIGEST_FILE,
written by process 0 only after orbax has committed the step (the arrays and
the metadata are final on disk):

  {'format': 1, 'step': s, 'data_position': p,
   'arrays': {'params/encoder/...': {'shape': [...], 'dtype': 'float32',
                                     'sha256': '...'}, ...},
   'files':  {'state/ocdbt.process_0/d/...': {'bytes': n, 'sha256': '...'},
              'meta/metadata': {...}, ...}}

'arrays' covers every leaf of the saved train state (params, optimiser
state, step and the RNG key), hashed from the values in memory at save time
(`tree_digests`: dtype, shape and the C-order bytes); 'files' covers every
file of the step directory as committed (the JSON metadata with the data
position included). Checks (`check_files`, `check_arrays`) raise
`IntegrityError`, one line naming the step, the file or array and what
failed. A step without the file was never verified (its save did not
finish) and is not used (`checkpointing.Checkpointer`).

Release files: `npz_digest(path)` is the digest (size, sha256) of an `.npz`
of `checkpointing.export_npz`, kept in its `.json` sidecar under
RELEASE_DIGEST_KEY (`write_release_json`, for `tools.export` and
`tools.convert_authors`; `split_release_json` takes it out of the config); `verify_release(path)` checks it on every load. A file
whose `.json` has none (exported before digests) loads with a one-line
warning, once per file, as unverified.
"""
import hashlib
import json
import os
from typing import Any, Callable, Mapping, NamedTuple

from absl import logging
import jax
from jax.experimental import multihost_utils
import numpy as np

from vgmae_jax import cli

FORMAT = 1
DIGEST_FILE = 'digests.json'
UNVERIFIED_DIR = 'unverified'   # failing steps are moved here
RELEASE_DIGEST_KEY = 'release_digest'
_CHUNK = 1 << 20


class IntegrityError(cli.ReportedError):
  """A checkpoint or release file differs from what was saved (one line;
  the command-line tools print it as is and exit 1).

  Attributes:
    step: the checkpoint step (None for a release file).
    what: the file or array that failed and how, e.g.
      'state/d/ab12...: sha256 mismatch (4096 of its bytes changed?)'.
  """

  def __init__(self, message: str, *, step: int | None = None,
               what: str = ''):
    super().__init__(message)
    self.step = step
    self.what = what or message


class NoVerifiedCheckpointError(IntegrityError):
  """No checkpoint of a directory passes its check (one line saying which
  failed how, and what to do)."""


class RestoreInfo(NamedTuple):
  """What the last restore read.

  Attributes:
    step: the checkpoint step.
    verified: its digests passed (False: saved before digests existed,
      loaded unverified).
  """
  step: int
  verified: bool


def leaf_name(path: Any) -> str:
  """'params/encoder/block_0/kernel' for a pytree key path."""
  return jax.tree_util.keystr(path, simple=True, separator='/')


def host_leaves(tree: Any, *, keep: bool = True
                ) -> list[tuple[str, np.ndarray]]:
  """(name, host numpy copy) of every leaf, in tree order.

  A fully replicated or fully addressable jax.Array is copied from this
  process's devices; an array sharded across processes is gathered
  (`process_allgather`, a collective: every process must call this with the
  same tree). `keep=False` only takes part in the gathers and returns [].
  """
  out = []
  for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
    if isinstance(leaf, jax.Array) and not (
        leaf.is_fully_addressable or leaf.is_fully_replicated):
      value = multihost_utils.process_allgather(leaf, tiled=True)
    elif keep:
      value = jax.device_get(leaf)
    else:
      continue
    if keep:
      out.append((leaf_name(path), np.asarray(value)))
  return out


def array_digest(value: np.ndarray) -> dict[str, Any]:
  """{'shape', 'dtype', 'sha256'} of an array (C-order bytes)."""
  value = np.ascontiguousarray(value)
  digest = hashlib.sha256(value.reshape(-1).view(np.uint8)).hexdigest()
  return {'shape': list(value.shape), 'dtype': str(value.dtype),
          'sha256': digest}


def tree_digests(leaves: list[tuple[str, np.ndarray]]
                 ) -> dict[str, dict[str, Any]]:
  """{name: array_digest} of `host_leaves` output."""
  return {name: array_digest(value) for name, value in leaves}


def file_sha256(path: str) -> str:
  """sha256 of a file's bytes, read in 1 MiB chunks."""
  sha = hashlib.sha256()
  with open(path, 'rb') as f:
    for chunk in iter(lambda: f.read(_CHUNK), b''):
      sha.update(chunk)
  return sha.hexdigest()


def file_digests(step_dir: str) -> dict[str, dict[str, Any]]:
  """{relative path: {'bytes', 'sha256'}} of every file under `step_dir`
  except the digest record itself."""
  out = {}
  for root, dirs, files in os.walk(step_dir):
    dirs.sort()
    for name in sorted(files):
      path = os.path.join(root, name)
      rel = os.path.relpath(path, step_dir).replace(os.sep, '/')
      if rel.startswith(DIGEST_FILE):
        continue
      out[rel] = {'bytes': os.path.getsize(path), 'sha256': file_sha256(path)}
  return out


def make_record(step: int, data_position: int,
                arrays: Mapping[str, Any], step_dir: str) -> dict[str, Any]:
  """The DIGEST_FILE content for a committed step (module docstring)."""
  return {'format': FORMAT, 'step': int(step),
          'data_position': int(data_position), 'arrays': dict(arrays),
          'files': file_digests(step_dir)}


def write_record(step_dir: str, record: Mapping[str, Any]) -> None:
  """Writes DIGEST_FILE atomically (a torn write leaves no record)."""
  path = os.path.join(step_dir, DIGEST_FILE)
  tmp = path + '.tmp'
  with open(tmp, 'w') as f:
    json.dump(record, f, indent=0, sort_keys=True)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)


def newest_recorded_step(directory: str) -> int | None:
  """The newest `<directory>/<step>` holding a digest record, or None
  (a scan of the directory: no orbax, safe from any thread)."""
  try:
    steps = [int(n) for n in os.listdir(directory) if n.isdigit()]
  except OSError:
    return None
  steps = [s for s in steps
           if has_record(os.path.join(directory, str(s)))]
  return max(steps) if steps else None


def aside_path(directory: str, step: int) -> str:
  """`<directory>/unverified/<step>`, or `<step>.1`, `.2`, ... if taken."""
  target = os.path.join(directory, UNVERIFIED_DIR, str(step))
  suffix = 0
  while os.path.exists(target + (f'.{suffix}' if suffix else '')):
    suffix += 1
  return target + (f'.{suffix}' if suffix else '')


def has_record(step_dir: str) -> bool:
  """True if the step directory holds a digest record (cheap)."""
  return os.path.isfile(os.path.join(step_dir, DIGEST_FILE))


def read_record(step_dir: str, step: int) -> dict[str, Any]:
  """The step's digest record; IntegrityError if it is missing or broken."""
  path = os.path.join(step_dir, DIGEST_FILE)
  if not os.path.isfile(path):
    raise IntegrityError(f'{DIGEST_FILE} is missing (the save did not '
                         'finish)', step=step,
                         what=f'{DIGEST_FILE}: missing (the save did not '
                         'finish)')
  try:
    with open(path) as f:
      record = json.load(f)
    if int(record['format']) != FORMAT or int(record['step']) != step:
      raise ValueError(f"format {record['format']}, step {record['step']}")
    return record
  except (OSError, ValueError, KeyError, TypeError) as e:
    what = f'{DIGEST_FILE}: unreadable ({type(e).__name__}: {e})'
    raise IntegrityError(what, step=step, what=what) from e


def check_files(step_dir: str, record: Mapping[str, Any], step: int) -> None:
  """IntegrityError naming the first recorded file that is missing, has
  another size or other bytes."""
  for rel, want in sorted(record['files'].items()):
    path = os.path.join(step_dir, *rel.split('/'))
    try:
      size = os.path.getsize(path)
      got = file_sha256(path) if size == want['bytes'] else None
    except OSError as e:
      what = f'{rel}: cannot be read ({type(e).__name__}: {e.strerror})'
      raise IntegrityError(what, step=step, what=what) from e
    if size != want['bytes']:
      what = f"{rel}: {size} bytes, {want['bytes']} when saved"
      raise IntegrityError(what, step=step, what=what)
    if got != want['sha256']:
      what = f'{rel}: sha256 mismatch (its bytes changed since the save)'
      raise IntegrityError(what, step=step, what=what)


def check_arrays(leaves: list[tuple[str, np.ndarray]],
                 record: Mapping[str, Any], step: int) -> None:
  """IntegrityError naming the first restored leaf whose digest differs
  from the one recorded at save time (`leaves` from `host_leaves`; a
  partial restore checks its own leaves only)."""
  recorded = record['arrays']
  for name, value in leaves:
    if name not in recorded:
      what = f'array {name}: not in {DIGEST_FILE}'
      raise IntegrityError(what, step=step, what=what)
    want = recorded[name]
    value = np.asarray(value, np.dtype(want['dtype']))
    if array_digest(value) != want:
      what = f'array {name}: restored values differ from those saved'
      raise IntegrityError(what, step=step, what=what)


def check_step(step_dir: str, step: int, read: Callable[[int], Any], *,
               saved_with_digests: Callable[[int], bool],
               tree_of: Callable[[Any], Any] | None = None,
               position_of: Callable[[Any], int] | None = None,
               files_ok: set[int] | None = None) -> tuple[Any, bool]:
  """Reads checkpoint `step` through `read` if it passes its checks.

  The record must be there (unless `saved_with_digests(step)` is False: a
  step from before digests, read unverified) and readable, the files must
  match it (skipped for steps in `files_ok`, which collects the steps that
  passed), then `tree_of(result)` must match its array digests and
  `position_of(result)` its data position.

  Returns:
    (read(step), verified).

  Raises:
    IntegrityError: one line naming the file or array and what failed (an
      exception while reading counts as 'cannot be read').
  """
  try:
    if not has_record(step_dir) and not saved_with_digests(step):
      return read(step), False
    record = read_record(step_dir, step)
    if files_ok is None or step not in files_ok:
      check_files(step_dir, record, step)
      if files_ok is not None:
        files_ok.add(step)
    result = read(step)
  except IntegrityError:
    raise
  except Exception as e:  # pylint: disable=broad-except
    what = f'cannot be read ({type(e).__name__}: {cli.one_line(e)})'
    raise IntegrityError(what, step=step, what=what) from e
  if tree_of is not None:
    check_arrays(host_leaves(tree_of(result)), record, step)
  if position_of is not None and int(position_of(result)) != int(
      record['data_position']):
    what = (f'meta/metadata: data position {position_of(result)}, '
            f"{record['data_position']} when saved")
    raise IntegrityError(what, step=step, what=what)
  return result, True


def npz_digest(path: str) -> dict[str, Any]:
  """{'file', 'bytes', 'sha256'} of a release `.npz`."""
  return {'file': os.path.basename(path), 'bytes': os.path.getsize(path),
          'sha256': file_sha256(path)}


def write_release_json(npz_path: str, config: Mapping[str, Any]) -> str:
  """Writes `<npz_path minus .npz>.json`: `config` plus the `.npz`'s digest
  under RELEASE_DIGEST_KEY (atomically); returns its path."""
  sidecar = npz_path[:-4] + '.json'
  stored = {**config, RELEASE_DIGEST_KEY: npz_digest(npz_path)}
  with open(sidecar + '.tmp', 'w') as f:
    json.dump(stored, f, indent=1, sort_keys=True)
  os.replace(sidecar + '.tmp', sidecar)
  return sidecar


def split_release_json(stored: Mapping[str, Any]
                       ) -> tuple[dict[str, Any], dict[str, Any] | None]:
  """(config dict, digest or None) of a release `.json` sidecar."""
  config = dict(stored)
  return config, config.pop(RELEASE_DIGEST_KEY, None)


def check_npz(path: str, digest: Mapping[str, Any]) -> None:
  """IntegrityError unless the `.npz` at `path` matches `digest`."""
  size = os.path.getsize(path)
  if size != digest['bytes']:
    what = f"{path}: {size} bytes, {digest['bytes']} when exported"
  elif file_sha256(path) != digest['sha256']:
    what = f'{path}: sha256 mismatch (its bytes changed since the export)'
  else:
    return
  raise IntegrityError(f'release file {what} (digest in its .json); '
                       're-export it or fetch it again', what=what)


_NPZ_WARNED = set()


def verify_release(path: str) -> bool:
  """Checks a release `.npz` against the digest in its `.json` sidecar.

  Returns:
    True if it matches; False if there is no digest to check (no sidecar,
    or one exported before digests existed): the file is used unverified,
    with a one-line warning (once per file).

  Raises:
    IntegrityError: the file differs from its digest.
  """
  sidecar = (path[:-4] if path.endswith('.npz') else path) + '.json'
  digest = None
  if os.path.isfile(sidecar):
    with open(sidecar) as f:
      _, digest = split_release_json(json.load(f))
  if digest is not None:
    check_npz(path, digest)
    return True
  if path not in _NPZ_WARNED:
    _NPZ_WARNED.add(path)
    logging.warning('Release file %s has no digest in %s (exported before '
                    'digests): loaded unverified.', path, sidecar)
  return False


def all_processes(ok: bool) -> bool:
  """True if `ok` on every process (a collective when there are several)."""
  if jax.process_count() == 1:
    return ok
  return bool(np.all(multihost_utils.process_allgather(np.int32(ok))))
