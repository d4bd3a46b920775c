"""Tests for vgmae_jax.tools.convert_authors (and torch_checkpoint).

Checkpoint files in the authors' format are written by `authors_ckpt` (zip
+ protocol-2 pickle + raw storages, Lightning's layout, the authors' key
names), at a reduced size ('micro' widths, 32x32 frames, 2 frames, 4
Gaussians) for the value round trips and at the released sizes for the
key/shape table (no weights materialised there). No torch needed.
"""
import os
import re

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

import authors_ckpt
from configs import pretrain
from configs import readout as readout_configs
from vgmae_jax import safe_pickle
from vgmae_jax import torch_checkpoint
from vgmae_jax.evals import checkpoint_info
from vgmae_jax.evals import loading
from vgmae_jax.readout import predict as readout_predict
from vgmae_jax.tools import authors_keys
from vgmae_jax.tools import convert_authors
from vgmae_jax.train import checkpointing
from vgmae_jax.train import train_state

MICRO = dict(dim=32, depth=1, dec=32, dec_depth=1, patch=8, grid=4, frames=2,
             gaussians=4)
HPARAMS = {'model_name': 'mae_vit_base_patch16', 'seq_length': 2,
           'vocab_size': 4, 'training_type': 'random-frames-attn-interpolate',
           'random_frames': False, 'rgb_deltas': False,
           'upsample_gaussians': [], 'scale_vocab': 1.0,
           'finetune_params': {'freeze_encoder': False}}


def micro_zeroshot_config(gaussians: int = 4) -> ml_collections.ConfigDict:
  config = pretrain.get_config('authors_base')
  with config.unlocked():
    config.model.update(variant='micro', image_size=32, patch_size=8,
                        num_frames=2, num_gaussians=gaussians, remat='none',
                        scan_layers='none')
  return config


def micro_finetune_config() -> ml_collections.ConfigDict:
  config = readout_configs.get_config('authors_large')
  with config.unlocked():
    config.model.update(variant='micro', image_size=32, patch_size=8,
                        num_frames=2, remat='none', scan_layers='none')
    config.readout.update(num_heads=2, fourier_dim=8, query_hidden=16)
  return config


def write_zeroshot(tmp_path, name='zs.ckpt', *, ema_shift=None,
                   ema_as_list=False, edit=None, probes=True, gaussians=4):
  state = authors_ckpt.random_state(
      authors_ckpt.zeroshot_keys(**{**MICRO, 'gaussians': gaussians}),
      probes=authors_ckpt.probe_keys(32, 1) if probes else ())
  if edit:
    edit(state)
  path = str(tmp_path / name)
  authors_ckpt.write(path, authors_ckpt.lightning_checkpoint(
      state, ema_shift=ema_shift, hparams=HPARAMS, ema_as_list=ema_as_list))
  return path, state


def torch_layout(params: dict, dim: int, dec: int) -> dict[str, np.ndarray]:
  """The authors' tensors rebuilt from converted params (this test's own
  inverse of every layout change)."""
  flat = {k: np.asarray(v) for k, v in _flatten(params).items()}

  def attn(p, d):
    qkv = np.concatenate([flat[f'{p}/{n}/kernel'].reshape(d, d).T
                          for n in ('query', 'key', 'value')])
    qkv_b = np.concatenate([flat[f'{p}/{n}/bias'].reshape(d)
                            for n in ('query', 'key', 'value')])
    return qkv, qkv_b, flat[f'{p}/out/kernel'].reshape(d, d).T

  out = {}

  def block(key, path, d):
    qkv, qkv_b, proj = attn(f'{path}/attn', d)
    out.update({
        f'{key}.norm1.weight': flat[f'{path}/norm1/scale'],
        f'{key}.norm1.bias': flat[f'{path}/norm1/bias'],
        f'{key}.attn.qkv.weight': qkv, f'{key}.attn.qkv.bias': qkv_b,
        f'{key}.attn.proj.weight': proj,
        f'{key}.attn.proj.bias': flat[f'{path}/attn/out/bias'],
        f'{key}.norm2.weight': flat[f'{path}/norm2/scale'],
        f'{key}.norm2.bias': flat[f'{path}/norm2/bias'],
        f'{key}.mlp.fc1.weight': flat[f'{path}/mlp/fc1/kernel'].T,
        f'{key}.mlp.fc1.bias': flat[f'{path}/mlp/fc1/bias'],
        f'{key}.mlp.fc2.weight': flat[f'{path}/mlp/fc2/kernel'].T,
        f'{key}.mlp.fc2.bias': flat[f'{path}/mlp/fc2/bias']})

  e, t = 'encoder.', 'encoder/position_tables/'
  out[e + 'patch_embed.proj.weight'] = flat[
      'encoder/patch_embed/kernel'].transpose(3, 2, 0, 1)
  out[e + 'patch_embed.proj.bias'] = flat['encoder/patch_embed/bias']
  out[e + 'cls_token'] = flat[t + 'cls_token'][None, None]
  out[e + 'pos_embed'] = flat[t + 'pos_embed'][None]
  out[e + 'pos_embed_t'] = flat[t + 'pos_embed_t'][None]
  block(e + 'blocks.0', 'encoder/transformer/block00', dim)
  out[e + 'norm.weight'] = flat['encoder/transformer/norm/scale']
  out[e + 'norm.bias'] = flat['encoder/transformer/norm/bias']
  if 'decoder_embed/kernel' in flat:
    out[e + 'decoder_embed.weight'] = flat['decoder_embed/kernel'].T
    out[e + 'decoder_embed.bias'] = flat['decoder_embed/bias']
    out[e + 'mask_token'] = flat['mask_token'][None, None]
    out[e + 'decoder_pos_embed_gaussian'] = flat['query_embed'][None]
    block(e + 'decoder_blocks.0', 'decoder/block00', dec)
    out[e + 'decoder_norm.weight'] = flat['decoder/norm/scale']
    out[e + 'decoder_norm.bias'] = flat['decoder/norm/bias']
    out[e + 'linear_gaussian.weight'] = flat['gaussian_head/kernel'].T
  return out


def _flatten(tree, prefix=''):
  out = {}
  for k, v in tree.items():
    path = f'{prefix}/{k}' if prefix else k
    out.update(_flatten(v, path) if isinstance(v, dict) else {path: v})
  return out


def test_reader_reads_the_lightning_layout(tmp_path):
  """Tensors, the state_dict's OrderedDict and _metadata, the EMA tuple and
  the DictConfig hyper-parameters come back (a wrong stride or byte order,
  or a refused omegaconf record, fails here)."""
  path, state = write_zeroshot(tmp_path, ema_shift=5.0)
  with torch_checkpoint.open_checkpoint(path) as ck:
    root = ck.root
    sd = root['state_dict']
    assert list(sd) == list(state)
    assert sd._metadata == {'': {'version': 1}}
    for key in ('encoder.patch_embed.proj.weight', 'encoder.pos_embed',
                'linear_layer.0.0.num_batches_tracked'):
      np.testing.assert_array_equal(ck.array(sd[key]), state[key])
    ema = root['optimizer_states'][0]['ema']
    assert isinstance(ema, tuple) and len(ema) == len(
        authors_ckpt.ema_order(state))
    cfg = torch_checkpoint.plain_config(root['hyper_parameters']['cfg'])
  assert cfg == HPARAMS


def test_zeroshot_values_round_trip(tmp_path):
  """Every tensor comes back exactly through the inverse of each layout
  change (transposes, fused qkv, patch kernel, tables, the shared head);
  every key is consumed once and every parameter filled."""
  path, state = write_zeroshot(tmp_path)
  out = str(tmp_path / 'zs.npz')
  summary = convert_authors.convert_file(path, out, weights='state_dict',
                                         config=micro_zeroshot_config())
  params = checkpointing.load_npz(out)
  back = torch_layout(params, 32, 32)
  model_keys = [k for k in state if k.startswith('encoder.')]
  assert sorted(back) == sorted(set(model_keys) - {
      'encoder.decoder_pos_embed'})
  for key, value in back.items():
    np.testing.assert_array_equal(value, state[key], err_msg=key)
  delta = np.asarray(params['delta_head']['kernel'])
  np.testing.assert_array_equal(
      delta, state['encoder.linear_gaussian.weight'].T[:, [0, 1, 2, 10, 11,
                                                          12]])
  counts = summary['counts']
  assert counts == {'converted': len(back), 'unused': 1,
                    'skipped': len(state) - len(model_keys)}
  config, model, loaded = loading.load_model(out)
  init = jax.eval_shape(lambda: model.init(
      {'params': jax.random.key(0)}, jnp.zeros((1, 2, 32, 32, 3)),
      train=False)['params'])
  assert jax.tree.map(np.shape, loaded) == jax.tree.map(np.shape, init)
  assert config.source_weights.startswith('zs.ckpt, ')


def test_ema_from_the_optimizer_state(tmp_path):
  """The EMA tuple (live + 1000 here) is mapped to the names by the
  optimizer's group order; frozen tables and buffers keep state_dict's."""
  path, state = write_zeroshot(tmp_path, ema_shift=1000.0)
  out = str(tmp_path / 'ema.npz')
  summary = convert_authors.convert_file(path, out,
                                         config=micro_zeroshot_config())
  assert summary['weights'].startswith(
      "EMA weights from optimizer_states[0]['ema']")
  back = torch_layout(checkpointing.load_npz(out), 32, 32)
  for key, value in back.items():
    shift = 0.0 if key in authors_ckpt.FROZEN else 1000.0
    np.testing.assert_allclose(value, state[key] + shift, atol=1e-3,
                               err_msg=key)


def test_ema_list_means_a_separate_ema_file(tmp_path):
  """An EMA *list* is what NeMo writes into its separate EMA file (live
  weights there): the state_dict is then the EMA copy and is kept."""
  path, state = write_zeroshot(tmp_path, ema_shift=1000.0, ema_as_list=True)
  out = str(tmp_path / 'list.npz')
  summary = convert_authors.convert_file(path, out,
                                         config=micro_zeroshot_config())
  assert 'separate EMA checkpoint' in summary['weights']
  back = torch_layout(checkpointing.load_npz(out), 32, 32)
  np.testing.assert_array_equal(back['encoder.norm.weight'],
                                state['encoder.norm.weight'])


def test_no_ema_and_weights_flags(tmp_path):
  path, _ = write_zeroshot(tmp_path)
  out = str(tmp_path / 'x.npz')
  summary = convert_authors.convert_file(path, out,
                                         config=micro_zeroshot_config())
  assert summary['weights'] == 'live weights (the file holds no EMA copy)'
  with pytest.raises(ValueError, match=r"--weights=ema, but the file holds "
                     r"no EMA copy"):
    convert_authors.convert_file(path, out, weights='ema',
                                 config=micro_zeroshot_config())


def _refusal(tmp_path, edit):
  path, _ = write_zeroshot(tmp_path, edit=edit)
  with pytest.raises(ValueError) as err:
    convert_authors.convert_file(path, str(tmp_path / 'r.npz'),
                                 config=micro_zeroshot_config())
  message = str(err.value)
  assert '\n' not in message
  return message


def test_refuses_unknown_missing_shape_dtype(tmp_path):
  """One line naming the key for each fault."""
  def unknown(s):
    s['encoder.frame_pos_embed'] = np.zeros((1, 2, 32), np.float32)

  def missing(s):
    del s['encoder.decoder_norm.bias']

  def shape(s):
    s['encoder.blocks.0.attn.qkv.weight'] = np.zeros((96, 31), np.float32)

  def dtype(s):
    s['encoder.mask_token'] = np.zeros((1, 1, 32), np.int64)

  assert re.fullmatch(r".*zs\.ckpt: unknown key 'encoder\.frame_pos_embed': "
                      r'not part of the model .*', _refusal(tmp_path, unknown))
  assert re.fullmatch(r".*zs\.ckpt: missing key 'encoder\.decoder_norm\."
                      r"bias' \(1 missing in all\)", _refusal(tmp_path,
                                                              missing))
  assert re.fullmatch(r".*: key 'encoder\.blocks\.0\.attn\.qkv\.weight' has "
                      r'shape \(96, 31\), expected \(96, 32\)',
                      _refusal(tmp_path, shape))
  assert re.fullmatch(r".*: key 'encoder\.mask_token' has dtype int64, "
                      r'expected a float tensor', _refusal(tmp_path, dtype))


def test_refuses_code_in_the_pickle(tmp_path):
  """A data.pkl naming os.system is refused before anything runs."""
  path = str(tmp_path / 'evil.ckpt')
  marker = tmp_path / 'ran'
  authors_ckpt.write(path, None, raw_pickle=authors_ckpt.malicious_pickle(
      f'touch {marker}'))
  with pytest.raises(safe_pickle.RefusedPickle) as err:
    convert_authors.convert_file(path, str(tmp_path / 'e.npz'))
  assert str(err.value) == (
      f'{path}: refused to load: the pickle names os.system, which is not '
      'among the types this format holds (nothing from the file was run)')
  assert not marker.exists()


def test_finetune_round_trip_and_readout_runs(tmp_path):
  """The finetuned layout: the fused cross-attention projection, the
  Fourier -> 512 -> D query path, the per-token embedding; the converted
  file loads as a readout and tracks."""
  keys = authors_ckpt.finetune_keys(dim=32, depth=1, patch=8, grid=4,
                                    frames=2, dec=32, fourier=8, hidden=16)
  state = authors_ckpt.random_state(keys, probes=authors_ckpt.probe_keys(32, 1))
  path = str(tmp_path / 'ft.ckpt')
  authors_ckpt.write(path, authors_ckpt.lightning_checkpoint(
      state, hparams=HPARAMS))
  out = str(tmp_path / 'ft.npz')
  summary = convert_authors.convert_file(path, out,
                                         config=micro_finetune_config())
  assert summary['kind'] == 'finetune'
  p = _flatten(checkpointing.load_npz(out))
  back = torch_layout(checkpointing.load_npz(out), 32, 32)
  for key, value in back.items():
    np.testing.assert_array_equal(value, state[key], err_msg=key)
  r, ro = 'encoder.readout.', 'readout/'
  w = state[r + 'cross_attn.in_proj_weight']
  np.testing.assert_array_equal(
      p[ro + 'cross_attention/value/kernel'].reshape(32, 32).T, w[64:])
  np.testing.assert_array_equal(p[ro + 'query_hidden/kernel'].T,
                                state[r + 'fourier_embedding.weight'])
  np.testing.assert_array_equal(p[ro + 'token_pos_embed'],
                                state[r + 'enc_temporal_embed'][0])
  np.testing.assert_array_equal(p[ro + 'head/kernel'].T,
                                state[r + 'output_proj.weight'])
  _, model, params = readout_predict.load_readout(out)
  clip = np.random.default_rng(0).random((2, 32, 32, 3)).astype(np.float32)
  tracks, occluded = readout_predict.predict_window(
      model, params, clip, np.asarray([[0, 10.5, 20.5]], np.float32))
  assert tracks.shape == (1, 2, 2) and occluded.shape == (1, 2)
  assert np.isfinite(tracks).all()


def test_released_size_tables_cover_the_models():
  """At the released sizes: the converter's keys and shapes are the
  authors' (this file's independent list), and the rules fill every
  parameter of authors_base / authors_large once with its shape."""
  base = pretrain.get_config('authors_base')
  cases = [
      (authors_keys.zeroshot_table(base.model), authors_ckpt.zeroshot_keys(
          dim=768, depth=12, dec=512, dec_depth=8, patch=16, grid=14,
          frames=16, gaussians=256), base, 'zeroshot'),
  ]
  large = readout_configs.get_config('authors_large')
  cases.append((authors_keys.finetune_table(large), authors_ckpt.finetune_keys(
      dim=1024, depth=24, patch=16, grid=14, frames=16), large, 'finetune'))
  for table, keys, config, kind in cases:
    expected = dict(keys)
    del expected['encoder.decoder_pos_embed']
    assert {k: r.shape for k, r in table.items()} == expected
    abstract = convert_authors._abstract(kind, config)  # pylint: disable=protected-access
    want = {k: tuple(v.shape) for k, v in _flatten(
        jax.tree.map(lambda x: x, abstract)).items()}
    got = {}
    for key, rule in table.items():
      zeros = np.broadcast_to(np.float32(0), rule.shape)
      for path, value in rule.convert(zeros).items():
        assert path not in got, path
        got[path] = value.shape
    assert got == want


def test_frozen_tables_get_no_weight_decay():
  params = {'encoder': {'position_tables': {
      'pos_embed': jnp.zeros((5, 4)), 'pos_embed_t': jnp.zeros((2, 4)),
      'cls_token': jnp.zeros(4)}, 'patch_embed': {'kernel': jnp.zeros((2,
                                                                       2))}}}
  mask = train_state.weight_decay_mask(params)
  assert mask['encoder']['position_tables'] == {
      'pos_embed': False, 'pos_embed_t': False, 'cls_token': False}
  assert mask['encoder']['patch_embed']['kernel']


def test_stored_configs_get_the_new_fields():
  """Release .json files written before the authors' switches still load,
  with today's defaults (the paper's behaviour)."""
  stored = pretrain.get_config('authors_base').to_dict()
  for name in ('encoder_positions', 'token_shuffle_seed', 'rotation_head',
               'causal_decoder', 'color_delta_form'):
    del stored['model'][name]
  config = loading.read_stored_config(stored)
  assert (config.model.encoder_positions, config.model.token_shuffle_seed,
          config.model.rotation_head, config.model.causal_decoder,
          config.model.color_delta_form) == (
              'sincos', -1, 'normalize', False, 'authors')
  stored = readout_configs.get_config('authors_large').to_dict()
  for name in ('fourier_form', 'query_time', 'query_hidden', 'token_embed',
               'norm_eps', 'mlp_residual'):
    del stored['readout'][name]
  del stored['model']['encoder_positions']
  config = loading.read_stored_readout_config(stored)
  assert config.readout.fourier_form == 'gaussian'
  assert config.readout.mlp_residual and config.readout.norm_eps == 1e-6
  assert config.model.encoder_positions == 'sincos'


def test_describe_training_names_the_source(tmp_path):
  path, _ = write_zeroshot(tmp_path, ema_shift=2.0)
  out = str(tmp_path / 'd.npz')
  convert_authors.convert_file(path, out, config=micro_zeroshot_config())
  config, _, _ = loading.load_model(out)
  line = checkpoint_info.describe_training(config)
  assert line.startswith("the Video-GMAE authors' pretraining data")
  assert "zs.ckpt, EMA weights from optimizer_states[0]['ema']" in line
  assert checkpoint_info.default_beta(config) == 0.3


@pytest.mark.slow
def test_zero_shot_notebook_runs_on_a_converted_file(monkeypatch, tmp_path):
  """notebooks/zero_shot_tracking.ipynb with a converted (reduced-size)
  authors' file as its checkpoint."""
  import test_notebooks  # pylint: disable=g-import-not-at-top
  # 16 Gaussians: the tracker's top-k (8) needs at least 8.
  path, _ = write_zeroshot(tmp_path, gaussians=16)
  out = str(tmp_path / 'nb.npz')
  convert_authors.convert_file(path, out, config=micro_zeroshot_config(16))
  media = tmp_path / 'media'
  media.mkdir()
  nb = test_notebooks._execute('zero_shot_tracking', monkeypatch, {  # pylint: disable=protected-access
      'VGMAE_NOTEBOOK_CHECKPOINT': out,
      'VGMAE_NOTEBOOK_OUTPUT_DIR': str(media)})
  text = ''.join(o.get('text', '') for c in nb.cells if c.cell_type == 'code'
                 for o in c.outputs if o.output_type == 'stream')
  assert f'Loaded params from {out}' in text
  assert "authors' pretraining data" in text
  assert 'tracks.mp4' in os.listdir(media)


DATA = os.path.join(os.path.dirname(__file__), 'data')


def _gaussians(module, video):
  """Encode with nothing masked, decode (no render)."""
  visible, keep_idx, _, _ = module.encode_visible(video, train=False,
                                                  mask_ratio=0.0)
  return module.decode(visible, keep_idx=keep_idx)[0]


def test_a_real_lightning_file_agrees_with_the_authors_model(tmp_path):
  """tests/data/authors_zeroshot_micro.ckpt was written by torch 2.13 and
  lightning 2.4 around the authors' own model class (reduced size, random
  weights, their LightningModule layout, NeMo EMA with each EMA tensor offset
  by 1000 + its optimizer index, DictConfig hyper-parameters); the reference
  holds the Gaussians their `forward_render` handed to gsplat for the stored
  clip in raster token order. Converted, our model gives them to 1e-5 (a
  wrong mapping, activation or mask moves them by > 1e-2), and the EMA copy
  is mapped by name."""
  ref = np.load(os.path.join(DATA, 'authors_zeroshot_micro_reference.npz'))
  ckpt = os.path.join(DATA, 'authors_zeroshot_micro.ckpt')
  out = str(tmp_path / 'real.npz')
  convert_authors.convert_file(ckpt, out, weights='state_dict',
                               config=micro_zeroshot_config())
  _, model, params = loading.load_model(out)
  clip = jnp.asarray(ref['clip'], jnp.float32)[None] / 255.0
  g = jax.jit(lambda p, v: model.apply({'params': p}, v,
                                       method=_gaussians))(params, clip)
  for name in ('means', 'colors', 'scales', 'quats', 'opacities'):
    np.testing.assert_allclose(np.asarray(g[name][0]), ref[name], atol=1e-5,
                               err_msg=name)
  ema_out = str(tmp_path / 'real_ema.npz')
  summary = convert_authors.convert_file(ckpt, ema_out,
                                         config=micro_zeroshot_config())
  assert summary['weights'].startswith('EMA weights from optimizer_states')
  live, ema = (_flatten(checkpointing.load_npz(p)) for p in (out, ema_out))
  paths = {'encoder.norm.weight': 'encoder/transformer/norm/scale',
           'encoder.mask_token': 'mask_token',
           'encoder.decoder_norm.bias': 'decoder/norm/bias',
           'encoder.linear_gaussian.weight': 'gaussian_head/kernel'}
  for key, offset in zip(ref['ema_keys'], ref['ema_offsets']):
    path = paths[str(key)]
    np.testing.assert_allclose(ema[path] - live[path], offset, atol=1e-3,
                               err_msg=str(key))
