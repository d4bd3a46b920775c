"""Tests for vgmae_jax.tools.paper_tables (the Tables 1-3 script), its config."""
import json
import os
import types

import jax
import jax.numpy as jnp
import pytest

from configs import paper_tables as paper_tables_config
from vgmae_jax import models
from vgmae_jax.evals import loading
from vgmae_jax.tools import table_cells
from vgmae_jax.tools import paper_tables

import tiny_configs


def test_configs_build_and_lock():
  for arg in (None, 'quick'):
    config = paper_tables_config.get_config(arg)
    assert set(config.delta_variants) <= set(paper_tables.DELTAS)
    with pytest.raises(AttributeError):
      config.not_a_field = 1
  full = paper_tables_config.get_config()
  assert tuple(full.frames) == (2, 4, 8, 16)
  assert full.table3_mode == 'finetune'


def test_row_configs_apply_the_switches():
  config = paper_tables_config.get_config()
  pre = paper_tables.pretrain_config(config, model_name='pixel_mae', frames=4,
                                    deltas='color')
  assert pre.model_name == 'pixel_mae' and pre.model.num_frames == 4
  assert (pre.model.delta_mean, pre.model.delta_color) == (False, True)
  assert pre.model.image_size == config.pretrain.image_size
  assert pre.total_steps == config.pretrain.total_steps
  assert not pre.track_eval.enabled
  base = paper_tables.pretrain_config(config)
  assert base.model.num_frames == config.base_frames
  assert base.model.delta_mean and base.model.delta_color
  assert base.model.priors.color_init == 'visible_all'
  # Without colour deltas only frame 0's colour prior applies (the per-frame
  # one raises), and the model builds.
  mean_only = paper_tables.pretrain_config(config, deltas='mean')
  assert not mean_only.model.delta_color
  assert mean_only.model.priors.color_init == 'visible'
  model = models.create_model(mean_only.model_name, mean_only.model)
  m = mean_only.model
  jax.eval_shape(lambda: model.init(
      {'params': jax.random.PRNGKey(0), 'masking': jax.random.PRNGKey(1)},
      jnp.zeros((1, m.num_frames, m.image_size, m.image_size, 3)),
      train=False))
  ro = paper_tables.readout_config(config, pre, mode='finetune',
                                  init_from='/x')
  assert ro.mode == 'finetune' and ro.init_from == '/x'
  assert ro.data.window_start == 'first'
  assert ro.model.to_dict() == pre.model.to_dict()
  assert ro.total_steps == config.readout.total_steps
  assert ro.eval.num_videos == config.eval.num_videos
  # Readout training data and held-out videos show the pretraining's scenes.
  for key in ('synthetic_camera_pan', 'synthetic_texture_scale'):
    assert ro.data[key] == pre.data[key] == ro.eval[key], key
  assert (pre.data.synthetic_camera_pan, pre.data.synthetic_texture_scale) \
      == (True, 0.35)


def test_seed_cells():
  assert table_cells.seed_cells([[7.24, 13.0, 90.0]]) == [
      7.24, 13.0, 90.0]
  cells = table_cells.seed_cells([[7.0, 13.0, 90.0], [8.0, 13.0, 91.0],
                                        [9.0, 13.0, 92.0]])
  assert cells == ['8.0 ± 1.0', '13.0 ± 0.0', '91.0 ± 1.0', '7.0, 8.0, 9.0']
  config = paper_tables_config.get_config()
  assert table_cells.seed_columns(config) == []
  shipped = paper_tables_config.get_config('shipped')
  assert table_cells.seed_columns(shipped) == ['AJ per seed (2 seeds)']
  pre = paper_tables.pretrain_config(config)
  ro = [paper_tables.readout_config(config, pre, mode='frozen', init_from='',
                                   repeat=i) for i in range(2)]
  assert (ro[0].seed, ro[1].seed) == (config.seed, config.seed + 1)
  assert ro[0].data.synthetic_num_train == pre.data.synthetic_num_train
  with config.unlocked():
    config.readout.synthetic_num_train = 64
  assert paper_tables.readout_config(
      config, pre, mode='frozen', init_from='').data.synthetic_num_train == 64


def test_a_stopped_run_stops_the_comparisons(tmp_path, monkeypatch):
  # A preempted pretraining or readout (checkpoint saved, step < total) ends
  # the script with a resume message instead of reading missing metrics.
  config = paper_tables_config.get_config('quick')
  runner = paper_tables.Runner(config, str(tmp_path))
  pre = paper_tables.pretrain_config(config)
  monkeypatch.setattr(paper_tables.trainer, 'train_and_evaluate',
                      lambda c, w: types.SimpleNamespace(step=1))
  with pytest.raises(paper_tables.StoppedError,
                     match=r'pretraining vgmae_f2 stopped at step 1/2; .*'
                           'rerun the same command to resume'):
    runner.pretrain('vgmae_f2', pre)
  monkeypatch.setattr(paper_tables.readout_trainer, 'train_and_evaluate',
                      lambda c, w, examples: (None, {'step': 1,
                                                     'stopped': True}))
  with pytest.raises(paper_tables.StoppedError,
                     match=r'readout random_frozen stopped at step 1/2'):
    runner.readout('control', None, pre, 'frozen')


def test_format_table():
  text = table_cells.format_table({
      'title': 'T', 'columns': ['a', 'AJ'], 'rows': [['x', 12.345], [2, 0.0]]})
  assert text.splitlines() == ['**T**', '', '| a | AJ |', '|---|---|',
                               '| x | 12.3 |', '| 2 | 0.0 |']


@pytest.mark.slow
def test_quick_run_writes_all_tables(tmp_path):
  # The --quick scale with one frame count and one delta variant, so only two
  # encoders are pretrained (Video-GMAE and pixel-MAE).
  config = paper_tables_config.get_config('quick')
  with config.unlocked():
    config.frames = (2,)
    config.delta_variants = ('mean+color',)
  workdir = str(tmp_path)
  results = paper_tables.run_comparisons(config, workdir)
  text = paper_tables.write_tables(workdir, config, results, 'test', 1.0)
  names = [t['name'] for t in results['tables']]
  assert names == ['table1', 'table2', 'table3_deltas', 'table3_frames']
  for title in ('Table 1', 'Table 2', 'Table 3 (left)', 'Table 3 (right)'):
    assert title in text
  tables = {t['name']: t for t in results['tables']}
  assert len(tables['table1']['rows']) == 3          # + random control
  assert [r[0] for r in tables['table2']['rows']] == [
      'Video-GMAE zero-shot', 'Video-GMAE frozen', 'Video-GMAE finetune',
      'zero-motion floor']
  for row in tables['table2']['rows']:
    assert all(0.0 <= v <= 100.0 for v in row[1:])
  assert tables['table3_frames']['columns'] == [
      'frames F', 'Stride = F', 'zero motion', 'Stride = 2', 'zero motion']
  (row,) = tables['table3_frames']['rows']
  assert row[0] == 2 and all(0.0 <= v <= 100.0 for v in row[1:])
  # F = 2 with 'Stride = 2' scores the same frames as 'Stride = F'.
  assert row[1:3] == row[3:5]
  assert os.path.exists(os.path.join(workdir, 'tables.md'))
  with open(os.path.join(workdir, 'tables.json')) as f:
    saved = json.load(f)
  assert [t['name'] for t in saved['tables']] == names
  assert os.path.isdir(os.path.join(workdir, 'pretrain', 'vgmae_f2'))
  assert os.path.exists(os.path.join(workdir, 'readout', 'vgmae_f2_finetune',
                                     'final_metrics.json'))


def test_checkpoint_configs_use_the_recorded_budget():
  config = paper_tables_config.get_config('shipped')
  assert config.base_checkpoint == 'pretrained/tiny_2frame.npz'
  assert config.tables == '1,2' and config.readout.total_steps == 5000
  gmae = paper_tables.checkpoint_pretrain_config(config)
  pix = paper_tables.checkpoint_pretrain_config(config, model_name='pixel_mae')
  # The shipped run's recorded config (pretrained/tiny_2frame.json).
  recorded = loading.read_sidecar(os.path.join(
      os.path.dirname(__file__), '..', 'pretrained', 'tiny_2frame.npz'))
  assert gmae.model_name == 'vgmae' and gmae.total_steps == 0
  assert gmae.init_from.endswith('tiny_2frame.npz')
  assert os.path.isfile(gmae.init_from)
  assert pix.model_name == 'pixel_mae' and pix.init_from == ''
  for key in ('total_steps', 'batch_size', 'lr', 'warmup_steps'):
    assert pix[key] == recorded[key], key
  # Fields added since the run hold the value it was trained with.
  stored = loading.read_stored_config(recorded).model.to_dict()
  assert pix.model.to_dict() == gmae.model.to_dict() == stored
  assert pix.data.frame_stride == 3 and pix.data.synthetic_num_train == 1024
  assert not pix.track_eval.enabled and not gmae.track_eval.enabled
  text = paper_tables.describe_scale(config, pix)
  assert 'pretrained/tiny_2frame.npz' in text and '25000 steps' in text
  assert '2-frame windows at frame stride 3' in text
  # The readouts see the checkpoint's scenes and its encoder config.
  ro = paper_tables.readout_config(config, gmae, mode='frozen',
                                  init_from=gmae.init_from)
  assert ro.model.num_frames == 2 and not ro.model.delta_color
  assert ro.data.synthetic_num_train == 1024
  assert ro.data.window_start == 'random'
  with config.unlocked():
    config.base_checkpoint = 'no/such/file.npz'
  with pytest.raises(FileNotFoundError,
                     match="config.base_checkpoint: no checkpoint at "
                           "'no/such/file.npz'"):
    paper_tables.checkpoint_pretrain_config(config)


def _write_checkpoint(tmp_path, config):
  """A quick-scale Video-GMAE .npz + .json (random params, 2 frames)."""
  from vgmae_jax.train import checkpointing  # pylint: disable=g-import-not-at-top
  pre = paper_tables.pretrain_config(config, frames=2)
  m = pre.model
  model = models.create_model('vgmae', m)
  params = tiny_configs.init_params(
      model, {'params': jax.random.PRNGKey(3), 'masking': jax.random.PRNGKey(4)},
      jnp.zeros((1, 2, m.image_size, m.image_size, 3)), train=False)['params']
  path = str(tmp_path / 'ckpt.npz')
  checkpointing.export_npz(params, path)
  with open(path[:-4] + '.json', 'w') as f:
    json.dump(pre.to_dict(), f)
  return path, params


@pytest.mark.slow
def test_quick_run_on_a_checkpoint(tmp_path):
  config = paper_tables_config.get_config('quick')
  path, params = _write_checkpoint(tmp_path, config)
  with config.unlocked():
    config.base_checkpoint = path
    config.base_frames = 4        # ignored: the checkpoint's window counts
    config.tables = '1,2'
    config.random_encoder_row = False
    config.readout_repeats = 2
    config.readout.synthetic_num_train = 4
  workdir = str(tmp_path / 'cmp')
  results = paper_tables.run_comparisons(config, workdir)
  tables = {t['name']: t for t in results['tables']}
  assert [r[0] for r in tables['table1']['rows']] == [
      'pixel-MAE (MAE-ST style)', 'Video-GMAE (ckpt.npz)']
  # Two readout seeds per row: 'mean ± sd' cells and both seeds' AJ.
  assert tables['table1']['columns'][4] == 'AJ per seed (2 seeds)'
  for row in tables['table1']['rows'] + tables['table2']['rows'][1:3]:
    assert all(' ± ' in cell for cell in row[1:4]), row
    per_seed = [float(v) for v in row[4].split(', ')]
    assert len(per_seed) == 2
    assert abs(float(row[1].split(' ± ')[0]) - sum(per_seed) / 2) < 0.051
  for key, seed in (('vgmae_checkpoint_frozen', 0),
                    ('vgmae_checkpoint_frozen_s1', 1),
                    ('vgmae_checkpoint_finetune_s1', 1)):
    with open(os.path.join(workdir, 'readout', key,
                           'final_metrics.json')) as f:
      assert json.load(f)['seed'] == seed, key
    with open(os.path.join(workdir, 'readout', key, 'config.json')) as f:
      assert json.load(f)['data']['synthetic_num_train'] == 4, key
  # The checkpoint is read out as it is (an evaluation-only run scores its
  # PSNR); the pixel-MAE baseline is pretrained with the recorded steps.
  assert 'dB (floor' in tables['table1']['rows'][1][-1]
  with open(os.path.join(workdir, 'pretrain', 'vgmae_checkpoint',
                         'final_metrics.json')) as f:
    assert json.load(f)['step'] == 0
  with open(os.path.join(workdir, 'pretrain', 'pixel_mae_f2_ckpt_budget',
                         'final_metrics.json')) as f:
    assert json.load(f)['step'] == config.pretrain.total_steps
  with open(os.path.join(workdir, 'readout', 'vgmae_checkpoint_frozen',
                         'final_metrics.json')) as f:
    assert json.load(f)['init_from'] == path
  assert [r[0] for r in tables['table2']['rows']][0] == 'Video-GMAE zero-shot'
  assert 'the checkpoint ' + path in results['scale']
