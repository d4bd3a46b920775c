"""Stopping a run: preemption signals and lost peers (single and multi-host).

`PreemptionWatcher` turns SIGTERM into a flag the training loop polls at
step boundaries (`train.loop.run_steps` then saves and returns); on
multi-host jobs it uses JAX's preemption sync point so that all hosts save
the same step.

`PeerWatch` ends a multi-process run whose peer is gone. Every process beats
a counter in JAX's distributed key-value store (`vgmae_jax/alive/<i>`) every
`interval_s` and reads the others' (one thread); a second thread judges
what the first has heard, so a store call that hangs delays no verdict. A
peer whose counter has not moved for `config.peer_timeout_s` by the
store's latest answer (also one that announced its exit with an error
while this process runs on), or a coordinator (process 0) that has not
answered for that long unless it announced a normal end, is lost: this
process prints one line on stderr,

  error: lost JAX process 1 of 2 (no heartbeat for 60 s): stopping process
  0 (exit 75); the newest verified checkpoint is step 80 in DIR: rerun all
  processes with the same command to resume from it

and exits with LOST_PEER_EXIT (75, EX_TEMPFAIL: rerun) at once, without
running anything else (its collectives with the lost peer never return).
So a survivor exits within peer_timeout_s + interval_s of the loss. A save
that was in flight is left without its digest record and is never used
(`checkpointing`). `initialize_multihost` starts JAX's distributed runtime
with its heartbeat timeout at twice `config.peer_timeout_s` (JAX's own
termination, a C++ abort, only as a backstop) and the watch; `watching`
wraps the run: a normal end is announced to the peers, and an exception on
a multi-process run first waits (at most the timeout) for the watch's
verdict, so a lost peer is reported as such rather than as the collective
error it caused.
"""
import contextlib
import ctypes
import os
import signal
import sys
import threading
import time
from typing import Any, Iterator

from absl import logging
import jax
from jax.experimental import multihost_utils

from vgmae_jax.train import checkpoint_digests

LOST_PEER_EXIT = 75
_KEY = 'vgmae_jax/alive/'
_DONE = 'done'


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


def _distributed_client() -> Any:
  """JAX's distributed runtime client (None before initialize).

  jax 0.10 has no public handle on it; orbax reads the same attribute
  (its `multihost.get_jax_distributed_client`).
  """
  state = getattr(jax._src.distributed, 'global_state', None)  # pylint: disable=protected-access
  return getattr(state, 'client', None)


class PeerWatch:
  """A daemon thread that ends this process when a peer is lost (module
  docstring).

  Attributes:
    timeout_s: seconds without a peer's heartbeat before it is lost.
    interval_s: seconds between heartbeats.
  """

  def __init__(self, client: Any, *, timeout_s: float, checkpoint_dir: str,
               process_index: int | None = None,
               process_count: int | None = None):
    if not timeout_s > 0:
      raise ValueError(f'config.peer_timeout_s: expected > 0, got '
                       f'{timeout_s!r}')
    self.timeout_s = float(timeout_s)
    self.interval_s = min(5.0, max(0.5, self.timeout_s / 10))
    self._client = client
    self._index = jax.process_index() if process_index is None else (
        process_index)
    self._count = jax.process_count() if process_count is None else (
        process_count)
    self._checkpoint_dir = checkpoint_dir
    self._beats = 0
    self._seen = {}      # peer -> (value, monotonic time it last changed)
    self._latest = {}    # peer -> the value it wrote last
    self._started = self._answered = time.monotonic()
    self._error = None   # the store's last error, if its last call failed
    self._stop = threading.Event()
    self._thread = threading.Thread(target=self._run, name='peer-watch',
                                    daemon=True)
    self._exchanger = threading.Thread(target=self._exchange,
                                       name='peer-beat', daemon=True)
    self._unhook = None  # puts back the SIGABRT handler (_hook_abort)

  def start(self) -> 'PeerWatch':
    """Beats once, starts the threads and hooks JAX's abort (below)."""
    self._beat()
    self._started = self._answered = time.monotonic()
    self._exchanger.start()
    self._thread.start()
    self._hook_abort()
    return self

  def _hook_abort(self) -> None:
    """Catches SIGABRT so that JAX's own end of a lost job gets our line.

    When the coordinator dies, JAX's client aborts the process at once
    (C++ `LOG(FATAL)` 'the JAX distributed service detected fatal errors',
    then abort()): faster than any heartbeat. A C-level SIGABRT handler
    (ctypes; Linux/glibc) asks the store within 2 interval_s whether a peer
    is lost (where the store is gone or hangs: the coordinator names the
    peer whose beat stopped longest ago, at least 2 interval_s, as the
    watch last heard it; another process names the coordinator): then
    `_lost` prints the line and exits 75; otherwise it passes the signal to
    the handler it replaced (e.g. faulthandler's) and the abort goes on as
    before. That is also the backstop of a watch thread that cannot run
    (a blocked call holding Python's lock): JAX's own heartbeat abort at
    twice the timeout still ends the process with this project's line.
    """
    try:
      libc = ctypes.CDLL(None, use_errno=True)
      handler_type = ctypes.CFUNCTYPE(None, ctypes.c_int)
      libc.signal.restype = ctypes.c_void_p
      libc.signal.argtypes = [ctypes.c_int, handler_type]
    except (OSError, AttributeError) as e:
      logging.warning('No SIGABRT hook (%s): a lost coordinator ends this '
                      "process with JAX's message only.", e)
      return
    previous = []

    def on_abort(signum):
      verdict = []
      probe = threading.Thread(target=lambda: verdict.append(self._probe()),
                               daemon=True)
      probe.start()
      probe.join(2 * self.interval_s)
      if not verdict:  # the store hangs: judge from memory
        verdict.append((0, 'the coordinator does not answer')
                       if self._index != 0 else
                       self._stale_peer(None, 2 * self.interval_s))
      if verdict and verdict[0] is not None:
        peer, why = verdict[0]
        self._lost(peer, f"{why}; JAX's distributed runtime aborted")
      if previous and previous[0] not in (None, 0, 1):  # not SIG_DFL/IGN
        handler_type(previous[0])(signum)

    self._abort_handler = handler_type(on_abort)  # keep it alive
    previous.append(libc.signal(signal.SIGABRT, self._abort_handler))

    def unhook():
      if previous[0] is not None:
        libc.signal(signal.SIGABRT, handler_type(previous[0]))
      else:
        signal.signal(signal.SIGABRT, signal.SIG_DFL)

    self._unhook = unhook

  def _probe(self) -> tuple[int, str] | None:
    """(lost peer, why) from a fresh look at the store, or None. On the
    coordinator, whose own store is torn down once JAX has seen the loss,
    a store that fails is judged from the watch's memory of the beats."""
    try:
      values = self._values()
    except Exception:  # pylint: disable=broad-except
      if self._index != 0:
        return (0, 'the coordinator is gone')
      values = None
    return self._stale_peer(values, 2 * self.interval_s)

  def _stale_peer(self, values: dict[int, str] | None,
                  min_age_s: float) -> tuple[int, str] | None:
    """The peer whose beat has not changed for longest, if at least
    `min_age_s` (and, given fresh `values`, still unchanged there)."""
    now = time.monotonic()
    stale = [(since, peer) for peer, (value, since) in dict(self._seen).items()
             if value != _DONE and now - since >= min_age_s
             and (values is None or values.get(peer) == value)]
    if not stale:
      return None
    since, peer = min(stale)
    return peer, f'no heartbeat for {now - since:.0f} s'

  def _beat(self, value: str | None = None) -> None:
    if value is None:
      self._beats += 1
      value = str(self._beats)
    self._client.key_value_set(f'{_KEY}{self._index}', value,
                               allow_overwrite=True)

  def _values(self) -> dict[int, str]:
    """{process: its latest value} of the peers that have beaten."""
    out = {}
    for key, value in self._client.key_value_dir_get(_KEY):
      name = key.rsplit('/', 1)[-1]
      if name.isdigit() and int(name) != self._index:
        out[int(name)] = value
    return out

  def _exchange(self) -> None:
    """Beats and reads the store every interval_s. Its own thread, so that
    a store call that hangs never holds back the verdict (`_run`)."""
    while not self._stop.wait(self.interval_s):
      try:
        self._beat()
        values = self._values()
      except Exception as e:  # pylint: disable=broad-except
        self._error = e
        continue
      now = time.monotonic()
      for peer, value in values.items():
        if self._seen.get(peer, (None,))[0] != value:
          self._seen[peer] = (value, now)
      self._latest.update(values)
      self._answered = now

  def _verdict(self, now: float) -> tuple[int, str] | None:
    """(lost peer, why) by the rules of the module docstring, or None."""
    silent = now - self._answered
    if silent >= self.timeout_s:
      if self._latest.get(0) == _DONE:
        return None  # the coordinator ended on purpose: nothing to watch
      if self._index != 0:
        what = type(self._error).__name__ if self._error else 'no answer'
        return 0, (f'the coordinator has not answered for {silent:.0f} s: '
                   f'{what}')
      return self._stale_peer(None, self.timeout_s)
    for peer in range(self._count):
      value = self._latest.get(peer)
      if peer == self._index or value == _DONE:
        continue
      since = self._seen.get(peer, (None, self._started))[1]
      # Judged by the store's latest answer: a peer is not blamed for the
      # time the store itself was silent (that is the check above).
      if self._answered - since >= self.timeout_s:
        said = f', its last word: {value}' if str(value).startswith(
            'exit') else ''
        return peer, f'no heartbeat for {now - since:.0f} s{said}'
    return None

  def _run(self) -> None:
    while not self._stop.wait(self.interval_s):
      verdict = self._verdict(time.monotonic())
      if verdict is not None:
        self._lost(*verdict)

  def _lost(self, peer: int, why: str) -> None:
    """Prints the line and exits the process (never returns)."""
    step = checkpoint_digests.newest_recorded_step(self._checkpoint_dir)
    if step is None:
      then = ('no checkpoint has been verified yet: rerun all processes '
              'with the same command to start again')
    else:
      then = (f'the newest verified checkpoint is step {step} in '
              f'{self._checkpoint_dir}: rerun all processes with the same '
              'command to resume from it')
    print(f'error: lost JAX process {peer} of {self._count} ({why}): '
          f'stopping process {self._index} (exit {LOST_PEER_EXIT}); {then}',
          file=sys.stderr, flush=True)
    os._exit(LOST_PEER_EXIT)  # pylint: disable=protected-access

  def settle(self) -> None:
    """After an error in this process: returns once every peer has beaten
    again or ended on purpose (the error is this process's own), or never
    (the watch finds a peer lost and exits the process). Waits at most
    timeout_s + 2 interval_s."""
    start = time.monotonic()
    deadline = start + self.timeout_s + 2 * self.interval_s
    before = dict(self._latest)
    peers = [p for p in range(self._count) if p != self._index]

    def count(value):
      return int(value) if str(value).isdigit() else 0

    def answered(p, value):
      # A beat the peer wrote just before it died can still be read after
      # the error: alive means two more beats, the newest first seen now.
      return (value == _DONE or str(value).startswith('exit') or (
          count(value) >= count(before.get(p)) + 2
          and self._seen.get(p, (None, start))[1] > start))

    while time.monotonic() < deadline:
      now = dict(self._latest)
      if all(answered(p, now.get(p)) for p in peers):
        return
      time.sleep(self.interval_s / 2)

  def stop(self, exit_code: int = 0) -> None:
    """Tells the peers this process ends on purpose and stops beating."""
    self._stop.set()
    self._thread.join()
    self._exchanger.join(self.timeout_s)  # no beat may land after the last
    if self._unhook is not None:
      self._unhook()
    try:
      self._beat(_DONE if exit_code == 0 else f'exit {exit_code}')
    except Exception:  # pylint: disable=broad-except
      pass


def initialize_multihost(config: Any, workdir: str) -> PeerWatch | None:
  """`jax.distributed.initialize()` with the heartbeat bound of
  `config.peer_timeout_s`, then the `PeerWatch` of `workdir`'s checkpoints
  (None when the runtime has a single process)."""
  jax.distributed.initialize(
      heartbeat_timeout_seconds=int(2 * config.peer_timeout_s))
  client = _distributed_client()
  if jax.process_count() == 1:
    return None
  if client is None:
    logging.warning('No JAX distributed client found: a lost peer ends the '
                    'run through JAX heartbeats only.')
    return None
  return PeerWatch(client, timeout_s=config.peer_timeout_s,
                   checkpoint_dir=os.path.join(workdir, 'checkpoints')
                   ).start()


@contextlib.contextmanager
def watching(watch: PeerWatch | None) -> Iterator[None]:
  """Runs the body under `watch` (module docstring); no-op for None."""
  if watch is None:
    yield
    return
  try:
    yield
  except BaseException as e:
    watch.settle()  # exits here if a peer was lost
    watch.stop(exit_code=e.code if isinstance(e, SystemExit) and isinstance(
        e.code, int) else 1)
    raise
  watch.stop()
