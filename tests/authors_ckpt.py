"""Writes checkpoint files in the format of the authors' released ones.

No torch: the zip archive, the protocol-2 pickle (opcode by opcode, as
`torch.save` writes it: tensors as `torch._utils._rebuild_tensor_v2` calls on
persistent storage ids, `collections.OrderedDict` state dicts) and the raw
little-endian storages are written here. A Lightning file holds 'epoch',
'global_step', 'pytorch-lightning_version', 'state_dict', 'optimizer_states'
(the NeMo EMA optimizer's {'opt', 'ema', 'current_step', 'decay',
'every_n_steps'}), 'lr_schedulers', 'hparams_name' and 'hyper_parameters'
({'cfg': an omegaconf DictConfig, pickled as NEWOBJ + BUILD records}), the
layout a real `lightning` 2.4 checkpoint of the authors' modules has.

The key lists (`zeroshot_keys`, `finetune_keys`) are written from the
authors' model code, independently of the converter's table: each key with
its torch shape, in the modules' registration order (the state_dict order,
which the EMA tuple follows), and whether it is a buffer or a frozen
(requires_grad=False) parameter.
"""
import io
import struct
import zipfile
from typing import Any

import numpy as np


class Global:
  """A `module.name` global in the pickle."""

  def __init__(self, module: str, name: str):
    self.module, self.name = module, name


class Reduce:
  """REDUCE: `func(*args)`; func is a Global."""

  def __init__(self, func: Global, args: tuple):
    self.func, self.args = func, args


class NewObj:
  """NEWOBJ + BUILD: `cls.__new__(cls)` then its __dict__ from `state`."""

  def __init__(self, cls: Global, state: dict):
    self.cls, self.state = cls, state


class OrderedDict:
  """collections.OrderedDict(items) (+ BUILD of `attrs` when given)."""

  def __init__(self, items: list, attrs: dict | None = None):
    self.items, self.attrs = items, attrs


class Tensor:
  """A tensor: its values (float32 / int64 numpy) become a storage."""

  def __init__(self, array: np.ndarray):
    self.array = np.ascontiguousarray(array)


_STORAGE = {np.dtype(np.float32): 'FloatStorage',
            np.dtype(np.int64): 'LongStorage',
            np.dtype(np.float16): 'HalfStorage'}


class _Writer:
  """Protocol-2 opcodes (no memo)."""

  def __init__(self):
    self.out = bytearray(b'\x80\x02')
    self.storages: list[np.ndarray] = []

  def global_(self, g: Global) -> None:
    self.out += b'c' + f'{g.module}\n{g.name}\n'.encode()

  def save(self, x: Any) -> None:
    out = self.out
    if x is None:
      out += b'N'
    elif x is True:
      out += b'\x88'
    elif x is False:
      out += b'\x89'
    elif isinstance(x, int):
      if 0 <= x < 256:
        out += b'K' + bytes([x])
      elif -2**31 <= x < 2**31:
        out += b'J' + struct.pack('<i', x)
      else:
        raw = x.to_bytes((x.bit_length() + 8) // 8, 'little', signed=True)
        out += b'\x8a' + bytes([len(raw)]) + raw
    elif isinstance(x, float):
      out += b'G' + struct.pack('>d', x)
    elif isinstance(x, str):
      raw = x.encode('utf-8')
      out += b'X' + struct.pack('<I', len(raw)) + raw
    elif isinstance(x, tuple):
      out += b'('
      for v in x:
        self.save(v)
      out += b't'
    elif isinstance(x, list):
      out += b']('
      for v in x:
        self.save(v)
      out += b'e'
    elif isinstance(x, dict):
      out += b'}('
      for k, v in x.items():
        self.save(k)
        self.save(v)
      out += b'u'
    elif isinstance(x, Global):
      self.global_(x)
    elif isinstance(x, Reduce):
      self.global_(x.func)
      self.save(tuple(x.args))
      out += b'R'
    elif isinstance(x, NewObj):
      self.global_(x.cls)
      out += b')\x81'
      self.save(x.state)
      out += b'b'
    elif isinstance(x, OrderedDict):
      self.global_(Global('collections', 'OrderedDict'))
      out += b')R('
      for k, v in x.items:
        self.save(k)
        self.save(v)
      out += b'u'
      if x.attrs is not None:
        self.save(x.attrs)
        out += b'b'
    elif isinstance(x, Tensor):
      self._tensor(x.array)
    else:
      raise TypeError(f'cannot write {type(x).__name__}')

  def _tensor(self, a: np.ndarray) -> None:
    key = str(len(self.storages))
    self.storages.append(a)
    self.global_(Global('torch._utils', '_rebuild_tensor_v2'))
    self.out += b'('
    self.save(('storage', Global('torch', _STORAGE[a.dtype]), key, 'cpu',
               int(a.size)))
    self.out += b'Q'                                  # BINPERSID
    self.save(0)
    self.save(tuple(int(n) for n in a.shape))
    strides = [1] * a.ndim
    for i in range(a.ndim - 2, -1, -1):
      strides[i] = strides[i + 1] * a.shape[i + 1]
    self.save(tuple(strides))
    self.save(False)
    self.save(OrderedDict([]))
    self.out += b'tR'


def write(path: str, obj: Any, *, raw_pickle: bytes | None = None,
          prefix: str = 'archive') -> None:
  """torch.save's zip layout for `obj` (or a given data.pkl)."""
  writer = _Writer()
  if raw_pickle is None:
    writer.save(obj)
    writer.out += b'.'
  with zipfile.ZipFile(path, 'w', zipfile.ZIP_STORED) as z:
    z.writestr(f'{prefix}/data.pkl', bytes(raw_pickle or writer.out))
    z.writestr(f'{prefix}/byteorder', 'little')
    for i, a in enumerate(writer.storages):
      z.writestr(f'{prefix}/data/{i}', a.astype(a.dtype.newbyteorder('<'))
                 .tobytes())
    z.writestr(f'{prefix}/version', '3\n')


def dict_config(values: dict) -> NewObj:
  """An omegaconf DictConfig as the pickle holds it (values as AnyNode)."""
  meta = NewObj(Global('omegaconf.base', 'ContainerMetadata'), {
      'ref_type': Global('typing', 'Any'),
      'object_type': Global('__builtin__', 'dict'), 'optional': True,
      'key': None, 'flags': {'allow_objects': True}, 'flags_root': False,
      'resolver_cache': Reduce(Global('collections', 'defaultdict'),
                               (Global('__builtin__', 'dict'),)),
      'key_type': Global('typing', 'Any'),
      'element_type': Global('typing', 'Any')})

  def node(key, value):
    if isinstance(value, dict):
      return dict_config(value)
    if isinstance(value, list):
      return NewObj(Global('omegaconf.listconfig', 'ListConfig'), {
          '_metadata': meta, '_parent': None,
          '_content': [node(i, v) for i, v in enumerate(value)]})
    return NewObj(Global('omegaconf.nodes', 'AnyNode'), {
        '_metadata': NewObj(Global('omegaconf.base', 'Metadata'), {
            'ref_type': Global('typing', 'Any'),
            'object_type': None, 'optional': True, 'key': key, 'flags': {},
            'flags_root': False, 'resolver_cache': {}}),
        '_parent': None, '_val': value})
  return NewObj(Global('omegaconf.dictconfig', 'DictConfig'), {
      '_metadata': meta, '_parent': None,
      '_content': {k: node(k, v) for k, v in values.items()}})


def _block_keys(prefix: str, dim: int) -> list[tuple[str, tuple]]:
  """timm Block: norm1, attn (qkv, proj), norm2, mlp (fc1, fc2)."""
  return [(f'{prefix}.norm1.weight', (dim,)), (f'{prefix}.norm1.bias', (dim,)),
          (f'{prefix}.attn.qkv.weight', (3 * dim, dim)),
          (f'{prefix}.attn.qkv.bias', (3 * dim,)),
          (f'{prefix}.attn.proj.weight', (dim, dim)),
          (f'{prefix}.attn.proj.bias', (dim,)),
          (f'{prefix}.norm2.weight', (dim,)), (f'{prefix}.norm2.bias', (dim,)),
          (f'{prefix}.mlp.fc1.weight', (4 * dim, dim)),
          (f'{prefix}.mlp.fc1.bias', (4 * dim,)),
          (f'{prefix}.mlp.fc2.weight', (dim, 4 * dim)),
          (f'{prefix}.mlp.fc2.bias', (dim,))]


FROZEN = ('encoder.pos_embed', 'encoder.pos_embed_t',
          'encoder.decoder_pos_embed')


def zeroshot_keys(*, dim, depth, dec, dec_depth, patch, grid, frames,
                  gaussians) -> list[tuple[str, tuple]]:
  """MaskedAutoencoderViT ('interpolate', random_frames off, no
  linear_deltas) in state_dict order: own parameters first (cls_token,
  pos_embed, mask_token, decoder_pos_embed, decoder_pos_embed_gaussian,
  pos_embed_t), then the submodules in registration order."""
  e, L = 'encoder.', grid * grid
  keys = [(e + 'cls_token', (1, 1, dim)), (e + 'pos_embed', (1, 1 + L, dim)),
          (e + 'mask_token', (1, 1, dec)),
          (e + 'decoder_pos_embed', (1, 1 + L, dec)),
          (e + 'decoder_pos_embed_gaussian', (1, gaussians * frames, dec)),
          (e + 'pos_embed_t', (1, frames, dim)),
          (e + 'patch_embed.proj.weight', (dim, 3, patch, patch)),
          (e + 'patch_embed.proj.bias', (dim,))]
  for i in range(depth):
    keys += _block_keys(f'{e}blocks.{i}', dim)
  keys += [(e + 'norm.weight', (dim,)), (e + 'norm.bias', (dim,)),
           (e + 'decoder_embed.weight', (dec, dim)),
           (e + 'decoder_embed.bias', (dec,))]
  for i in range(dec_depth):
    keys += _block_keys(f'{e}decoder_blocks.{i}', dec)
  keys += [(e + 'decoder_norm.weight', (dec,)), (e + 'decoder_norm.bias',
                                                 (dec,)),
           (e + 'linear_gaussian.weight', (14, dec))]
  return keys


def finetune_keys(*, dim, depth, patch, grid, frames, dec=512, fourier=64,
                  hidden=512) -> list[tuple[str, tuple]]:
  """FinetuneMaskedAutoencoderViT ('interpolate', point tracking) in
  state_dict order: cls_token, pos_embed, pos_embed_t, decoder_pos_embed,
  then patch_embed, blocks, norm, readout."""
  e, r, L = 'encoder.', 'encoder.readout.', grid * grid
  keys = [(e + 'cls_token', (1, 1, dim)), (e + 'pos_embed', (1, 1 + L, dim)),
          (e + 'pos_embed_t', (1, frames, dim)),
          (e + 'decoder_pos_embed', (1, 1 + L, dec)),
          (e + 'patch_embed.proj.weight', (dim, 3, patch, patch)),
          (e + 'patch_embed.proj.bias', (dim,))]
  for i in range(depth):
    keys += _block_keys(f'{e}blocks.{i}', dim)
  keys += [(e + 'norm.weight', (dim,)), (e + 'norm.bias', (dim,)),
           (r + 'enc_temporal_embed', (1, frames * L, dim)),
           (r + 'query_temporal_embed', (1, frames, dim)),
           (r + 'norm.weight', (dim,)), (r + 'norm.bias', (dim,)),
           (r + 'norm1.weight', (dim,)), (r + 'norm1.bias', (dim,)),
           (r + 'cross_attn.in_proj_weight', (3 * dim, dim)),
           (r + 'cross_attn.in_proj_bias', (3 * dim,)),
           (r + 'cross_attn.out_proj.weight', (dim, dim)),
           (r + 'cross_attn.out_proj.bias', (dim,)),
           (r + 'fourier_embedding.weight', (hidden, 3 * fourier)),
           (r + 'fourier_embedding.bias', (hidden,)),
           (r + 'query_mlp.0.weight', (dim, hidden)),
           (r + 'query_mlp.0.bias', (dim,)),
           (r + 'mlp.0.weight', (4 * dim, dim)), (r + 'mlp.0.bias', (4 * dim,)),
           (r + 'mlp.2.weight', (dim, 4 * dim)), (r + 'mlp.2.bias', (dim,)),
           (r + 'output_proj.weight', (3, dim)), (r + 'output_proj.bias', (3,))]
  return keys


def probe_keys(dim: int, layers: int) -> list[tuple[str, tuple, bool]]:
  """The modules' `linear_layer` probes (BatchNorm1d without affine, then
  Linear(dim, 400)): (key, shape, is_buffer)."""
  out = []
  for i in range(layers):
    out += [(f'linear_layer.{i}.0.running_mean', (dim,), True),
            (f'linear_layer.{i}.0.running_var', (dim,), True),
            (f'linear_layer.{i}.0.num_batches_tracked', (), True),
            (f'linear_layer.{i}.1.weight', (400, dim), False),
            (f'linear_layer.{i}.1.bias', (400,), False)]
  return out


def random_state(keys, seed: int = 0, probes=()) -> dict[str, np.ndarray]:
  """{key: random float32 array} in order (+ probe keys)."""
  rng = np.random.default_rng(seed)
  state = {k: rng.standard_normal(shape).astype(np.float32)
           for k, shape in keys}
  for k, shape, buffer in probes:
    state[k] = (np.asarray(7, np.int64) if k.endswith('num_batches_tracked')
                else rng.standard_normal(shape).astype(np.float32))
  return state


def ema_order(state: dict[str, np.ndarray], frozen=FROZEN) -> list[str]:
  """AdamW groups of the authors' `add_weight_decay` over the trainable
  parameters: 1-D or '.bias' ones first, then the rest, in state order."""
  params = [k for k in state if k not in frozen and not k.endswith(
      ('running_mean', 'running_var', 'num_batches_tracked'))]
  no_decay = [k for k in params if state[k].ndim == 1 or k.endswith('.bias')]
  return no_decay + [k for k in params if k not in no_decay]


def lightning_checkpoint(state: dict[str, np.ndarray], *, ema_shift=None,
                         hparams: dict | None = None,
                         ema_as_list: bool = False) -> dict:
  """A Lightning checkpoint dict of `state` (+ the EMA optimizer state:
  EMA tensor = the live one + ema_shift, in `ema_order`)."""
  order = ema_order(state)
  no_decay = sum(1 for k in order if state[k].ndim == 1 or k.endswith(
      '.bias'))
  opt = {'state': {}, 'param_groups': [
      {'weight_decay': 0.0, 'lr': 1e-4, 'betas': (0.9, 0.95),
       'params': list(range(no_decay))},
      {'weight_decay': 0.05, 'lr': 1e-4, 'betas': (0.9, 0.95),
       'params': list(range(no_decay, len(order)))}]}
  optimizer = {'opt': opt}
  if ema_shift is not None:
    ema = [Tensor(state[k] + np.float32(ema_shift)) for k in order]
    optimizer.update(ema=ema if ema_as_list else tuple(ema),
                     current_step=1200, decay=0.999, every_n_steps=1)
  items = [(k, Tensor(v)) for k, v in state.items()]
  root = {
      'epoch': 3, 'global_step': 1200, 'pytorch-lightning_version': '2.4.0',
      'state_dict': OrderedDict(items, {'_metadata': OrderedDict(
          [('', {'version': 1})])}),
      'loops': {'fit_loop': {'state_dict': {}}},
      'callbacks': {"ModelCheckpoint{'monitor': 'val/loss/loss'}": {
          'best_model_score': Tensor(np.asarray(0.25, np.float32))}},
      'optimizer_states': [optimizer],
      'lr_schedulers': [{'base_lrs': [1e-4, 1e-4], 'lr_lambdas': [None, None],
                         'last_epoch': 1200}],
      'hparams_name': 'kwargs',
  }
  if hparams is not None:
    root['hyper_parameters'] = {'cfg': dict_config(hparams)}
  return root


def malicious_pickle(command: str = 'echo pwned') -> bytes:
  """A data.pkl whose load would run `os.system(command)`."""
  w = _Writer()
  w.out += b'}('
  w.save('state_dict')
  w.global_(Global('os', 'system'))
  w.save((command,))
  w.out += b'Ru.'
  return bytes(w.out)
