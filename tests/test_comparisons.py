"""Tests for vgmae_jax.comparisons (the Tables 1-3 script) and its config."""
import json
import os

import jax
import jax.numpy as jnp
import pytest

from configs import comparisons as comparisons_config
from vgmae_jax import comparisons
from vgmae_jax import models


def test_configs_build_and_lock():
  for arg in (None, 'quick'):
    config = comparisons_config.get_config(arg)
    assert set(config.delta_variants) <= set(comparisons.DELTAS)
    with pytest.raises(AttributeError):
      config.not_a_field = 1
  full = comparisons_config.get_config()
  assert tuple(full.frames) == (2, 4, 8, 16)
  assert full.table3_mode == 'finetune'


def test_row_configs_apply_the_switches():
  config = comparisons_config.get_config()
  pre = comparisons.pretrain_config(config, model_name='pixel_mae', frames=4,
                                    deltas='color')
  assert pre.model_name == 'pixel_mae' and pre.model.num_frames == 4
  assert (pre.model.delta_mean, pre.model.delta_color) == (False, True)
  assert pre.model.image_size == config.pretrain.image_size
  assert pre.total_steps == config.pretrain.total_steps
  assert not pre.track_eval.enabled
  base = comparisons.pretrain_config(config)
  assert base.model.num_frames == config.base_frames
  assert base.model.delta_mean and base.model.delta_color
  assert base.model.color_init == 'visible_all'
  # Without colour deltas only frame 0's colour prior applies (the per-frame
  # one raises), and the model builds.
  mean_only = comparisons.pretrain_config(config, deltas='mean')
  assert not mean_only.model.delta_color
  assert mean_only.model.color_init == 'visible'
  model = models.create_model(mean_only.model_name, mean_only.model)
  m = mean_only.model
  model.init({'params': jax.random.PRNGKey(0), 'masking': jax.random.PRNGKey(1)},
             jnp.zeros((1, m.num_frames, m.image_size, m.image_size, 3)),
             train=False)
  ro = comparisons.readout_config(config, pre, mode='finetune',
                                  init_from='/x')
  assert ro.mode == 'finetune' and ro.init_from == '/x'
  assert ro.model.to_dict() == pre.model.to_dict()
  assert ro.total_steps == config.readout.total_steps
  assert ro.eval.num_videos == config.eval.num_videos
  # Readout training data and held-out videos show the pretraining's scenes.
  for key in ('synthetic_camera_pan', 'synthetic_texture_scale'):
    assert ro.data[key] == pre.data[key] == ro.eval[key], key
  assert (pre.data.synthetic_camera_pan, pre.data.synthetic_texture_scale) \
      == (True, 0.35)


def test_format_table():
  text = comparisons.format_table({
      'title': 'T', 'columns': ['a', 'AJ'], 'rows': [['x', 12.345], [2, 0.0]]})
  assert text.splitlines() == ['**T**', '', '| a | AJ |', '|---|---|',
                               '| x | 12.3 |', '| 2 | 0.0 |']


@pytest.mark.slow
def test_quick_run_writes_all_tables(tmp_path):
  # The --quick scale with one frame count and one delta variant, so only two
  # encoders are pretrained (Video-GMAE and pixel-MAE).
  config = comparisons_config.get_config('quick')
  with config.unlocked():
    config.frames = (2,)
    config.delta_variants = ('mean+color',)
  workdir = str(tmp_path)
  results = comparisons.run_comparisons(config, workdir)
  text = comparisons.write_tables(workdir, config, results, 'test', 1.0)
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
