"""Checkpoint round trips across device counts, npz export, preemption flag."""
import os
import signal

import jax
import numpy as np
import pytest

from vgmae_jax.train import checkpointing
from vgmae_jax.train import interruptions
from vgmae_jax.train import sharding
from vgmae_jax.train import train_state

import tiny_configs


def tiny_config(**overrides):
  return tiny_configs.tiny_config(**{'total_steps': 10, **overrides})


@pytest.fixture(scope='module')
def states():
  """{num_devices: (config, mesh, state)} for 1- and 4-device meshes."""
  config = tiny_config()
  out = {}
  for n in (1, 4):
    mesh = sharding.make_mesh(jax.devices()[:n])
    out[n] = (config, mesh, train_state.create_train_state(
        config, jax.random.PRNGKey(3), mesh))
  return out


def _assert_trees_equal(a, b):
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.multidevice
@pytest.mark.parametrize('write_devices,read_devices', [(4, 1), (1, 4)])
def test_restore_on_other_device_count(tmp_path, states, write_devices,
                                      read_devices):
  config, _, state = states[write_devices]
  mesh_r = states[read_devices][1]
  with checkpointing.Checkpointer(str(tmp_path / 'ckpt'), keep=2) as ckpt:
    assert ckpt.save(5, state, config=config, data_position=5)
  with checkpointing.Checkpointer(str(tmp_path / 'ckpt'),
                                  read_only=True) as ckpt:
    assert ckpt.latest_step() == 5
    abstract = train_state.abstract_train_state(config, mesh_r)
    restored, meta = ckpt.restore(abstract)
  assert meta['data']['start_step'] == 5
  assert meta['config']['model']['num_gaussians'] == 8
  assert meta['config']['total_steps'] == config.total_steps
  assert meta['metadata']['num_devices'] == jax.device_count()
  _assert_trees_equal(state, restored)
  for leaf in jax.tree.leaves(restored):
    assert leaf.sharding.mesh.devices.size == read_devices
    assert leaf.sharding.is_fully_replicated


def test_keep_last_n_and_restore_step(tmp_path, states):
  config, mesh, state = states[1]
  with checkpointing.Checkpointer(str(tmp_path), keep=2) as ckpt:
    for step in (1, 2, 3):
      ckpt.save(step, state.replace(step=state.step + step), config=config)
    ckpt.wait_until_finished()
    assert ckpt.all_steps() == [2, 3]
    assert not ckpt.save(3, state)  # already saved
    restored, meta = ckpt.restore(
        train_state.abstract_train_state(config, mesh), 2)
  assert int(restored.step) == 2 and meta['step'] == 2
  # No temporary (non-atomic) leftovers.
  assert sorted(os.listdir(tmp_path)) == ['2', '3']


def test_npz_roundtrip_and_init_from(tmp_path, states):
  config, mesh, state = states[4]
  path = str(tmp_path / 'params.npz')
  checkpointing.export_npz(state.params, path)
  loaded = checkpointing.load_npz(path)
  _assert_trees_equal(state.params, loaded)
  with np.load(path, allow_pickle=False) as data:
    assert any(k.startswith('encoder/') for k in data.files), data.files
  from vgmae_jax.train import train_state  # pylint: disable=g-import-not-at-top
  abstract = train_state.abstract_train_state(config, mesh)
  params = train_state.load_init_params(path, abstract)
  _assert_trees_equal(state.params, params)
  other = tiny_config()
  with other.unlocked():
    other.model.num_gaussians = 4
  with pytest.raises(ValueError, match='init_from'):
    train_state.load_init_params(path, train_state.abstract_train_state(other,
                                                                        mesh))


def test_preemption_watcher_sigterm():
  watcher = interruptions.PreemptionWatcher()
  try:
    assert not watcher.should_stop(1)
    os.kill(os.getpid(), signal.SIGTERM)
    assert watcher.should_stop(2)
  finally:
    watcher.restore_handlers()
  assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL


def test_export_writes_a_release_pair_that_loads_alone(tmp_path, states):
  from vgmae_jax.evals import loading  # pylint: disable=g-import-not-at-top
  from vgmae_jax.tools import export  # pylint: disable=g-import-not-at-top
  config, _, state = states[4]
  with checkpointing.Checkpointer(str(tmp_path / 'run' / 'checkpoints'),
                                  keep=2) as ckpt:
    for step in (3, 7):
      ckpt.save(step, state.replace(params=jax.tree.map(
          lambda x, s=step: x + s, state.params)), config=config)
  out = export.export_checkpoint(str(tmp_path / 'run'),
                                 str(tmp_path / 'rel' / 'model'), step=3)
  assert out == str(tmp_path / 'rel' / 'model.npz')
  assert sorted(os.listdir(tmp_path / 'rel')) == ['model.json', 'model.npz']
  loaded_config, _, params = loading.load_model(out)  # no other argument
  assert loaded_config.to_dict() == config.to_dict()
  _assert_trees_equal(jax.tree.map(lambda x: x + 3, state.params), params)


def test_init_from_a_workdir_reads_params_only(tmp_path, states):
  """A run with another optimiser (the delta head's own rate) starts from a
  workdir's params; another model's workdir is refused naming init_from."""
  config, mesh, state = states[1]
  with checkpointing.Checkpointer(str(tmp_path / 'run' / 'checkpoints'),
                                  keep=1) as ckpt:
    ckpt.save(7, state, config=config)
  other_opt = tiny_config(delta_lr_mult=3.0)
  abstract = train_state.abstract_train_state(other_opt, mesh)
  assert (jax.tree.structure(abstract.opt_state)
          != jax.tree.structure(state.opt_state))
  params = train_state.load_init_params(str(tmp_path / 'run'), abstract)
  _assert_trees_equal(state.params, params)
  other_model = tiny_config()
  with other_model.unlocked():
    other_model.model.num_gaussians = 4
  with pytest.raises(ValueError, match='init_from'):
    train_state.load_init_params(
        str(tmp_path / 'run'),
        train_state.abstract_train_state(other_model, mesh))
