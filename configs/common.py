"""Shared config helpers.

The config argument follows big_vision: `--config=configs/pretrain.py:tiny` or
`--config=configs/pretrain.py:variant=base,runlocal`. A bare word without `=`
is taken as the value of the first key (the variant).
"""
import ast

import ml_collections


def parse_arg(arg, lazy=False, **spec):
  """Parses `"a,b=1,c=x"` into a ConfigDict with defaults from `spec`.

  Args:
    arg: the string after the colon of `--config=path.py:arg` (or None).
    lazy: if True, unknown keys are kept; otherwise they raise ValueError.
    **spec: the known keys and their default values (the type is kept).

  Returns:
    A ConfigDict with one entry per key of `spec`.
  """
  result = ml_collections.ConfigDict(dict(spec))
  if not arg:
    return result
  first_key = next(iter(spec)) if spec else None
  for token in arg.split(','):
    token = token.strip()
    if not token:
      continue
    if '=' in token:
      key, value = token.split('=', 1)
    elif first_key is not None and isinstance(spec[first_key], str) and (
        token not in spec or not isinstance(spec[token], bool)):
      key, value = first_key, token
    else:
      key, value = token, 'True'
    if key not in spec and not lazy:
      raise ValueError(
          f'config argument: unknown key {key!r} in {arg!r}; known keys are '
          f'{sorted(spec)}')
    default = spec.get(key)
    if isinstance(default, bool):
      value = value.lower() in ('1', 'true', 'yes')
    elif isinstance(default, (int, float)) and not isinstance(default, bool):
      value = type(default)(ast.literal_eval(value))
    result[key] = value
  return result
