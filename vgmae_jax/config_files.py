"""Config files loaded by path: `configs/` is a folder, not a package.

`python -m vgmae_jax.main --config=configs/pretrain.py:tiny` hands the path to
ml_collections, which executes the file; a config file reaches its siblings
(`common.py`, `pretrain.py`) through `sibling(__file__, name)`, so it works
from the repo root and, given an absolute path, from any directory, and no
top-level `configs` package is installed. Library code that builds a config
(`tools.paper_tables`, `evals.loading.load_pretrain_config`) uses `load_config`.
"""
import importlib.util
import os
import types

import ml_collections

# The repository root (this file is <root>/vgmae_jax/config_files.py).
REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def resolve(path: str) -> str:
  """`path` if it exists (absolute or from the working directory), else the
  same path under the repository root (e.g. 'configs/pretrain.py').

  Raises:
    FileNotFoundError: neither exists.
  """
  if os.path.isfile(path):
    return os.path.abspath(path)
  in_repo = os.path.join(REPO_ROOT, path)
  if not os.path.isabs(path) and os.path.isfile(in_repo):
    return in_repo
  raise FileNotFoundError(f'config file not found: {path!r} (also tried '
                          f'{in_repo!r})')


def load_module(path: str) -> types.ModuleType:
  """Executes a config file (see `resolve`) and returns it as a module."""
  path = resolve(path)
  name = 'vgmae_config_' + os.path.splitext(os.path.basename(path))[0]
  spec = importlib.util.spec_from_file_location(name, path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def sibling(config_file: str, name: str) -> types.ModuleType:
  """The config module `name` beside `config_file` (pass `__file__`)."""
  return load_module(os.path.join(os.path.dirname(os.path.abspath(
      config_file)), f'{name}.py'))


def load_config(spec: str) -> ml_collections.ConfigDict:
  """'configs/pretrain.py:tiny' -> that file's `get_config('tiny')`.

  The argument after ':' is optional (`get_config(None)`).
  """
  path, _, arg = spec.partition(':')
  return load_module(path).get_config(arg or None)
