"""Argument parsing for the benchmark scripts: bad input is one line.

`Parser` is an `argparse.ArgumentParser` whose errors go through
`vgmae_jax.cli.fail`: one line `error: argument --flag: ...` on stderr and
exit code 2 (the project's pattern, vgmae_jax/cli.py). The `*_list` types
parse comma-separated values and name what they expected.
"""
import argparse
from typing import Callable, Sequence

from vgmae_jax import cli


class Parser(argparse.ArgumentParser):
  """ArgumentParser with one-line errors (exit 2)."""

  def error(self, message):
    cli.fail(message, cli.USAGE_EXIT)


def int_list(minimum: int = 1) -> Callable[[str], list[int]]:
  """Type for '8,16': a non-empty list of ints >= minimum."""
  def parse(text: str) -> list[int]:
    try:
      values = [int(v) for v in text.split(',') if v.strip()]
    except ValueError:
      values = []
    if not values or min(values) < minimum:
      raise argparse.ArgumentTypeError(
          f'expected comma-separated integers >= {minimum}, got {text!r}')
    return values
  return parse


def _number(convert: Callable[[str], float], is_valid: Callable[[float], bool],
            expected: str) -> Callable[[str], float]:
  """Type for one number: `convert`ed, and `is_valid` or an error naming
  `expected`."""
  def parse(text: str):
    try:
      value = convert(text)
    except ValueError:
      value = None
    if value is None or not is_valid(value):
      raise argparse.ArgumentTypeError(f'expected {expected}, got {text!r}')
    return value
  return parse


positive_int = _number(int, lambda v: v >= 1, 'an integer >= 1')
positive_int.__doc__ = 'Type for an int >= 1.'
positive_float = _number(float, lambda v: v > 0, 'a number > 0')
positive_float.__doc__ = 'Type for a float > 0.'


def choice_list(choices: Sequence[str]) -> Callable[[str], list[str]]:
  """Type for 'a,b': a non-empty list drawn from `choices` (order kept)."""
  def parse(text: str) -> list[str]:
    values = [v.strip() for v in text.split(',') if v.strip()]
    bad = [v for v in values if v not in choices]
    if not values or bad:
      raise argparse.ArgumentTypeError(
          f'expected a comma-separated subset of {",".join(choices)}, got '
          f'{text!r}')
    return values
  return parse
