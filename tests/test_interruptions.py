"""PeerWatch's decisions on a fake key-value store, and the resume advice.

The real 2-process runs are tests/test_dead_peer.py (slow); these check the
rules quickly: a silent peer is lost after the timeout, a peer that ended on
purpose is not, a coordinator that stops answering is, `settle` returns as
soon as every peer has beaten, and the finite guard's advice depends on
whether the run started from a verified state.
"""
import os
import re
import threading
import time

import pytest

from vgmae_jax.train import checkpoint_digests
from vgmae_jax.train import interruptions
from vgmae_jax.train import loop


class FakeStore:
  """The two calls PeerWatch makes on JAX's distributed client."""

  def __init__(self):
    self.values = {}
    self.down = False
    self.hang = threading.Event()     # set: every call blocks until released
    self.released = threading.Event()
    self.lock = threading.Lock()

  def _call(self):
    if self.hang.is_set():
      self.released.wait()
    if self.down:
      raise RuntimeError('UNAVAILABLE: connection refused')

  def key_value_set(self, key, value, allow_overwrite=False):
    del allow_overwrite
    self._call()
    if self.down:
      raise RuntimeError('UNAVAILABLE: connection refused')
    with self.lock:
      self.values[key] = value

  def key_value_dir_get(self, prefix):
    self._call()
    if self.down:
      raise RuntimeError('UNAVAILABLE: connection refused')
    with self.lock:
      return [(k, v) for k, v in self.values.items() if k.startswith(prefix)]


class RecordingWatch(interruptions.PeerWatch):
  """Records the verdict instead of printing it and exiting."""

  def __init__(self, *args, **kwargs):
    super().__init__(*args, **kwargs)
    self.verdict = None
    self.decided = threading.Event()

  def _lost(self, peer, why):
    if self.verdict is None:
      self.verdict = (peer, why)
    self._stop.set()  # ends the watch thread, as os._exit ends the process
    self.decided.set()

  def _hook_abort(self):
    pass  # no process-wide signal handler in the test process


def _watch(store, index=0, count=2, timeout_s=1.0):
  watch = RecordingWatch(store, timeout_s=timeout_s, checkpoint_dir='/nope',
                         process_index=index, process_count=count)
  watch.interval_s = 0.05
  return watch


def _beat_as(store, peer, stop, value=None):
  def run():
    n = 0
    while not stop.is_set():
      n += 1
      try:
        store.key_value_set(f'vgmae_jax/alive/{peer}', value or str(n))
      except RuntimeError:  # the store went down: so did this peer
        return
      time.sleep(0.05)
  thread = threading.Thread(target=run, daemon=True)
  thread.start()
  return thread


def test_a_silent_peer_is_lost_after_the_timeout_and_a_live_one_is_not():
  """Would catch: a watch that never fires, fires on a live peer, or names
  the wrong process."""
  store, stop = FakeStore(), threading.Event()
  _beat_as(store, 1, stop)
  _beat_as(store, 2, stop)
  watch = _watch(store, count=3).start()
  try:
    assert not watch.decided.wait(1.5)   # both peers beat: nothing
    started = time.monotonic()
    stop.set()                            # both fall silent
    assert watch.decided.wait(3.0)
    assert 0.9 <= time.monotonic() - started <= 2.5
    assert watch.verdict[0] in (1, 2)
    assert watch.verdict[1].startswith('no heartbeat for 1 s')
  finally:
    stop.set()


def test_a_peer_that_ended_on_purpose_is_not_lost_one_that_failed_is():
  """Would catch: a normal end taken for a loss (the last process would be
  killed while it writes its outputs), or a peer's error exit never
  reported."""
  store = FakeStore()
  store.key_value_set('vgmae_jax/alive/1', 'done')
  watch = _watch(store).start()
  assert not watch.decided.wait(1.5)
  watch.stop()
  assert store.values['vgmae_jax/alive/0'] == 'done'
  store.key_value_set('vgmae_jax/alive/1', 'exit 1')
  watch = _watch(store).start()
  assert watch.decided.wait(3.0)
  assert watch.verdict == (1, 'no heartbeat for 1 s, its last word: exit 1')


def test_a_coordinator_that_stops_answering_is_lost():
  """Would catch: a process 1 that waits forever when process 0 is gone,
  or one that gives up while process 0 had said it was done."""
  store, stop = FakeStore(), threading.Event()
  watch = _watch(store, index=1).start()
  _beat_as(store, 0, stop)
  time.sleep(0.3)
  store.down = True
  assert watch.decided.wait(3.0)
  assert watch.verdict[0] == 0
  assert watch.verdict[1].startswith('the coordinator has not answered for')
  stop.set()
  store = FakeStore()
  store.key_value_set('vgmae_jax/alive/0', 'done')
  watch = _watch(store, index=1).start()
  time.sleep(0.3)
  store.down = True
  assert not watch.decided.wait(1.5)


def test_a_store_that_hangs_delays_no_verdict():
  """Would catch: a watch whose own store call never returns (the
  coordinator's service stuck on the dead peer) and so never judges: the
  survivor then waits for JAX's abort, or forever."""
  store, stop = FakeStore(), threading.Event()
  beater = threading.Thread(target=lambda: [
      store.values.__setitem__('vgmae_jax/alive/1', str(time.monotonic()))
      for _ in iter(lambda: stop.wait(0.05), True)], daemon=True)
  beater.start()   # peer 1 beats into the store directly (never blocks)
  watch = _watch(store).start()
  try:
    assert not watch.decided.wait(1.0)
    store.hang.set()     # this process's store calls block from now on
    stop.set()           # and peer 1 dies
    started = time.monotonic()
    assert watch.decided.wait(3.0)
    assert 0.8 <= time.monotonic() - started <= 2.5
    assert watch.verdict[0] == 1
    assert watch.verdict[1].startswith('no heartbeat for 1 s'), watch.verdict
  finally:
    stop.set()
    store.released.set()


def test_the_abort_verdict_on_a_coordinator_whose_store_is_gone():
  """JAX's heartbeat abort is the backstop when the watch thread cannot
  run; by then the coordinator's own store fails. Would catch: a
  coordinator that passes the abort on (exit -6, no line) although its
  memory shows which peer stopped beating, or one that blames a peer that
  beat just now."""
  store, stop = FakeStore(), threading.Event()
  _beat_as(store, 1, stop)
  watch = _watch(store, timeout_s=30.0).start()
  try:
    time.sleep(0.3)
    store.down = True
    assert watch._probe() is None   # pylint: disable=protected-access
    stop.set()
    time.sleep(0.3)                 # > 2 interval_s without a beat
    peer, why = watch._probe()      # pylint: disable=protected-access
    assert peer == 1 and re.fullmatch(r'no heartbeat for \d+ s', why), why
    other = interruptions.PeerWatch(store, timeout_s=30.0, checkpoint_dir='',
                                    process_index=1, process_count=2)
    assert other._probe() == (0, 'the coordinator is gone')  # pylint: disable=protected-access
  finally:
    stop.set()
    watch.stop()


def test_settle_returns_once_every_peer_beats():
  """Would catch: an error of this process held back for the whole timeout
  when every peer is alive."""
  store, stop = FakeStore(), threading.Event()
  _beat_as(store, 1, stop)
  watch = _watch(store, timeout_s=30.0).start()
  try:
    time.sleep(0.2)
    started = time.monotonic()
    watch.settle()
    assert time.monotonic() - started < 1.0
  finally:
    stop.set()
    watch.stop(exit_code=1)
  assert store.values['vgmae_jax/alive/0'] == 'exit 1'


def test_the_lost_line(tmp_path, capsys, monkeypatch):
  """The line names the lost process, this one, the exit code and the
  newest checkpoint with a digest record (the one a rerun uses)."""
  for step, recorded in ((4, True), (6, False)):
    os.makedirs(tmp_path / str(step))
    if recorded:
      (tmp_path / str(step) / checkpoint_digests.DIGEST_FILE).write_text('{}')
  exits = []
  monkeypatch.setattr(os, '_exit', exits.append)
  watch = interruptions.PeerWatch(FakeStore(), timeout_s=10,
                                  checkpoint_dir=str(tmp_path),
                                  process_index=0, process_count=2)
  watch._lost(1, 'no heartbeat for 10 s')  # pylint: disable=protected-access
  assert exits == [interruptions.LOST_PEER_EXIT] == [75]
  assert capsys.readouterr().err == (
      'error: lost JAX process 1 of 2 (no heartbeat for 10 s): stopping '
      f'process 0 (exit 75); the newest verified checkpoint is step 4 in '
      f'{tmp_path}: rerun all processes with the same command to resume from '
      'it\n')
  with pytest.raises(ValueError, match='config.peer_timeout_s: expected > 0'):
    interruptions.PeerWatch(FakeStore(), timeout_s=0, checkpoint_dir='')


class _Ckpt:
  """The two calls `loop.resume_hint` makes, on a directory whose rerun
  step is `rerun`."""
  directory = '/w/checkpoints'

  def __init__(self, rerun):
    self.rerun = rerun

  def wait_until_finished(self):
    pass

  def rerun_step(self):
    return self.rerun


def test_resume_advice_suggests_the_lr_only_after_a_verified_start():
  """Would catch: lr advice after a start from unverified state (before:
  every rerun failed the same way on a broken checkpoint), or naming a
  step other than the one a rerun uses."""
  verified = checkpoint_digests.RestoreInfo(10, True)
  assert loop.resume_hint(_Ckpt(verified), True) == (
      'the newest verified checkpoint is step 10 in /w/checkpoints '
      '(rerunning resumes from it) (lower config.lr or raise '
      'config.warmup_steps)')
  unverified = loop.resume_hint(_Ckpt(verified), False)
  assert 'lower config.lr' not in unverified
  assert unverified.startswith('the newest verified checkpoint is step 10')
  assert 'started from a state without digests' in unverified
  legacy = loop.resume_hint(_Ckpt(checkpoint_digests.RestoreInfo(5, False)),
                            False)
  assert legacy.startswith('rerunning resumes from step 5 in /w/checkpoints, '
                           'saved without digests (unverified);'), legacy
  assert loop.resume_hint(_Ckpt(None), True).startswith(
      'no checkpoint to resume from was saved yet')
