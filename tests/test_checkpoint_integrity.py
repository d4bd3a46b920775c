"""Checkpoints that prove themselves: digests written after the commit and
checked on every restore; a damaged or torn step is never used.

Faults are injected as a bad disk block or a torn copy would leave them:
4 KB overwritten in the middle of the largest array-data file of a step
(size kept), the JSON metadata garbled in place, the digest record missing
(a save that did not finish), a record whose array or data-position entry
disagrees with what orbax restores.
"""
import glob
import json
import logging
import os

import jax
import numpy as np
import pytest

from vgmae_jax.evals import loading
from vgmae_jax.tools import export
from vgmae_jax.train import checkpoint_digests
from vgmae_jax.train import checkpointing
from vgmae_jax.train import metric_writers
from vgmae_jax.train import sharding
from vgmae_jax.train import train_state
from vgmae_jax.train import trainer

import tiny_configs
from test_train import fake_pipeline  # pylint: disable=unused-import


@pytest.fixture(scope='module')
def setup():
  """(config, mesh, state) of the tiny model on one device."""
  config = tiny_configs.tiny_config(total_steps=10)
  mesh = sharding.make_mesh(jax.devices()[:1])
  return config, mesh, train_state.create_train_state(
      config, jax.random.PRNGKey(3), mesh)


def _shifted(state, step):
  """`state` with every float param moved by `step` and step = `step`."""
  return state.replace(step=state.step + step, params=jax.tree.map(
      lambda x: x + step, state.params))


def _save(directory, config, state, steps, keep=3):
  with checkpointing.Checkpointer(directory, keep=keep) as ckpt:
    for step in steps:
      ckpt.save(step, _shifted(state, step), config=config)


def overwrite_middle(path, size=4096, byte=None):
  """Overwrites `size` bytes in the middle of a file in place (size kept);
  random bytes, or `byte` repeated. Returns the file's path."""
  total = os.path.getsize(path)
  size = min(size, total)
  data = (bytes([byte]) * size if byte is not None
          else np.random.default_rng(0).bytes(size))
  with open(path, 'r+b') as f:
    f.seek((total - size) // 2)
    f.write(data)
  assert os.path.getsize(path) == total
  return path


def largest_array_file(step_dir):
  """The largest array-data file (OCDBT 'd/' chunk) of a step directory."""
  files = [os.path.join(root, name)
           for root, _, names in os.walk(os.path.join(step_dir, 'state'))
           for name in names if os.path.basename(root) == 'd']
  return max(files, key=os.path.getsize)


def _abstract(config, mesh):
  return train_state.abstract_train_state(config, mesh)


def _warnings(caplog):
  return [r.getMessage() for r in caplog.records
          if r.levelno >= logging.WARNING]


def test_each_save_records_digests_after_the_commit(tmp_path, setup):
  """Would catch: no record, a record missing an array (the RNG key, the
  step), files or the data position, or one written before the commit."""
  config, mesh, state = setup
  directory = str(tmp_path / 'ckpt')
  _save(directory, config, state, [2])
  step_dir = os.path.join(directory, '2')
  with open(os.path.join(step_dir, checkpoint_digests.DIGEST_FILE)) as f:
    record = json.load(f)
  names = {checkpoint_digests.leaf_name(p) for p, _ in
           jax.tree_util.tree_leaves_with_path(state)}
  assert set(record['arrays']) == names and {'rng', 'step'} <= names
  assert record['data_position'] == 2 and record['step'] == 2
  assert 'meta/metadata' in record['files']
  assert any(f.startswith('state/') for f in record['files'])
  # The record matches the committed files (nothing changed after it).
  assert checkpoint_digests.file_digests(step_dir) == record['files']
  with checkpointing.Checkpointer(directory, read_only=True) as ckpt:
    assert ckpt.verified_steps() == [2]
    restored, meta = ckpt.restore(_abstract(config, mesh))
    assert tuple(ckpt.last_restore) == (2, True)
  assert meta['digests'] == checkpoint_digests.DIGEST_FILE
  for a, b in zip(jax.tree.leaves(_shifted(state, 2)),
                  jax.tree.leaves(restored)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize('fault', ['array_file', 'metadata'])
def test_a_damaged_newest_step_is_set_aside_and_the_previous_used(
    tmp_path, setup, caplog, fault):
  """4 KB of an array-data file, or the JSON metadata, garbled in place.

  Would catch: restoring the damaged step (before: it loaded the garbage,
  or failed with a bare UnicodeDecodeError naming no step or file); a
  fallback that deletes the bad step, does not say which step, file and
  check failed, or picks a step other than the newest good one.
  """
  config, mesh, state = setup
  directory = str(tmp_path / 'ckpt')
  _save(directory, config, state, [5, 10, 15])
  step_dir = os.path.join(directory, '15')
  if fault == 'array_file':
    bad = overwrite_middle(largest_array_file(step_dir))
  else:
    bad = overwrite_middle(os.path.join(step_dir, 'meta', 'metadata'),
                           size=64, byte=0xB3)
  rel = os.path.relpath(bad, step_dir)
  caplog.set_level(logging.WARNING)
  with checkpointing.Checkpointer(directory) as ckpt:
    restored, meta = ckpt.restore(_abstract(config, mesh))
    assert tuple(ckpt.last_restore) == (10, True)
    assert ckpt.all_steps() == [5, 10]
  assert meta['data']['start_step'] == 10 and int(restored.step) == 10
  lines = [m for m in _warnings(caplog) if 'step 15' in m]
  assert len(lines) == 1, _warnings(caplog)
  moved = os.path.join(directory, checkpoint_digests.UNVERIFIED_DIR, '15')
  assert lines[0] == (
      f'Using checkpoint step 10 in {directory}: step 15 failed its '
      f'integrity check ({rel}: sha256 mismatch (its bytes changed since '
      f'the save)), moved to {moved} (not deleted).'), lines[0]
  assert os.path.isfile(os.path.join(moved, rel))  # kept, not deleted


def test_a_save_without_its_record_is_never_used(tmp_path, setup, caplog):
  """A step whose digest record is missing (the save did not finish: the
  process died between orbax's commit and the record).

  Would catch: treating a committed-but-unrecorded (torn) save as good.
  """
  config, mesh, state = setup
  directory = str(tmp_path / 'ckpt')
  _save(directory, config, state, [1, 2])
  os.remove(os.path.join(directory, '2', checkpoint_digests.DIGEST_FILE))
  caplog.set_level(logging.WARNING)
  with checkpointing.Checkpointer(directory) as ckpt:
    assert ckpt.latest_verified_step() == 1 and ckpt.latest_step() == 2
    ckpt.restore(_abstract(config, mesh))
    assert tuple(ckpt.last_restore) == (1, True)
  assert any('step 2 failed its integrity check (digests.json: missing (the '
             'save did not finish))' in m for m in _warnings(caplog))


@pytest.mark.parametrize('entry', ['array', 'data_position'])
def test_restored_values_are_checked_against_the_record(tmp_path, setup,
                                                        entry):
  """A record whose array digest or data position disagrees with what the
  (intact) files restore, as a save torn between memory and disk leaves.

  Would catch: checking only the files (they match the record), or not
  checking the data position / RNG / step.
  """
  config, mesh, state = setup
  directory = str(tmp_path / 'ckpt')
  _save(directory, config, state, [3])
  path = os.path.join(directory, '3', checkpoint_digests.DIGEST_FILE)
  with open(path) as f:
    record = json.load(f)
  if entry == 'array':
    record['arrays']['rng']['sha256'] = '0' * 64
    want = 'array rng: restored values differ from those saved'
  else:
    record['data_position'] = 4
    want = 'meta/metadata: data position 3, 4 when saved'
  with open(path, 'w') as f:
    json.dump(record, f)
  with checkpointing.Checkpointer(directory, read_only=True) as ckpt:
    with pytest.raises(checkpoint_digests.IntegrityError) as error:
      ckpt.restore(_abstract(config, mesh), 3)
  assert str(error.value) == (f'checkpoint step 3 in {directory} failed its '
                              f'integrity check: {want}')


def test_none_passing_says_so_and_what_to_do(tmp_path, setup):
  """Would catch: starting over silently, deleting the bad steps, or an
  error that does not name each step's failure and the way out."""
  config, mesh, state = setup
  directory = str(tmp_path / 'ckpt')
  _save(directory, config, state, [1, 2])
  for step in (1, 2):
    overwrite_middle(largest_array_file(os.path.join(directory, str(step))))
  with checkpointing.Checkpointer(directory) as ckpt:
    with pytest.raises(checkpoint_digests.NoVerifiedCheckpointError) as error:
      ckpt.restore(_abstract(config, mesh))
  message = str(error.value)
  assert '\n' not in message
  assert message.startswith(f'no checkpoint in {directory} passes its '
                            'integrity check: step 2 failed'), message
  assert 'step 1 failed' in message and 'rerun to start from ' in message
  assert sorted(os.listdir(os.path.join(
      directory, checkpoint_digests.UNVERIFIED_DIR))) == ['1', '2']


def test_keep_n_never_deletes_the_last_verified_step(tmp_path, setup,
                                                     monkeypatch):
  """keep=1 while the record of step 2 cannot be written: step 1 (the
  newest verified) survives the save of 2, and goes once 3 is verified;
  the unverified 2 goes then too.

  Would catch: keep-N deleting the last verified checkpoint to make room
  for saves that cannot be used.
  """
  config, _, state = setup
  directory = str(tmp_path / 'ckpt')
  write = checkpoint_digests.write_record

  def fail_for_step_2(step_dir, record):
    if record['step'] == 2:
      raise OSError('disk full')
    write(step_dir, record)

  monkeypatch.setattr(checkpoint_digests, 'write_record', fail_for_step_2)
  seen = {}
  with checkpointing.Checkpointer(directory, keep=1) as ckpt:
    for step in (1, 2, 3, 4):
      ckpt.save(step, _shifted(state, step), config=config)
      ckpt.wait_until_finished()
      seen[step] = (ckpt.all_steps(), ckpt.verified_steps())
  assert seen == {1: ([1], [1]), 2: ([1, 2], [1]), 3: ([3], [3]),
                  4: ([4], [4])}, seen


def test_a_checkpoint_from_before_digests_loads_unverified(tmp_path, setup,
                                                           caplog):
  """Would catch: refusing checkpoints written before digests existed (old
  workdirs would stop resuming), or loading them as verified."""
  config, mesh, state = setup
  directory = str(tmp_path / 'ckpt')
  _save(directory, config, state, [4])
  step_dir = os.path.join(directory, '4')
  os.remove(os.path.join(step_dir, checkpoint_digests.DIGEST_FILE))
  meta_path = os.path.join(step_dir, 'meta', 'metadata')
  with open(meta_path) as f:
    meta = json.load(f)
  del meta['digests']
  with open(meta_path, 'w') as f:
    json.dump(meta, f)
  caplog.set_level(logging.WARNING)
  with checkpointing.Checkpointer(directory, read_only=True) as ckpt:
    ckpt.restore(_abstract(config, mesh))
    assert tuple(ckpt.last_restore) == (4, False)
  assert any('saved without digests' in m and 'unverified' in m
             for m in _warnings(caplog))


def test_readers_fall_back_and_an_explicit_bad_step_is_refused(tmp_path,
                                                               setup):
  """The evaluator's loader (and export, init_from through it) on a
  workdir whose newest step is damaged: the newest good step is read and
  nothing is moved (read-only); asking for the damaged step is one line.

  Would catch: a reader that bypasses the check (loads step 7), or moves
  files in a directory it only reads.
  """
  config, mesh, state = setup
  directory = str(tmp_path / 'run' / 'checkpoints')
  _save(directory, config, state, [3, 7])
  overwrite_middle(largest_array_file(os.path.join(directory, '7')))
  _, _, params = loading.load_model(str(tmp_path / 'run'))
  np.testing.assert_array_equal(
      np.asarray(jax.tree.leaves(params)[0]),
      np.asarray(jax.tree.leaves(_shifted(state, 3).params)[0]))
  assert os.path.isdir(os.path.join(directory, '7'))
  with pytest.raises(checkpoint_digests.IntegrityError,
                     match=r'^checkpoint step 7 in .* failed its integrity '
                     r'check: state/.*: sha256 mismatch'):
    export.export_checkpoint(str(tmp_path / 'run'), str(tmp_path / 'x'),
                             step=7)
  loaded = train_state.load_init_params(str(tmp_path / 'run'),
                                        _abstract(config, mesh))
  np.testing.assert_array_equal(
      np.asarray(jax.tree.leaves(loaded)[0]),
      np.asarray(jax.tree.leaves(_shifted(state, 3).params)[0]))


def test_release_files_carry_and_check_a_digest(tmp_path, setup, caplog):
  """export writes the .npz digest into the .json; load checks it; a
  garbled .npz is refused in one line; a release without a digest loads
  with one warning; the two shipped releases verify.

  Would catch: a digest that is not written, not checked, or checked
  against the wrong file; the config gaining a field from the digest.
  """
  config, _, state = setup
  _save(str(tmp_path / 'run' / 'checkpoints'), config, state, [3])
  out = export.export_checkpoint(str(tmp_path / 'run'),
                                 str(tmp_path / 'rel' / 'model'))
  with open(out[:-4] + '.json') as f:
    stored = json.load(f)
  digest = stored[checkpoint_digests.RELEASE_DIGEST_KEY]
  assert digest == checkpoint_digests.npz_digest(out)
  loaded_config, _, _ = loading.load_model(out)
  assert loaded_config.to_dict() == config.to_dict()
  assert checkpoint_digests.verify_release(out)
  overwrite_middle(out, size=1024)
  with pytest.raises(checkpoint_digests.IntegrityError) as error:
    loading.load_model(out)
  assert str(error.value) == (f'release file {out}: sha256 mismatch (its '
                              'bytes changed since the export) (digest in '
                              'its .json); re-export it or fetch it again')
  plain = str(tmp_path / 'plain.npz')
  checkpointing.export_npz(state.params, plain)
  caplog.set_level(logging.WARNING)
  for _ in range(2):
    checkpointing.load_npz(plain)
  assert sum('has no digest' in m for m in _warnings(caplog)) == 1
  repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  released = sorted(glob.glob(os.path.join(repo, 'pretrained', '*.npz')))
  assert len(released) >= 2
  for path in released:
    assert checkpoint_digests.verify_release(path), path


@pytest.mark.slow
def test_training_resumes_from_the_newest_verified_step(tmp_path,
                                                        fake_pipeline,
                                                        caplog):
  """The issue's run: steps 2 and 4 saved, 4 KB of step 4's largest array
  file garbled, the same command rerun to 6 steps.

  Would catch: resuming from the garbage (before: 'resumed ... at step 4',
  then training on it); a fallback whose steps 3-4 differ from the first
  run's (not the same state, data position or RNG).
  """
  config = tiny_configs.tiny_config(total_steps=4, checkpoint_every=2)
  workdir = str(tmp_path)
  trainer.train_and_evaluate(config, workdir)
  first = {r['step']: r['loss'] for r in metric_writers.read_jsonl(
      os.path.join(workdir, 'metrics.jsonl')) if 'loss' in r}
  directory = os.path.join(workdir, 'checkpoints')
  overwrite_middle(largest_array_file(os.path.join(directory, '4')))
  os.remove(os.path.join(workdir, 'final_metrics.json'))  # not finished
  caplog.set_level(logging.INFO)
  longer = tiny_configs.tiny_config(total_steps=6, checkpoint_every=2)
  state = trainer.train_and_evaluate(longer, workdir)
  assert int(state.step) == 6 and fake_pipeline['start_steps'] == [0, 2]
  messages = [r.getMessage() for r in caplog.records]
  assert any(f'resumed from {directory} at step 2' in m for m in messages)
  assert any(m.startswith('Using checkpoint step 2 in ') and 'step 4 failed '
             'its integrity check (state/' in m for m in messages), messages
  again = {r['step']: r['loss'] for r in metric_writers.read_jsonl(
      os.path.join(workdir, 'metrics.jsonl')) if 'loss' in r}
  assert sorted(again) == [1, 2, 3, 4, 5, 6]
  for step in (3, 4):
    assert again[step] == pytest.approx(first[step], rel=1e-6), step
