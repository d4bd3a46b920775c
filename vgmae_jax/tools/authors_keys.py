"""The authors' checkpoint keys and how each becomes vgmae_jax parameters.

The released files are PyTorch Lightning checkpoints of the authors'
modules, whose model sits in the attribute `encoder`, so every model key
starts with 'encoder.' (docs/authors_weights.md has the full table and every
convention used here). Layout changes, torch -> flax:

  * Linear weight [out, in] -> Dense kernel [in, out] (transpose).
  * timm's fused `attn.qkv` ([3D, D] weight, [3D] bias; output feature
    s * D + h * hd + j is q/k/v (s = 0/1/2) of head h, channel j) and torch
    MultiheadAttention's `in_proj_weight` / `in_proj_bias` (same layout) ->
    flax MultiHeadDotProductAttention query/key/value kernels [D, H, hd] and
    biases [H, hd]; `proj` / `out_proj` [D, D] (input feature h * hd + j) ->
    out kernel [H, hd, D].
  * Conv2d patch embedding [D, 3, p, p] -> flax Conv kernel [p, p, 3, D].
  * LayerNorm weight -> scale.
  * Leading singleton axes dropped: cls_token / mask_token [1, 1, D] -> [D],
    tables [1, M, D] -> [M, D].
  * `linear_gaussian` [14, dec] (one head for every query) -> both
    `gaussian_head` [dec, 14] and `delta_head` [dec, 6] (its columns 0-2
    and 10-12: the mean and colour channels frames t >= 1 use).

`zeroshot_table(model_config)` and `finetune_table(readout_config)` give
{torch key: Rule}; `SKIPPED_PREFIXES` / `skipped_keys(...)` the keys that
are known and deliberately not used. `convert` applies a table to a
state_dict and refuses, with one line naming the key, any unknown key,
missing key, wrong shape or non-float dtype, and any parameter left unfilled.
"""
import dataclasses
from typing import Any, Callable, Mapping

import flax
import numpy as np

from vgmae_jax.models import vit

# Keys outside the model that Lightning files of the authors' modules hold:
# the pretraining's per-layer classification probes, torchmetrics' FID
# Inception network and the LPIPS network (camera jitter). Not converted.
SKIPPED_PREFIXES = {
    'linear_layer.': "the modules' per-layer classification probes",
    'test_rfid.': "torchmetrics' FID Inception-v3 (an evaluation metric)",
    'perceptual_loss.': 'the LPIPS network of the camera-jitter loss',
}
MODEL_PREFIX = 'encoder.'
# Frames t >= 1 of the shared Gaussian head use its mean and colour channels.
DELTA_COLUMNS = (0, 1, 2, 10, 11, 12)


@dataclasses.dataclass(frozen=True)
class Rule:
  """One torch tensor: its shape and its flax parameters.

  Attributes:
    shape: the torch shape the key must have.
    convert: float32 array of that shape -> {flax path ('a/b/c'): array}.
  """
  shape: tuple[int, ...]
  convert: Callable[[np.ndarray], dict[str, np.ndarray]]


def _to(path: str, fn: Callable[[np.ndarray], np.ndarray] = lambda w: w
        ) -> Callable[[np.ndarray], dict[str, np.ndarray]]:
  return lambda w: {path: fn(w)}


def _linear(table: dict[str, Rule], key: str, path: str, n_in: int,
            n_out: int, bias: bool = True) -> None:
  table[f'{key}.weight'] = Rule((n_out, n_in), _to(f'{path}/kernel',
                                                   lambda w: w.T))
  if bias:
    table[f'{key}.bias'] = Rule((n_out,), _to(f'{path}/bias'))


def _layer_norm(table: dict[str, Rule], key: str, path: str,
                dim: int) -> None:
  table[f'{key}.weight'] = Rule((dim,), _to(f'{path}/scale'))
  table[f'{key}.bias'] = Rule((dim,), _to(f'{path}/bias'))


def _fused_qkv(table: dict[str, Rule], weight: str, bias: str, path: str,
               dim: int, heads: int) -> None:
  hd = dim // heads

  def kernels(w):
    return {f'{path}/{name}/kernel': w[i * dim:(i + 1) * dim].T.reshape(
        dim, heads, hd) for i, name in enumerate(('query', 'key', 'value'))}

  def biases(b):
    return {f'{path}/{name}/bias': b[i * dim:(i + 1) * dim].reshape(heads, hd)
            for i, name in enumerate(('query', 'key', 'value'))}
  table[weight] = Rule((3 * dim, dim), kernels)
  table[bias] = Rule((3 * dim,), biases)


def _attention_out(table: dict[str, Rule], key: str, path: str, dim: int,
                   heads: int) -> None:
  table[f'{key}.weight'] = Rule((dim, dim), _to(
      f'{path}/out/kernel', lambda w: w.T.reshape(heads, dim // heads, dim)))
  table[f'{key}.bias'] = Rule((dim,), _to(f'{path}/out/bias'))


def _blocks(table: dict[str, Rule], key: str, path: str, depth: int,
            dim: int, heads: int) -> None:
  """timm `Block`s (pre-LN, qkv bias, MLP ratio 4) -> vit.Encoder1DBlock."""
  for i in range(depth):
    k, p = f'{key}.{i}', f'{path}/block{i:02d}'
    _layer_norm(table, f'{k}.norm1', f'{p}/norm1', dim)
    _fused_qkv(table, f'{k}.attn.qkv.weight', f'{k}.attn.qkv.bias',
               f'{p}/attn', dim, heads)
    _attention_out(table, f'{k}.attn.proj', f'{p}/attn', dim, heads)
    _layer_norm(table, f'{k}.norm2', f'{p}/norm2', dim)
    _linear(table, f'{k}.mlp.fc1', f'{p}/mlp/fc1', dim, vit.MLP_RATIO * dim)
    _linear(table, f'{k}.mlp.fc2', f'{p}/mlp/fc2', vit.MLP_RATIO * dim, dim)


def _squeeze(w: np.ndarray) -> np.ndarray:
  return w.reshape(w.shape[-1]) if w.ndim == 3 and w.shape[1] == 1 else (
      w.reshape(w.shape[1:]))


def encoder_table(model_config: Any) -> dict[str, Rule]:
  """The 'interpolate' ViT encoder: patch embedding, cls token, the two
  tables, blocks, final norm -> params['encoder']."""
  m = model_config
  sizes = vit.decode_variant(m.variant)
  d, p = sizes['width'], m.patch_size
  num_patches = (m.image_size // p)**2
  e = MODEL_PREFIX
  table = {
      f'{e}patch_embed.proj.weight': Rule((d, 3, p, p), _to(
          'encoder/patch_embed/kernel', lambda w: w.transpose(2, 3, 1, 0))),
      f'{e}patch_embed.proj.bias': Rule((d,), _to(
          'encoder/patch_embed/bias')),
      f'{e}cls_token': Rule((1, 1, d), _to(
          'encoder/position_tables/cls_token', _squeeze)),
      f'{e}pos_embed': Rule((1, 1 + num_patches, d), _to(
          'encoder/position_tables/pos_embed', _squeeze)),
      f'{e}pos_embed_t': Rule((1, m.num_frames, d), _to(
          'encoder/position_tables/pos_embed_t', _squeeze)),
  }
  _blocks(table, f'{e}blocks', 'encoder/transformer', sizes['depth'], d,
          sizes['num_heads'])
  _layer_norm(table, f'{e}norm', 'encoder/transformer/norm', d)
  return table


def zeroshot_table(model_config: Any) -> dict[str, Rule]:
  """{torch key: Rule} of the zero-shot file for `configs/pretrain.py`'s
  `authors_base` model config (or a smaller one with the same layout)."""
  m = model_config
  sizes = vit.decode_variant(m.variant)
  d, dec = sizes['width'], sizes['decoder_width']
  e = MODEL_PREFIX
  table = encoder_table(m)
  _linear(table, f'{e}decoder_embed', 'decoder_embed', d, dec)
  table[f'{e}mask_token'] = Rule((1, 1, dec), _to('mask_token', _squeeze))
  table[f'{e}decoder_pos_embed_gaussian'] = Rule(
      (1, m.num_frames * m.num_gaussians, dec), _to('query_embed', _squeeze))
  _blocks(table, f'{e}decoder_blocks', 'decoder', sizes['decoder_depth'],
          dec, sizes['decoder_num_heads'])
  _layer_norm(table, f'{e}decoder_norm', 'decoder/norm', dec)
  table[f'{e}linear_gaussian.weight'] = Rule(
      (14, dec), lambda w: {'gaussian_head/kernel': w.T,
                            'delta_head/kernel': w.T[:, DELTA_COLUMNS]})
  return table


def finetune_table(config: Any) -> dict[str, Rule]:
  """{torch key: Rule} of the finetuned file for `configs/readout.py`'s
  `authors_large` readout config (or a smaller one with the same layout)."""
  m, r = config.model, config.readout
  d = vit.decode_variant(m.variant)['width']
  tokens = m.num_frames * (m.image_size // m.patch_size)**2
  ro, path = f'{MODEL_PREFIX}readout', 'readout'
  table = encoder_table(m)
  _layer_norm(table, f'{ro}.norm', f'{path}/token_norm', d)
  _layer_norm(table, f'{ro}.norm1', f'{path}/query_norm', d)
  table[f'{ro}.enc_temporal_embed'] = Rule((1, tokens, d), _to(
      f'{path}/token_pos_embed', _squeeze))
  table[f'{ro}.query_temporal_embed'] = Rule((1, m.num_frames, d), _to(
      f'{path}/query_time_embed', _squeeze))
  _fused_qkv(table, f'{ro}.cross_attn.in_proj_weight',
             f'{ro}.cross_attn.in_proj_bias', f'{path}/cross_attention', d,
             r.num_heads)
  _attention_out(table, f'{ro}.cross_attn.out_proj',
                 f'{path}/cross_attention', d, r.num_heads)
  _linear(table, f'{ro}.fourier_embedding', f'{path}/query_hidden',
          3 * r.fourier_dim, r.query_hidden)
  _linear(table, f'{ro}.query_mlp.0', f'{path}/query_proj', r.query_hidden,
          d)
  _linear(table, f'{ro}.mlp.0', f'{path}/mlp/fc1', d, 4 * d)
  _linear(table, f'{ro}.mlp.2', f'{path}/mlp/fc2', 4 * d, d)
  _linear(table, f'{ro}.output_proj', f'{path}/head', d, 3)
  return table


def skipped_keys(model_config: Any, decoder_width: int) -> dict[str, tuple]:
  """{model key: shape} that the released code path holds but never uses.

  'interpolate' replaces `decoder_pos_embed` by a [1, 1 + L, dec] table that
  the decoder never adds ("no decoder position embedding" on the visible
  tokens); its shape is still checked.
  """
  num_patches = (model_config.image_size // model_config.patch_size)**2
  return {f'{MODEL_PREFIX}decoder_pos_embed': (1, 1 + num_patches,
                                               decoder_width)}


def skip_reason(key: str) -> str:
  """Why a key under `SKIPPED_PREFIXES` is not converted ('' if it is not
  under one)."""
  for prefix, reason in SKIPPED_PREFIXES.items():
    if key.startswith(prefix):
      return reason
  return ''


def strip_wrappers(key: str) -> str:
  """A key without torch.compile's '._orig_mod' and Lightning's
  '_forward_module.' wrappers (as the authors' loader strips them)."""
  return key.replace('._orig_mod', '').replace('_forward_module.', '')


def convert(state: Mapping[str, Any], table: Mapping[str, Rule],
            skipped: Mapping[str, tuple], abstract: Any, *, source: str,
            read: Callable[[Any], np.ndarray] = np.asarray
            ) -> tuple[dict[str, Any], dict[str, int]]:
  """Applies `table` to a state_dict; every parameter filled exactly once.

  Args:
    state: {torch key: tensor} (a `TensorRef` or an array; `read` turns it
      into numpy).
    table: {torch key: Rule} (`zeroshot_table` / `finetune_table`).
    skipped: {torch key: shape} consumed by a shape check only.
    abstract: the model's params tree (shapes; e.g. `jax.eval_shape`).
    source: the file, for errors.
    read: tensor -> numpy array.

  Returns:
    (params: nested dict of float32 numpy arrays shaped like `abstract`,
     counts: {'converted': ..., 'unused': ..., 'skipped': ...}).

  Raises:
    ValueError: one line naming the key: unknown, missing, wrong shape,
      non-float dtype, or a parameter that no key fills.
  """
  want = {k: tuple(v.shape) for k, v in flax.traverse_util.flatten_dict(
      flax.core.unfreeze(abstract), sep='/').items()}
  keys = {strip_wrappers(k): k for k in state}
  counts = {'converted': 0, 'unused': 0, 'skipped': 0}
  for key in keys:
    if key not in table and key not in skipped and not skip_reason(key):
      raise ValueError(
          f'{source}: unknown key {key!r}: not part of the model this '
          'converter reproduces (docs/authors_weights.md lists the keys)')
  missing = [k for k in list(table) + list(skipped) if k not in keys]
  if missing:
    raise ValueError(f'{source}: missing key {missing[0]!r} ('
                     f'{len(missing)} missing in all)')
  params: dict[str, np.ndarray] = {}
  for key, original in keys.items():
    if skip_reason(key):
      counts['skipped'] += 1
      continue
    ref = state[original]
    shape = tuple(ref.shape)
    expected = table[key].shape if key in table else skipped[key]
    if shape != tuple(expected):
      raise ValueError(f'{source}: key {key!r} has shape {shape}, expected '
                       f'{tuple(expected)}')
    if not np.issubdtype(np.dtype(ref.dtype), np.floating):
      raise ValueError(f'{source}: key {key!r} has dtype {np.dtype(ref.dtype)}'
                       ', expected a float tensor')
    if key not in table:
      counts['unused'] += 1
      continue
    for path, value in table[key].convert(
        np.asarray(read(ref), np.float32)).items():
      if path not in want:
        raise ValueError(f'{source}: key {key!r} maps to {path!r}, which the '
                         'model does not have')
      if path in params:
        raise ValueError(f'{source}: parameter {path!r} filled twice (last '
                         f'by {key!r})')
      if value.shape != want[path]:
        raise ValueError(f'{source}: key {key!r} gives {path!r} shape '
                         f'{value.shape}, expected {want[path]}')
      params[path] = np.ascontiguousarray(value, np.float32)
    counts['converted'] += 1
  unfilled = sorted(set(want) - set(params))
  if unfilled:
    raise ValueError(f'{source}: parameter {unfilled[0]!r} is filled by no '
                     f'key ({len(unfilled)} unfilled in all)')
  return flax.traverse_util.unflatten_dict(params, sep='/'), counts
