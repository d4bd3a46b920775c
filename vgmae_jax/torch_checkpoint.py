"""Reading PyTorch checkpoint files without torch and without running them.

The format `torch.save` writes (the default since torch 1.6) is a zip
archive whose entries sit under one top folder `<prefix>/` (the file's stem
or 'archive'), stored uncompressed:

  <prefix>/data.pkl      the saved object, pickled (protocol 2); tensors in
                         it refer to storages by key
  <prefix>/data/<key>    one storage's raw element bytes
  <prefix>/byteorder     'little' or 'big' (absent in old files: little)
  <prefix>/version       the format version; newer torch also writes
                         .format_version, .storage_alignment and
                         .data/serialization_id

In data.pkl a tensor is the call
`torch._utils._rebuild_tensor_v2(storage, storage_offset, size, stride,
requires_grad, backward_hooks[, metadata])` (offset and strides in
elements; backward_hooks an empty `collections.OrderedDict`), and `storage`
is the persistent id ('storage', torch.<Type>Storage, key, location,
numel). A module's `state_dict()` is a `collections.OrderedDict` whose
`_metadata` attribute (per-module versions) is set by a BUILD.

`open_checkpoint(path)` reads data.pkl with `safe_pickle` and the
allow-list `checkpoint_globals()`: the tensor rebuild functions (here they
return a `TensorRef`, read lazily by `TorchCheckpoint.array`), the storage
types (inert markers), OrderedDict, plain built-in types and numpy. A
PyTorch Lightning file also holds `hyper_parameters`, which for a module
that called `save_hyperparameters()` on an omegaconf config is that
`DictConfig` pickled (what `lightning.pytorch` 2.x writes; the authors'
modules take `cfg: DictConfig`). Its classes (DictConfig, ListConfig, the
value nodes, their metadata, `typing.Any`, `collections.defaultdict`) are
admitted as inert `ConfigRecord`s: nothing of omegaconf is imported or run;
`plain_config` turns them into dicts and lists. Any other global refuses the
file with one line (`safe_pickle.RefusedPickle`), and nothing from it runs.
"""
import collections
import dataclasses
import zipfile
from typing import Any, Optional

import ml_dtypes
import numpy as np

from vgmae_jax import safe_pickle

# torch.<name>Storage -> numpy dtype of its elements.
STORAGE_DTYPES = {
    'FloatStorage': np.float32, 'DoubleStorage': np.float64,
    'HalfStorage': np.float16, 'BFloat16Storage': ml_dtypes.bfloat16,
    'LongStorage': np.int64, 'IntStorage': np.int32,
    'ShortStorage': np.int16, 'CharStorage': np.int8,
    'ByteStorage': np.uint8, 'BoolStorage': np.bool_,
}


@dataclasses.dataclass(frozen=True)
class StorageType:
  """The marker a pickle's `torch.<name>Storage` global becomes."""
  name: str

  @property
  def dtype(self) -> np.dtype:
    return np.dtype(STORAGE_DTYPES[self.name])


@dataclasses.dataclass(frozen=True)
class StorageRef:
  """A storage: zip entry `data/<key>`, `numel` elements of `dtype`."""
  key: str
  dtype: np.dtype
  numel: int


@dataclasses.dataclass(frozen=True)
class TensorRef:
  """A tensor of the file, not yet read: a strided view of a storage.

  Attributes:
    storage: its StorageRef.
    offset: first element (in elements).
    shape: tuple of ints.
    stride: tuple of ints (in elements).
  """
  storage: StorageRef
  offset: int
  shape: tuple[int, ...]
  stride: tuple[int, ...]

  @property
  def dtype(self) -> np.dtype:
    return self.storage.dtype


def _ints(value: Any, what: str) -> tuple[int, ...]:
  if not isinstance(value, (tuple, list)) or not all(
      isinstance(v, int) and not isinstance(v, bool) for v in value):
    raise safe_pickle.RefusedPickle(
        f'{what}: expected a tuple of ints, got {value!r}')
  return tuple(value)


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad,
                       backward_hooks, metadata=None) -> TensorRef:
  """`torch._utils._rebuild_tensor_v2`'s arguments as a TensorRef."""
  del requires_grad, backward_hooks, metadata
  if not isinstance(storage, StorageRef) or not isinstance(storage_offset,
                                                           int):
    raise safe_pickle.RefusedPickle(
        '_rebuild_tensor_v2: expected (storage, offset, ...), got '
        f'({type(storage).__name__}, {type(storage_offset).__name__}, ...)')
  shape, stride = _ints(size, 'tensor size'), _ints(stride, 'tensor stride')
  if len(shape) != len(stride):
    raise safe_pickle.RefusedPickle(
        f'tensor: size {shape} and stride {stride} differ in length')
  last = storage_offset + sum((n - 1) * s for n, s in zip(shape, stride))
  if min(shape, default=1) > 0 and not 0 <= storage_offset <= last < max(
      storage.numel, 1):
    raise safe_pickle.RefusedPickle(
        f'tensor: size {shape}, stride {stride} at offset {storage_offset} '
        f'reaches past its storage of {storage.numel} elements')
  return TensorRef(storage, storage_offset, shape, stride)


def _rebuild_parameter(data, requires_grad, backward_hooks) -> TensorRef:
  """`torch._utils._rebuild_parameter`: the parameter's tensor."""
  del requires_grad, backward_hooks
  if not isinstance(data, TensorRef):
    raise safe_pickle.RefusedPickle(
        f'_rebuild_parameter: expected a tensor, got {type(data).__name__}')
  return data


class ConfigRecord:
  """An inert stand-in for an omegaconf object in a pickle.

  NEWOBJ makes a bare instance and BUILD fills its `__dict__` with the
  pickled state ('_content', '_metadata', '_val', ...); no method of
  omegaconf runs. `kind` names what it stands for.
  """
  kind = 'record'

  def __repr__(self) -> str:
    return f'<{self.kind} {sorted(vars(self))}>'


def _record_class(kind: str) -> type:
  return type(kind.rsplit('.', 1)[-1] + 'Record', (ConfigRecord,),
              {'kind': kind})


def _plain_defaultdict(default_factory: Any = None, *args) -> dict:
  """`collections.defaultdict(...)` as a plain dict (the factory is not
  kept: omegaconf's resolver cache, the only user, is empty)."""
  del default_factory
  return dict(*args)


def checkpoint_globals() -> dict[tuple[str, str], Any]:
  """The allow-list of a torch checkpoint (module docstring).

  Built anew for every file, so a pickle that sets attributes on what it
  was given (BUILD on a class) cannot reach another file's read.
  """
  found = dict(safe_pickle.NUMPY_GLOBALS)
  found[('torch._utils', '_rebuild_tensor_v2')] = _rebuild_tensor_v2
  found[('torch._utils', '_rebuild_parameter')] = _rebuild_parameter
  for name in STORAGE_DTYPES:
    found[('torch', name)] = StorageType(name)
  found[('collections', 'OrderedDict')] = collections.OrderedDict
  found[('collections', 'defaultdict')] = _plain_defaultdict
  # Plain types: omegaconf metadata names them as values (object_type,
  # key_type); protocol 2 spells the module '__builtin__' and int 'long'.
  plain = {'dict': dict, 'list': list, 'tuple': tuple, 'set': set,
           'frozenset': frozenset, 'int': int, 'long': int, 'float': float,
           'str': str, 'bytes': bytes, 'bool': bool}
  for module in ('builtins', '__builtin__'):
    for name, value in plain.items():
      found[(module, name)] = value
  found[('typing', 'Any')] = _record_class('typing.Any')()
  for module, name in (('omegaconf.dictconfig', 'DictConfig'),
                       ('omegaconf.listconfig', 'ListConfig'),
                       ('omegaconf.base', 'Metadata'),
                       ('omegaconf.base', 'ContainerMetadata'),
                       ('omegaconf.nodes', 'AnyNode'),
                       ('omegaconf.nodes', 'StringNode'),
                       ('omegaconf.nodes', 'IntegerNode'),
                       ('omegaconf.nodes', 'FloatNode'),
                       ('omegaconf.nodes', 'BooleanNode')):
    found[(module, name)] = _record_class(f'{module}.{name}')
  return found


def plain_config(value: Any) -> Any:
  """omegaconf records -> plain dicts / lists / values (others unchanged).

  A DictConfig record's '_content' maps keys to nodes (a value node's
  '_val' is its value) or nested containers; a ListConfig record's
  '_content' is a list of those. '???' (missing) and '${...}'
  (interpolations) stay as the strings they were stored as.
  """
  if isinstance(value, ConfigRecord):
    state = vars(value)
    if '_content' in state:
      return plain_config(state['_content'])
    if '_val' in state:
      return plain_config(state['_val'])
    return value
  if isinstance(value, dict):
    return {k: plain_config(v) for k, v in value.items()}
  if isinstance(value, (list, tuple)):
    return [plain_config(v) for v in value]
  return value


class TorchCheckpoint:
  """An open torch zip file: `root` (the unpickled object) and `array`.

  Use as a context manager (`open_checkpoint`); tensors are read while it
  is open.
  """

  def __init__(self, path: str):
    self.path = path
    try:
      self._zip = zipfile.ZipFile(path)
    except zipfile.BadZipFile:
      raise ValueError(
          f'{path}: not a torch zip checkpoint (the format torch.save writes '
          'since torch 1.6); re-save it with torch >= 1.6') from None
    names = [n for n in self._zip.namelist() if n.endswith('/data.pkl')
             and n.count('/') == 1]
    if len(names) != 1:
      self._zip.close()
      raise ValueError(f'{path}: not a torch zip checkpoint: expected one '
                       f"'<prefix>/data.pkl', found {len(names)}")
    self._prefix = names[0][:-len('data.pkl')]
    order = self._read_text('byteorder', 'little')
    if order not in ('little', 'big'):
      raise ValueError(f"{path}: byteorder: expected 'little' or 'big', got "
                       f'{order!r}')
    self._order = '<' if order == 'little' else '>'
    try:
      self.root = safe_pickle.load(
          self._zip.read(names[0]), source=path,
          allowed=checkpoint_globals(),
          persistent_load=self._persistent_load)
    except safe_pickle.RefusedPickle as e:
      self._zip.close()
      if str(e).startswith(path):
        raise
      raise safe_pickle.RefusedPickle(
          f'{path}: refused to load: {e}') from None
    except ValueError:
      self._zip.close()
      raise

  def _read_text(self, name: str, default: str) -> str:
    try:
      return self._zip.read(self._prefix + name).decode('ascii').strip()
    except KeyError:
      return default

  def _persistent_load(self, pid: Any) -> StorageRef:
    if (not isinstance(pid, tuple) or len(pid) != 5 or pid[0] != 'storage'
        or not isinstance(pid[1], StorageType) or not isinstance(pid[2], str)
        or not isinstance(pid[4], int)):
      raise safe_pickle.RefusedPickle(
          f"{self.path}: refused to load: persistent id {pid!r} is not "
          "('storage', torch.<Type>Storage, key, location, numel)")
    name = f'{self._prefix}data/{pid[2]}'
    try:
      size = self._zip.getinfo(name).file_size
    except KeyError:
      raise ValueError(f'{self.path}: storage {name!r} is missing') from None
    ref = StorageRef(pid[2], pid[1].dtype, pid[4])
    if size < ref.numel * ref.dtype.itemsize:
      raise ValueError(f'{self.path}: storage {name!r} holds {size} bytes, '
                       f'expected {ref.numel} x {ref.dtype.itemsize}')
    return ref

  def array(self, ref: TensorRef) -> np.ndarray:
    """The tensor `ref` as a new native-endian numpy array."""
    s = ref.storage
    raw = self._zip.read(f'{self._prefix}data/{s.key}')
    flat = np.frombuffer(raw, s.dtype.newbyteorder(self._order)
                         if s.dtype.itemsize > 1 else s.dtype, count=s.numel)
    item = flat.dtype.itemsize
    view = np.lib.stride_tricks.as_strided(
        flat[ref.offset:], shape=ref.shape,
        strides=tuple(st * item for st in ref.stride))
    return np.array(view, dtype=s.dtype)

  def close(self) -> None:
    self._zip.close()

  def __enter__(self) -> 'TorchCheckpoint':
    return self

  def __exit__(self, *exc) -> None:
    self.close()


def open_checkpoint(path: str) -> TorchCheckpoint:
  """Opens and unpickles a torch zip file (module docstring).

  Raises:
    safe_pickle.RefusedPickle: the pickle names a global outside
      `checkpoint_globals()` (one line; nothing was run).
    ValueError: not a torch zip file, or a malformed one.
  """
  return TorchCheckpoint(path)


def find_tensors(tree: Any, prefix: str = '') -> dict[str, TensorRef]:
  """Every TensorRef in a nested dict/list, by '/'-joined path."""
  out: dict[str, TensorRef] = {}
  if isinstance(tree, TensorRef):
    out[prefix] = tree
  elif isinstance(tree, dict):
    for k, v in tree.items():
      out.update(find_tensors(v, f'{prefix}/{k}' if prefix else str(k)))
  elif isinstance(tree, (list, tuple)):
    for i, v in enumerate(tree):
      out.update(find_tensors(v, f'{prefix}/{i}' if prefix else str(i)))
  return out


def optional_get(tree: Any, *keys: Any) -> Optional[Any]:
  """tree[k0][k1]... or None where a level is missing or not indexable."""
  for key in keys:
    try:
      tree = tree[key]
    except (KeyError, IndexError, TypeError):
      return None
  return tree
