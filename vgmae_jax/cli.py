"""One-line answers to bad input, shared by every `python -m vgmae_jax.*` CLI.

`run(main)` replaces `absl.app.run(main)`:
  * `--config.FIELD=...` overrides are checked against the loaded config
    before absl parses them: an unknown field is one line naming the nearest
    valid field;
  * flag errors (unknown flag, missing required flag, bad value) are one
    line;
  * an exception from `main` is one line `error: ...` on stderr; the
    traceback only with `--verbose`;
  * exit codes: 2 for usage errors (bad flags, bad config fields, missing or
    unreadable files, bad values: `UsageError`, `ValueError`, `OSError`
    about files), 1 for failures while running (e.g. a diverged run,
    `FloatingPointError`, or a `ReportedError` such as a failed tracking
    evaluation), 130 for Ctrl-C;
  * JAX's backend-probe INFO lines are hidden (`quiet_backend_probes`).
Checks that name a flag (`require_file`, `require_path`) run before any
model is built or compiled, so a mistyped path costs no compile time.
`define_config_and_workdir` defines the `--config`/`--workdir` pair the
config-driven CLIs share (evaluate, readout.trainer, tools.paper_tables).
"""
import difflib
import importlib.util
import logging
import os
import sys
import traceback
from typing import Any, Callable, Sequence

from absl import app
from absl import flags

USAGE_EXIT, FAILURE_EXIT = 2, 1


class UsageError(ValueError):
  """Bad input from the command line (exit code 2); the message is a line."""


class ReportedError(RuntimeError):
  """A failure whose message says all (exit code 1, no --verbose hint)."""


def define_config_and_workdir(config_help: str, workdir_help: str, *,
                              config_required: bool = True) -> None:
  """Defines --config (a config file, locked) and --workdir once per process.

  Names already defined (e.g. by another entry point imported in the same
  process) are reused.
  """
  # pylint: disable-next=g-import-not-at-top
  from ml_collections import config_flags
  if 'config' not in flags.FLAGS:
    config_flags.DEFINE_config_file('config', None, config_help,
                                    lock_config=True)
  if 'workdir' not in flags.FLAGS:
    flags.DEFINE_string('workdir', None, workdir_help)
  flags.mark_flags_as_required(['config', 'workdir'] if config_required
                               else ['workdir'])


def require_file(flag: str, path: str | None, what: str = 'file') -> str:
  """`path` if it is a readable file, else a UsageError naming `--flag`."""
  if not path:
    raise UsageError(f'--{flag}: not set (expected a {what})')
  if not os.path.exists(path):
    raise UsageError(f'--{flag}: no such {what}: {path!r}')
  if not os.path.isfile(path):
    raise UsageError(f'--{flag}: expected a {what}, got a directory: '
                     f'{path!r}')
  if not os.access(path, os.R_OK):
    raise UsageError(f'--{flag}: cannot read {path!r} (permission denied)')
  return path


def require_path(flag: str, path: str | None,
                 what: str = 'file or directory') -> str:
  """`path` if it exists (file or directory), else a UsageError."""
  if not path:
    raise UsageError(f'--{flag}: not set (expected a {what})')
  if not os.path.exists(path):
    raise UsageError(f'--{flag}: no such {what}: {path!r}')
  if not os.access(path, os.R_OK):
    raise UsageError(f'--{flag}: cannot read {path!r} (permission denied)')
  return path


def one_line(message: str) -> str:
  """Joins a (possibly multi-line) message into one line."""
  return ' '.join(part.strip() for part in str(message).splitlines()
                  if part.strip())


def fail(message: str, code: int = USAGE_EXIT) -> None:
  """Prints `error: <message>` (one line) to stderr and exits with `code`."""
  print(f'error: {one_line(message)}', file=sys.stderr, flush=True)
  sys.exit(code)


def config_fields(config: Any, prefix: str = '') -> list[str]:
  """All dotted field names of a ConfigDict (nested dicts and leaves)."""
  names = []
  for key in config.keys():
    name = f'{prefix}{key}'
    names.append(name)
    value = config[key]
    if hasattr(value, 'keys') and hasattr(value, 'items'):
      names.extend(config_fields(value, name + '.'))
  return names


def nearest_field(name: str, fields: Sequence[str]) -> str | None:
  """The closest valid dotted field to `name` (or None)."""
  last = name.rsplit('.', 1)[-1]
  for candidates, key in ((fields, name),
                          ([f.rsplit('.', 1)[-1] for f in fields], last)):
    match = difflib.get_close_matches(key, candidates, n=1, cutoff=0.6)
    if match:
      if candidates is fields:
        return match[0]
      return fields[candidates.index(match[0])]
  return None


def _load_config(spec: str) -> Any:
  """Loads `path.py[:arg]` the way ml_collections' config flag does."""
  path, _, arg = spec.partition(':')
  if not os.path.isfile(path):
    raise UsageError(f'--config: no such config file: {path!r}')
  module_spec = importlib.util.spec_from_file_location('_cli_config', path)
  module = importlib.util.module_from_spec(module_spec)
  try:
    module_spec.loader.exec_module(module)
    return module.get_config(arg) if arg else module.get_config()
  except Exception as e:  # pylint: disable=broad-except
    raise UsageError(f'--config={spec}: {type(e).__name__}: {e}') from e


def _config_arguments(argv: Sequence[str]) -> tuple[str | None, list[str]]:
  """(--config value, [dotted override names]) found in argv."""
  spec, overrides = None, []
  args = list(argv[1:])
  for i, arg in enumerate(args):
    if arg == '--':
      break
    if arg.startswith('--config='):
      spec = arg[len('--config='):]
    elif arg == '--config' and i + 1 < len(args):
      spec = args[i + 1]
    elif arg.startswith('--config.'):
      overrides.append(arg[len('--config.'):].split('=', 1)[0])
  return spec, overrides


def check_config_overrides(argv: Sequence[str]) -> None:
  """UsageError for a `--config.FIELD` the config does not have."""
  spec, overrides = _config_arguments(argv)
  if spec is None:
    return
  config = _load_config(spec)
  if not overrides:
    return
  fields = config_fields(config)
  for name in overrides:
    if name in fields:
      continue
    guess = nearest_field(name, fields)
    hint = (f'; did you mean --config.{guess}?' if guess else
            f"; the config's fields are {', '.join(sorted(config.keys()))}")
    raise UsageError(f'--config.{name}: {spec!r} has no field {name!r}{hint}')


def _parse_flags(argv: Sequence[str]) -> list[str]:
  try:
    return flags.FLAGS(argv)
  except flags.Error as e:
    fail(e, USAGE_EXIT)
  except Exception as e:  # pylint: disable=broad-except
    # ml_collections reports bad override values as assorted exceptions.
    fail(f'{type(e).__name__}: {e}', USAGE_EXIT)
  return []


def exit_code(error: BaseException) -> int:
  """2 for usage errors (bad input), 1 for failures while running."""
  if isinstance(error, (app.UsageError, UsageError, ValueError,
                        FileNotFoundError, NotADirectoryError,
                        IsADirectoryError, PermissionError)):
    return USAGE_EXIT
  return FAILURE_EXIT


def _wrap(main: Callable[[list[str]], Any]) -> Callable[[list[str]], Any]:
  def wrapped(argv):
    if len(argv) > 1:
      fail(f'unexpected arguments {argv[1:]} (flags are --name=value)',
           USAGE_EXIT)
    try:
      return main(argv)
    except (SystemExit, KeyboardInterrupt):
      raise
    except Exception as e:  # pylint: disable=broad-except
      code = exit_code(e)
      if flags.FLAGS['verbose'].value:
        traceback.print_exc()
        sys.exit(code)
      plain = (UsageError, app.UsageError, FloatingPointError,
               FileNotFoundError, ReportedError)
      message = str(e) if isinstance(e, plain) else (
          f'{type(e).__name__}: {e}')
      if code == FAILURE_EXIT and not isinstance(e, plain):
        message += ' (rerun with --verbose for the traceback)'
      fail(message, code)
  return wrapped


# JAX's backend discovery logs every platform it fails to start at INFO
# ("Unable to initialize backend 'tpu': ... libtpu.so ..." on a machine
# without TPUs), which absl prints on every run. Its warnings (e.g. a GPU
# seen without a CUDA jaxlib) and errors still show.
BACKEND_PROBE_LOGGER = 'jax._src.xla_bridge'


def quiet_backend_probes() -> None:
  """Hides the INFO lines of JAX's platform probing (warnings stay)."""
  logging.getLogger(BACKEND_PROBE_LOGGER).setLevel(logging.WARNING)


def run(main: Callable[[list[str]], Any],
        argv: Sequence[str] | None = None) -> None:
  """`absl.app.run(main)` with the one-line error handling (module doc) and
  without JAX's backend-probe INFO lines (`quiet_backend_probes`)."""
  quiet_backend_probes()
  if 'verbose' not in flags.FLAGS:
    flags.DEFINE_bool('verbose', False,
                      'Show the traceback of an error (default: one line).')
  argv = list(sys.argv if argv is None else argv)
  verbose = any(a in ('--verbose', '--verbose=true', '--verbose=1')
                for a in argv[1:])
  try:
    check_config_overrides(argv)
  except UsageError as e:
    if verbose:
      raise
    fail(e, USAGE_EXIT)
  try:
    app.run(_wrap(main), argv=argv, flags_parser=_parse_flags)
  except KeyboardInterrupt:
    fail('interrupted', 130)
