# Copyright 2026 The vgmae_jax Authors.
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""Reading pickles that come from outside without running code from them.

A pickle names the callables that rebuild its objects (`module.name`) and
`pickle.load` imports and calls whatever it names: a crafted file runs any
command. `load` reads with an unpickler whose only callables are the ones a
format needs, given by the caller as an allow-list; any other global ends the
read with `RefusedPickle`, one line naming the file and the `module.name` it
found. Containers and plain values (dict, list, tuple, str, bytes, numbers,
bool, None) need no global and always load.

`NUMPY_GLOBALS` is the allow-list of numpy arrays, dtypes and scalars (what
`pickle.dump` of an ndarray writes under numpy 1.x and 2.x, any protocol).
"""
import io
import pickle
import types
from typing import Any, BinaryIO, Callable, Mapping, Optional

import numpy as np


class RefusedPickle(ValueError):
  """A pickle named a global outside the allow-list (nothing was run)."""


def _numpy_globals() -> dict[tuple[str, str], Any]:
  """(module, name) -> object for numpy's pickle protocol.

  numpy 2 moved `numpy.core` to `numpy._core`; pickles of either version
  name either path, so both are admitted and map to the installed objects.
  """
  multiarray = np._core.multiarray  # pylint: disable=protected-access
  numeric = np._core.numeric  # pylint: disable=protected-access
  found = {
      ('numpy', 'ndarray'): np.ndarray,
      ('numpy', 'dtype'): np.dtype,
      # Protocol < 3 stores array bytes as latin-1 text re-encoded by this.
      ('_codecs', 'encode'): _latin1_encode,
  }
  for core in ('numpy.core', 'numpy._core'):
    found[(f'{core}.multiarray', '_reconstruct')] = multiarray._reconstruct  # pylint: disable=protected-access
    found[(f'{core}.multiarray', 'scalar')] = multiarray.scalar
    found[(f'{core}.numeric', '_frombuffer')] = numeric._frombuffer  # pylint: disable=protected-access
  # Dtype classes of numpy >= 1.25 pickles (np.dtype's own reduce).
  for name in dir(np.dtypes):
    if name.endswith('DType'):
      found[('numpy.dtypes', name)] = getattr(np.dtypes, name)
  return found


def _latin1_encode(text: str, encoding: str = 'latin1') -> bytes:
  """`_codecs.encode` restricted to the latin-1 text numpy writes."""
  if not isinstance(text, str) or encoding not in ('latin1', 'latin-1'):
    raise RefusedPickle(f'_codecs.encode: expected (str, "latin1"), got '
                        f'({type(text).__name__}, {encoding!r})')
  return text.encode('latin1')


NUMPY_GLOBALS: Mapping[tuple[str, str], Any] = _numpy_globals()


class _Call:
  """An allowed Python function as the pickle sees it: callable, with no
  `__dict__`, `__defaults__` or `__code__` a BUILD could change."""
  __slots__ = ('_fn',)

  def __init__(self, fn: Callable):
    self._fn = fn

  def __call__(self, *args, **kwargs):
    return self._fn(*args, **kwargs)


class _Unpickler(pickle.Unpickler):
  """`pickle.Unpickler` whose `find_class` only returns allowed objects."""

  def __init__(self, file: BinaryIO, *, allowed: Mapping[tuple[str, str], Any],
               source: str, persistent_load: Optional[Callable] = None):
    super().__init__(file)
    self._allowed = allowed
    self._source = source
    self._calls: dict[tuple[str, str], _Call] = {}
    if persistent_load is not None:
      self.persistent_load = persistent_load

  def find_class(self, module: str, name: str) -> Any:
    try:
      found = self._allowed[(module, name)]
      if isinstance(found, types.FunctionType):  # wrapped, per read
        found = self._calls.setdefault((module, name), _Call(found))
      return found
    except KeyError:
      raise RefusedPickle(
          f'{self._source}: refused to load: the pickle names '
          f'{module}.{name}, which is not among the types this format holds '
          '(nothing from the file was run)') from None


def load(file: BinaryIO | bytes, *, source: str,
         allowed: Mapping[tuple[str, str], Any] = NUMPY_GLOBALS,
         persistent_load: Optional[Callable[[Any], Any]] = None) -> Any:
  """Unpickles `file` admitting only the globals in `allowed`.

  Args:
    file: a binary file object, or the pickle's bytes.
    source: what to call the file in errors (e.g. its path).
    allowed: (module, name) -> the object to use for that global.
    persistent_load: optional handler of persistent ids (e.g. the storages
      of a torch file); None = a persistent id is an error.

  Returns:
    The unpickled object.

  Raises:
    RefusedPickle: the pickle named a global outside `allowed`.
    ValueError: the data is not a readable pickle (one line naming source).
  """
  if isinstance(file, (bytes, bytearray)):
    file = io.BytesIO(file)
  unpickler = _Unpickler(file, allowed=allowed, source=source,
                         persistent_load=persistent_load)
  try:
    return unpickler.load()
  except RefusedPickle:
    raise
  except (pickle.UnpicklingError, EOFError, AttributeError, ImportError,
          IndexError, TypeError, UnicodeDecodeError) as e:
    raise ValueError(f'{source}: not a readable pickle: '
                     f'{type(e).__name__}: {e}') from e
