"""The notebooks: stored without outputs, Colab-ready, and run top to bottom.

Execution uses nbclient with the `python3` kernel of the interpreter running
pytest (jupyter_client starts `sys.executable -m ipykernel_launcher`), the
repository root as working directory and on PYTHONPATH, one CPU device (as in
Colab) and `VGMAE_NOTEBOOK_FAST=1` (tiny settings read by each notebook's
settings cell). zero_shot_tracking loads an `.npz` written here (the
checkpoint path, `evals.loading.load_model`), tapvid_eval runs its default, the
shipped checkpoint, on held-out videos like its training data, and
reconstruction trains two steps through `trainer.train_and_evaluate`.
"""
import os
import pathlib
import re

import nbformat
import numpy as np
import pytest

import tiny_configs

ROOT = pathlib.Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = ROOT / 'notebooks'
NOTEBOOKS = sorted(p.stem for p in NOTEBOOK_DIR.glob('*.ipynb'))
EXPECTED = ('reconstruction', 'tapvid_eval', 'zero_shot_tracking')
COLAB = ('https://colab.research.google.com/github/vgmae-jax/vgmae_jax/blob/'
         'main/notebooks/{}.ipynb')
INSTALL = 'vgmae_jax[colab,train,photos] @ git+https://github.com/vgmae-jax/vgmae_jax'


def _read(name):
  return nbformat.read(NOTEBOOK_DIR / f'{name}.ipynb', as_version=4)


def test_expected_notebooks_exist():
  assert set(EXPECTED) <= set(NOTEBOOKS), NOTEBOOKS


@pytest.mark.parametrize('name', NOTEBOOKS)
def test_no_stored_outputs(name):
  nb = _read(name)
  nbformat.validate(nb)
  for i, cell in enumerate(nb.cells):
    if cell.cell_type == 'code':
      assert cell.outputs == [], f'{name} cell {i} has stored outputs'
      assert cell.execution_count is None, f'{name} cell {i} execution_count'


@pytest.mark.parametrize('name', NOTEBOOKS)
def test_colab_ready(name):
  nb = _read(name)
  first = nb.cells[0]
  assert first.cell_type == 'markdown'
  assert COLAB.format(name) in first.source, 'Open-in-Colab badge'
  code = [c for c in nb.cells if c.cell_type == 'code']
  installs = [c for c in code if 'pip' in c.source]
  assert len(installs) == 1 and INSTALL in installs[0].source
  assert 'import vgmae_jax' in installs[0].source  # Skipped when installed.
  for cell in code:
    assert cell.source.lstrip().startswith('# @title'), cell.source[:60]
    # Library imports only: no model code in notebooks.
    assert not re.search(r'^\s*class\s', cell.source, re.M), cell.source[:60]
    assert 'nn.Module' not in cell.source and 'flax.linen' not in cell.source


@pytest.fixture(scope='module')
def npz_checkpoint(tmp_path_factory):
  """Untrained tiny-model params as `.npz` plus its `.json` config sidecar."""
  import jax  # pylint: disable=g-import-not-at-top
  from configs import pretrain  # pylint: disable=g-import-not-at-top
  from vgmae_jax.train import checkpointing  # pylint: disable=g-import-not-at-top
  from vgmae_jax.train import sharding  # pylint: disable=g-import-not-at-top
  from vgmae_jax.train import train_state  # pylint: disable=g-import-not-at-top
  config = pretrain.get_config('tiny')
  state = train_state.create_train_state(config, jax.random.PRNGKey(0),
                                         sharding.make_mesh())
  path = str(tmp_path_factory.mktemp('ckpt') / 'tiny_init.npz')
  checkpointing.export_npz(state.params, path)
  with open(path[:-len('.npz')] + '.json', 'w') as f:
    f.write(config.to_json())
  return path


def _execute(name, monkeypatch, env):
  from nbclient import NotebookClient  # pylint: disable=g-import-not-at-top
  # One device, as in Colab.
  monkeypatch.setenv('XLA_FLAGS', tiny_configs.one_device_xla_flags())
  monkeypatch.setenv('JAX_PLATFORMS', 'cpu')
  monkeypatch.setenv('VGMAE_NOTEBOOK_FAST', '1')
  monkeypatch.setenv('TF_CPP_MIN_LOG_LEVEL', '3')
  monkeypatch.setenv('PYTHONPATH', os.pathsep.join(
      [str(ROOT)] + [p for p in [os.environ.get('PYTHONPATH')] if p]))
  for key, value in env.items():
    monkeypatch.setenv(key, value)
  nb = _read(name)
  client = NotebookClient(nb, kernel_name='python3', timeout=600,
                          resources={'metadata': {'path': str(ROOT)}})
  client.execute()
  return nb


def _number(text, pattern):
  """The group(s) of `pattern`'s one match in `text` (fails if absent)."""
  found = re.findall(pattern, text)
  assert len(found) == 1, (pattern, text)
  return found[0]


def _outputs(nb, output_type):
  return [o for c in nb.cells if c.cell_type == 'code' for o in c.outputs
          if o.output_type == output_type]


@pytest.mark.slow
def test_zero_shot_tracking_runs(monkeypatch, npz_checkpoint, tmp_path):
  nb = _execute('zero_shot_tracking', monkeypatch, {
      'VGMAE_NOTEBOOK_CHECKPOINT': npz_checkpoint,
      'VGMAE_NOTEBOOK_OUTPUT_DIR': str(tmp_path)})
  text = ''.join(o.get('text', '') for o in _outputs(nb, 'stream'))
  assert f'Loaded params from {npz_checkpoint}' in text
  assert sorted(os.listdir(tmp_path)) == ['tracks.gif', 'tracks.mp4',
                                          'tracks_strip.png']
  assert len(_outputs(nb, 'display_data')) >= 4  # Videos and images.
  # The untrained tiny model's delta head starts at zero, so its Gaussians
  # are static: the rendered flow is exactly zero and every anchor keeps its
  # mass, so every point-frame stays visible. A flow render of the wrong
  # displacements, or a broken visibility test, changes these.
  assert 'largest rendered displacement: 0.00 px per frame' in text
  assert 'visible: 100% of point-frames' in text
  error = float(_number(text, r'mean distance to ground truth on visible '
                              r'frames: ([\d.]+) px'))
  assert 0.1 < error < 10, error  # static tracks on a panning clip


@pytest.mark.slow
def test_tapvid_eval_runs(monkeypatch):
  nb = _execute('tapvid_eval', monkeypatch, {})
  text = ''.join(o.get('text', '') for o in _outputs(nb, 'stream'))
  # The shipped checkpoint, scored on held-out photo videos with its own
  # blend (checkpoint_info.default_beta).
  assert 'Trained on real-photo videos' in text
  assert 'held-out photos videos' in text and 'beta=0' in text
  assert 'average_jaccard' in text and 'zero_motion' in text
  assert len(_outputs(nb, 'display_data')) >= 2  # Best and worst videos.
  # Dataset means (percent): zero motion on these videos depends only on the
  # data and the metric (a change in either moves it; the videos follow the
  # shipped checkpoint's training data, checkpoint_info.held_out_video); the
  # shipped model beats it by a wide margin (about 32 vs 11 AJ on these 2
  # videos).
  shot, still = (float(v) for v in _number(
      text, r'\naverage_jaccard\s+([\d.]+)\s+([\d.]+)'))
  assert still == pytest.approx(10.75, abs=0.015), still
  assert shot > still + 3, (shot, still)
  # Each tracker's dataset mean is the mean of its per-video rows.
  rows = re.findall(r'\n(photos_\d+)\s+(zero_shot|zero_motion)\s+\d+\s+'
                    r'([\d.]+)', text)
  for tracker, mean in (('zero_shot', shot), ('zero_motion', still)):
    values = [float(aj) for _, t, aj in rows if t == tracker]
    assert len(values) >= 2
    assert np.mean(values) == pytest.approx(mean, abs=0.06), tracker


@pytest.mark.slow
def test_reconstruction_runs(monkeypatch):
  nb = _execute('reconstruction', monkeypatch,
                {'VGMAE_NOTEBOOK_CHECKPOINT': ''})  # '' = train here
  text = ''.join(o.get('text', '') for o in _outputs(nb, 'stream'))
  assert len(_outputs(nb, 'display_data')) >= 4
  # The held-out eval after the two steps: the data-initialised model
  # renders above the mean-colour floor (about +1.5 dB), masked and
  # unmasked, and the printed margin is the difference of the two figures.
  # A broken render, colour init or floor changes these.
  psnr, floor, margin, unmasked, unmasked_margin = (
      float(v) for v in _number(
          text, r'reconstruction PSNR ([\d.]+) dB vs mean-colour floor '
                r'([\d.]+) dB \(\+([\d.]+) dB\); unmasked ([\d.]+) dB '
                r'\(\+([\d.]+) dB\)'))
  assert psnr - floor == pytest.approx(margin, abs=0.011)
  assert unmasked - floor == pytest.approx(unmasked_margin, abs=0.011)
  assert margin > 0.5 and unmasked_margin > 0.5, text
  assert 10 < floor < 30, floor
  shown = float(_number(text, r'mask ratio [\d.]+: PSNR ([\d.]+) dB'))
  assert 12 < shown < 40, shown  # the pictures' clip (a black render: ~6)
