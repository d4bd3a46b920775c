r"""Converts the Video-GMAE authors' released checkpoints into release files.

  python -m vgmae_jax.tools.convert_authors \
      --ckpt=checkpoints/zeroshot_checkpoint.ckpt --out=DIR/authors_zeroshot.npz
  python -m vgmae_jax.tools.convert_authors \
      --ckpt=checkpoints/finetune_checkpoint.ckpt --out=DIR/authors_finetune.npz

Writes the `.npz` + `.json` pair of `tools.export`: the zero-shot file as a
`configs/pretrain.py:authors_base` model (for `track_video --checkpoint`,
`evaluate --config.checkpoint`, the notebooks), the finetuned file as a
`configs/readout.py:authors_large` readout (`evaluate
--config.trackers=readout --config.readout_checkpoint`). The file is read
without torch and without running anything from it (`torch_checkpoint`);
which file it is comes from its keys (`--kind` to say it). Every tensor is
mapped (`authors_keys`) or refused with one line naming the key.

Weights (`--weights`): 'auto' takes the exponential moving average when the
file holds one and says which it took; the authors' EMA callback
(vidgmae/utils/ema.py, NeMo's) keeps it either

  * in the optimizer state of the regular file,
    `optimizer_states[0]['ema']`: a TUPLE of the EMA tensors in the order
    of the optimizer's parameters (AdamW groups of `add_weight_decay`: the
    trainable 1-D and '.bias' parameters, then the others, each in
    `named_parameters` order; `ema_parameter_order`), or
  * as the whole `state_dict` of a separate file ('<name>-EMA.ckpt',
    written inside the callback's swap, where the optimizer's 'ema' entry is
    a LIST of the live weights instead).

'ema' requires one, 'state_dict' takes the file's `state_dict` as it is:
what the authors' own evaluation (vidgmae/validate.py, which loads
`state_dict` and never swaps in the EMA copy under `trainer.validate`)
scores.
"""
import os
from typing import Any, Optional

from absl import flags
import jax
import jax.numpy as jnp
import ml_collections

from vgmae_jax import cli
from vgmae_jax import config_files
from vgmae_jax import models
from vgmae_jax import torch_checkpoint
from vgmae_jax.models import vit
from vgmae_jax.readout import predict as readout_predict
from vgmae_jax.tools import authors_keys
from vgmae_jax.train import checkpoint_digests
from vgmae_jax.train import checkpointing

KINDS = ('auto', 'zeroshot', 'finetune')
WEIGHTS = ('auto', 'ema', 'state_dict')
CONFIGS = {'zeroshot': 'configs/pretrain.py:authors_base',
           'finetune': 'configs/readout.py:authors_large'}
_BUFFER_SUFFIXES = ('.running_mean', '.running_var', '.num_batches_tracked')
# Parameters the authors create with requires_grad=False (never optimised).
_FROZEN = ('encoder.pos_embed', 'encoder.pos_embed_t',
           'encoder.decoder_pos_embed')
# Stored training-config fields worth printing (hyper_parameters['cfg']).
_REPORTED = ('model_name', 'input_size', 'seq_length', 'vocab_size',
             'training_type', 'random_frames', 'mean_deltas', 'rgb_deltas',
             'upsample_gaussians', 'scale_vocab', 'mask_ratio')


def model_state(root: Any, source: str) -> dict[str, Any]:
  """The model's {key: tensor} of a checkpoint object (Lightning's
  'state_dict', a bare state_dict, or {'model': ...} keyed without the
  'encoder.' prefix, as the authors' loader reads them)."""
  if isinstance(root, dict) and isinstance(root.get('state_dict'), dict):
    return dict(root['state_dict'])
  if isinstance(root, dict) and isinstance(root.get('model'), dict):
    return {authors_keys.MODEL_PREFIX + k: v for k, v in root['model'].items()}
  if isinstance(root, dict) and root and all(
      isinstance(v, torch_checkpoint.TensorRef) for v in root.values()):
    return dict(root)
  raise ValueError(f'{source}: holds no state_dict (expected a Lightning '
                   "checkpoint with 'state_dict', or a state_dict)")


def detect_kind(state: dict[str, Any], source: str) -> str:
  """'zeroshot' | 'finetune' from the keys."""
  keys = {authors_keys.strip_wrappers(k) for k in state}
  if 'encoder.linear_gaussian.weight' in keys:
    return 'zeroshot'
  if 'encoder.readout.output_proj.weight' in keys:
    return 'finetune'
  raise ValueError(f'{source}: neither the zero-shot model (no '
                   "'encoder.linear_gaussian.weight') nor the finetuned one "
                   "(no 'encoder.readout.output_proj.weight')")


def ema_parameter_order(state: dict[str, Any], *, freeze_blocks: bool
                        ) -> list[str]:
  """The keys of the optimizer's parameters, in its order (module doc).

  Args:
    state: the state_dict (its key order is the modules' registration order,
      the order of `named_parameters`).
    freeze_blocks: the encoder blocks were frozen (the config's
      finetune_params.freeze_encoder: the authors' model then sets
      requires_grad=False on `encoder.blocks.*`).
  """
  trainable = []
  for key, ref in state.items():
    name = authors_keys.strip_wrappers(key)
    if (name.endswith(_BUFFER_SUFFIXES) or name in _FROZEN
        or (freeze_blocks and name.startswith('encoder.blocks.'))):
      continue
    trainable.append(key)
  no_decay = [k for k in trainable
              if len(state[k].shape) == 1 or k.endswith('.bias')]
  return no_decay + [k for k in trainable if k not in set(no_decay)]


def _optimizer_ema(root: Any) -> tuple[Any, Any]:
  """(optimizer_states[0], its 'ema' entry) or (None, None)."""
  opt = torch_checkpoint.optional_get(root, 'optimizer_states', 0)
  if isinstance(opt, dict) and 'ema' in opt:
    return opt, opt['ema']
  return None, None


def _matches(order: list[str], state: dict[str, Any], ema: Any,
             groups: Optional[list[int]]) -> bool:
  if len(order) != len(ema) or any(
      tuple(state[k].shape) != tuple(getattr(t, 'shape', ())) for k, t in
      zip(order, ema)):
    return False
  return groups is None or sum(groups) == len(order)


def choose_weights(root: Any, state: dict[str, Any], hyper: dict[str, Any],
                   *, mode: str, source: str
                   ) -> tuple[dict[str, Any], str]:
  """(state with the chosen weights, one line saying which).

  Raises:
    ValueError: `mode` 'ema' and no EMA copy, or EMA tensors that match no
      parameter order.
  """
  if mode not in WEIGHTS:
    raise ValueError(f'--weights: expected one of {WEIGHTS}, got {mode!r}')
  opt, ema = _optimizer_ema(root)
  separate = source.endswith('-EMA.ckpt') or isinstance(ema, list)
  if mode == 'state_dict':
    return state, 'the file\'s state_dict, as it is (--weights=state_dict)'
  if separate:
    return state, ("EMA weights: the file's state_dict (a NeMo-style "
                   'separate EMA checkpoint)')
  if not isinstance(ema, tuple):
    if mode == 'ema':
      raise ValueError(f'{source}: --weights=ema, but the file holds no EMA '
                       "copy (no optimizer_states[0]['ema']); its EMA file "
                       "would be '<name>-EMA.ckpt'")
    return state, 'live weights (the file holds no EMA copy)'
  groups = torch_checkpoint.optional_get(opt, 'opt', 'param_groups')
  sizes = ([len(g.get('params', ())) for g in groups]
           if isinstance(groups, list) else None)
  freeze = (hyper.get('finetune_params') or {}).get('freeze_encoder')
  for freeze_blocks in ([bool(freeze)] if freeze is not None else []) + [
      False, True]:
    order = ema_parameter_order(state, freeze_blocks=freeze_blocks)
    if _matches(order, state, ema, sizes):
      chosen = dict(state)
      chosen.update(zip(order, ema))
      return chosen, (
          f"EMA weights from optimizer_states[0]['ema'] ({len(ema)} "
          f"tensors, decay {opt.get('decay')}, step "
          f"{opt.get('current_step')}; buffers and frozen tables from "
          'state_dict)')
  raise ValueError(
      f"{source}: optimizer_states[0]['ema'] holds {len(ema)} tensors that "
      "match no parameter order of the state_dict (docs/authors_weights.md);"
      ' pass --weights=state_dict')


def build_config(kind: str, spec: str = '') -> ml_collections.ConfigDict:
  """The config of `kind` ('configs/...:variant', or `spec`)."""
  return config_files.load_config(spec or CONFIGS[kind])


def _abstract(kind: str, config: ml_collections.ConfigDict) -> Any:
  m = config.model
  video = jax.ShapeDtypeStruct((1, m.num_frames, m.image_size, m.image_size,
                                3), jnp.float32)
  rng = jax.random.key(0)
  if kind == 'finetune':
    model = readout_predict.create_model(config)
    queries = jax.ShapeDtypeStruct((1, 4, 3), jnp.float32)
    return jax.eval_shape(lambda v, q: model.init(
        {'params': rng}, v, q)['params'], video, queries)
  model = models.create_model(config.model_name, m)
  return jax.eval_shape(lambda v: model.init(
      {'params': rng, 'masking': rng, 'dropout': rng}, v,
      train=False)['params'], video)


def stored_training_config(root: Any) -> dict[str, Any]:
  """hyper_parameters['cfg'] of a Lightning file as plain values ({} when
  absent)."""
  cfg = torch_checkpoint.optional_get(root, 'hyper_parameters', 'cfg')
  cfg = torch_checkpoint.plain_config(cfg)
  return cfg if isinstance(cfg, dict) else {}


def convert_file(ckpt: str, out: str, *, kind: str = 'auto',
                 weights: str = 'auto', config_spec: str = '',
                 config: Optional[ml_collections.ConfigDict] = None
                 ) -> dict[str, Any]:
  """Converts `ckpt` and writes `out` (.npz) and its .json config.

  Args:
    ckpt: the authors' .ckpt file.
    out: output .npz path ('.npz' appended if missing).
    kind: 'auto' | 'zeroshot' | 'finetune'.
    weights: 'auto' | 'ema' | 'state_dict' (module docstring).
    config_spec: the config to convert into ('' = `CONFIGS[kind]`).
    config: that config itself (instead of `config_spec`; e.g. a smaller
      model with the same layout).

  Returns:
    A summary: 'npz', 'kind', 'config', 'weights' (the line saying which),
    'counts', 'stored' (reported training-config fields), 'header'.

  Raises:
    ValueError (incl. safe_pickle.RefusedPickle): one line, naming the key
      or the global at fault.
  """
  if kind not in KINDS:
    raise ValueError(f'--kind: expected one of {KINDS}, got {kind!r}')
  if not out.endswith('.npz'):
    out += '.npz'
  with torch_checkpoint.open_checkpoint(ckpt) as opened:
    root = opened.root
    state = model_state(root, ckpt)
    kind = detect_kind(state, ckpt) if kind == 'auto' else kind
    given = config is not None
    config = (ml_collections.ConfigDict(config.to_dict()) if given
              else build_config(kind, config_spec))
    hyper = stored_training_config(root)
    chosen, which = choose_weights(root, state, hyper, mode=weights,
                                   source=ckpt)
    dec = vit.decode_variant(config.model.variant)['decoder_width']
    table = (authors_keys.zeroshot_table(config.model) if kind == 'zeroshot'
             else authors_keys.finetune_table(config))
    params, counts = authors_keys.convert(
        chosen, table, authors_keys.skipped_keys(config.model, dec),
        _abstract(kind, config), source=ckpt, read=opened.array)
  config.source_weights = f'{os.path.basename(ckpt)}, {which}'
  checkpointing.export_npz(params, out)
  checkpoint_digests.write_release_json(out, config.to_dict())
  header = {k: root[k] for k in ('pytorch-lightning_version', 'epoch',
                                 'global_step') if isinstance(root, dict)
            and k in root}
  return {'npz': out, 'kind': kind,
          'config': 'the given config' if given else (
              config_spec or CONFIGS[kind]),
          'weights': which, 'counts': counts, 'header': header,
          'stored': {k: hyper[k] for k in _REPORTED if k in hyper}}


def main(argv):
  del argv  # cli.run rejects extra arguments
  cli.require_path('ckpt', flags.FLAGS.ckpt, "the authors' .ckpt file")
  out_dir = os.path.dirname(os.path.abspath(flags.FLAGS.out))
  if os.path.exists(out_dir) and not os.path.isdir(out_dir):
    raise cli.UsageError(f'--out: {out_dir!r} is not a directory')
  summary = convert_file(flags.FLAGS.ckpt, flags.FLAGS.out,
                         kind=flags.FLAGS.kind, weights=flags.FLAGS.weights,
                         config_spec=flags.FLAGS.config_spec)
  h = summary['header']
  head = ', '.join(f'{name} {h[k]}' for k, name in (
      ('pytorch-lightning_version', 'Lightning'), ('epoch', 'epoch'),
      ('global_step', 'global step')) if k in h)
  c = summary['counts']
  print(f"read {flags.FLAGS.ckpt}: {summary['kind']} model"
        + (f' ({head})' if head else ''))
  print(f"weights: {summary['weights']}")
  print(f"converted {c['converted']} tensors into {summary['config']}; "
        f"{c['unused']} known and unused, {c['skipped']} outside the model "
        '(probes, metrics)')
  if summary['stored']:
    print('stored training config: ' + ', '.join(
        f'{k}={v}' for k, v in summary['stored'].items()))
  path = summary['npz']
  print(f'wrote {path} ({os.path.getsize(path) / 2**20:.1f} MiB) and '
        f'{path[:-4]}.json')


if __name__ == '__main__':
  flags.DEFINE_string('ckpt', None, "the authors' Lightning .ckpt file")
  flags.DEFINE_string('out', None, 'output .npz path')
  flags.DEFINE_enum('kind', 'auto', list(KINDS), 'which model the file is')
  flags.DEFINE_enum('weights', 'auto', list(WEIGHTS),
                    'EMA when present (auto), EMA or fail, or state_dict')
  flags.DEFINE_string('config_spec', '', "config to convert into (default "
                      "configs/pretrain.py:authors_base or "
                      "configs/readout.py:authors_large)")
  flags.mark_flags_as_required(['ckpt', 'out'])
  cli.run(main)
