"""ViT blocks shared by Video-GMAE, the pixel-MAE baseline and the readout.

Contents:
  * `decode_variant(name)`: the one size table (tiny / base / large, plus
    'micro', a one-block size for compile-bound CPU tests).
  * Fixed sin-cos embeddings (`sincos_2d`, `sincos_1d`) and `TimeEmbedding`
    (learnable or fixed sin-cos, frame 0 always exactly zero).
  * `random_masking`: the MAE shuffle, uniform over all T x L tokens.
  * `Encoder1DBlock` (pre-LN, LayerNorm eps 1e-6, qkv bias, MLP ratio 4, GELU),
    `Transformer` (a stack of blocks + final LayerNorm).
  * `VideoEncoder`: per-frame 2-D patch embedding (no tubelets) + spatial
    position embedding + time embedding, then the transformer on the visible
    tokens only (no cls token; with `encoder_positions='cls_tables'` the
    authors' stored tables and a cls token, models/position_tables.py).

Token layout everywhere: frame-major, token index = t * L + l with
l = row * (W / p) + col the raster index of the patch in frame t.
"""
from typing import Any, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from vgmae_jax.models import attention as attention_lib
from vgmae_jax.models import layer_scan
from vgmae_jax.models import position_tables

# ImageNet statistics; models normalise their [0, 1] input with these.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# The size table (and the only one). mlp_dim = 4 * width everywhere.
# 'micro' is for tests only (one block each side: a CPU compile ~2x cheaper
# than 'tiny'); no config variant selects it, set model.variant directly.
_VARIANTS = {
    'micro': dict(width=32, depth=1, num_heads=2,
                  decoder_width=32, decoder_depth=1, decoder_num_heads=2),
    'tiny': dict(width=128, depth=4, num_heads=4,
                 decoder_width=128, decoder_depth=3, decoder_num_heads=4),
    'base': dict(width=768, depth=12, num_heads=12,
                 decoder_width=512, decoder_depth=8, decoder_num_heads=16),
    'large': dict(width=1024, depth=24, num_heads=16,
                  decoder_width=512, decoder_depth=8, decoder_num_heads=16),
}
MLP_RATIO = 4
LN_EPS = 1e-6


def decode_variant(name: str) -> dict[str, int]:
  """Returns the sizes of variant `name` ('micro' | 'tiny' | 'base' | 'large').

  Returns:
    dict with `width`, `depth`, `num_heads`, `mlp_dim` (encoder) and
    `decoder_width`, `decoder_depth`, `decoder_num_heads`, `decoder_mlp_dim`.

  Raises:
    ValueError: unknown `name`.
  """
  if name not in _VARIANTS:
    raise ValueError(
        f'variant must be one of {sorted(_VARIANTS)}, got {name!r}')
  sizes = dict(_VARIANTS[name])
  sizes['mlp_dim'] = MLP_RATIO * sizes['width']
  sizes['decoder_mlp_dim'] = MLP_RATIO * sizes['decoder_width']
  return sizes


def imagenet_normalize(video: jax.Array) -> jax.Array:
  """Maps [0, 1] RGB (last axis) to ImageNet-normalised values."""
  mean = jnp.asarray(IMAGENET_MEAN, video.dtype)
  std = jnp.asarray(IMAGENET_STD, video.dtype)
  return (video - mean) / std


def check_video(video: Any, num_frames: int, image_size: int) -> None:
  """Raises ValueError unless `video` is [B, num_frames, S, S, 3] float."""
  shape = tuple(np.shape(video))
  if (len(shape) != 5 or shape[1] != num_frames or shape[2] != image_size
      or shape[3] != image_size or shape[4] != 3):
    raise ValueError(
        f'video: expected shape [B, {num_frames}, {image_size}, {image_size}, '
        f'3] (float32 in [0, 1]), got {shape}')
  dtype = getattr(video, 'dtype', None) or np.asarray(video).dtype
  if not jnp.issubdtype(dtype, jnp.floating):
    raise ValueError(
        f'video: expected a float array in [0, 1], got dtype {dtype}')


def sincos_1d(length: int, dim: int,
              temperature: float = 10_000.) -> np.ndarray:
  """Fixed 1-D sin-cos embedding, float32 [length, dim] (dim even)."""
  if dim % 2:
    raise ValueError(f'dim: expected an even width, got {dim}')
  omega = 1. / temperature**(np.arange(dim // 2, dtype=np.float64) / (dim // 2))
  angles = np.arange(length, dtype=np.float64)[:, None] * omega[None]
  return np.concatenate([np.sin(angles), np.cos(angles)], 1).astype(np.float32)


def sincos_at(positions: Any, dim: int,
              temperature: float = 10_000.) -> np.ndarray:
  """`sincos_1d` at real-valued positions: float32 [M, dim] (dim even)."""
  if dim % 2:
    raise ValueError(f'dim: expected an even width, got {dim}')
  omega = 1. / temperature**(np.arange(dim // 2, dtype=np.float64) / (dim // 2))
  angles = np.asarray(positions, np.float64).reshape(-1)[:, None] * omega[None]
  return np.concatenate([np.sin(angles), np.cos(angles)], 1).astype(np.float32)


def sincos_2d(height: int, width: int, dim: int,
              temperature: float = 10_000.) -> np.ndarray:
  """Fixed 2-D sin-cos embedding (MAE), float32 [height * width, dim].

  Half the channels encode the row, half the column (dim divisible by 4).
  """
  if dim % 4:
    raise ValueError(f'dim: expected a width divisible by 4, got {dim}')
  rows = sincos_1d(height, dim // 2, temperature)   # [h, dim/2]
  cols = sincos_1d(width, dim // 2, temperature)    # [w, dim/2]
  grid = np.concatenate([
      np.repeat(rows[:, None], width, 1),
      np.repeat(cols[None, :], height, 0)], -1)
  return grid.reshape(height * width, dim)


class TimeEmbedding(nn.Module):
  """Per-frame time embedding [T, D] whose frame-0 row is exactly zero.

  kind='learnable': a parameter `time_embed` of shape [T - 1, D] (frames
  1..T-1, init normal stddev 0.02) with a constant zero row prepended for
  frame 0, so frame 0 always sees exactly the image model's embedding.
  kind='sincos': fixed 1-D sin-cos rows minus the t = 0 row.
  """
  num_frames: int
  dim: int
  kind: str = 'learnable'

  @nn.compact
  def __call__(self) -> jax.Array:
    if self.kind == 'sincos':
      emb = sincos_1d(self.num_frames, self.dim)
      return jnp.asarray(emb - emb[:1])
    if self.kind != 'learnable':
      raise ValueError(
          f"time_embedding: expected 'learnable' or 'sincos', got "
          f'{self.kind!r}')
    rest = self.param('time_embed', nn.initializers.normal(0.02),
                      (self.num_frames - 1, self.dim))
    return jnp.concatenate([jnp.zeros((1, self.dim), rest.dtype), rest], 0)


def num_visible(num_tokens: int, mask_ratio: float) -> int:
  """Visible token count: round(N * (1 - mask_ratio)), at least 1."""
  if not 0. <= mask_ratio < 1.:
    raise ValueError(
        f'mask_ratio: expected a value in [0, 1), got {mask_ratio}')
  return max(1, min(num_tokens, int(round(num_tokens * (1. - mask_ratio)))))


def random_masking(rng: jax.Array, batch_size: int, num_tokens: int,
                   mask_ratio: float):
  """MAE shuffle: keeps a uniformly random subset of the N = T*L tokens.

  Args:
    rng: PRNG key (ignored when mask_ratio == 0, which keeps all tokens in
      order).
    batch_size: B.
    num_tokens: N = T * L.
    mask_ratio: fraction hidden, in [0, 1); K = num_visible(N, mask_ratio).

  Returns:
    (keep_idx int32 [B, K] sorted ascending, mask bool [B, N] True = hidden,
     ids_restore int32 [B, N]: position of each token in [keep ; hidden]).
  """
  keep = num_visible(num_tokens, mask_ratio)
  if keep == num_tokens:
    ids_shuffle = jnp.broadcast_to(
        jnp.arange(num_tokens, dtype=jnp.int32), (batch_size, num_tokens))
  else:
    noise = jax.random.uniform(rng, (batch_size, num_tokens))
    ids_shuffle = jnp.argsort(noise, axis=1).astype(jnp.int32)
    # Keep the visible tokens in raster order (nicer to inspect; same set).
    ids_shuffle = jnp.concatenate(
        [jnp.sort(ids_shuffle[:, :keep], axis=1), ids_shuffle[:, keep:]], 1)
  return masking_from_shuffle(ids_shuffle, keep)


def masking_from_shuffle(ids_shuffle: jax.Array, keep: int):
  """(keep_idx [B,K], mask [B,N], ids_restore [B,N]) from a permutation."""
  ids_restore = jnp.argsort(ids_shuffle, axis=1).astype(jnp.int32)
  mask = ids_restore >= keep
  return ids_shuffle[:, :keep], mask, ids_restore


def select_tokens(module: nn.Module, batch_size: int, num_tokens: int, *,
                  mask_ratio: float, mask: Optional[Any] = None):
  """The visible-token selection shared by the pretraining models.

  Args:
    module: the calling flax module (its 'masking' rng stream is used for
      random masking when some tokens are hidden).
    batch_size: B.
    num_tokens: N = T * L.
    mask_ratio: fraction hidden when `mask` is None.
    mask: optional concrete bool [B, N] (True = hidden, same count per row).

  Returns:
    (keep_idx int32 [B, K], mask bool [B, N], ids_restore int32 [B, N]).

  Raises:
    ValueError: if `mask` is not [B, N].
  """
  if mask is not None:
    mask = np.asarray(mask)
    if mask.shape != (batch_size, num_tokens):
      raise ValueError(
          f'mask: expected bool [{batch_size}, {num_tokens}], got {mask.shape}')
    return masking_from_mask(mask)
  rng = (module.make_rng('masking')
         if num_visible(num_tokens, mask_ratio) < num_tokens else None)
  return random_masking(rng, batch_size, num_tokens, mask_ratio)


def masking_from_mask(mask: Any):
  """Masking tuple from a given bool mask [B, N] (True = hidden).

  The mask must be concrete (numpy) and hide the same count in every row.
  """
  mask = np.asarray(mask)
  if mask.ndim != 2 or mask.dtype != np.bool_:
    raise ValueError(f'mask: expected bool [B, N], got {mask.dtype} '
                     f'{mask.shape}')
  counts = (~mask).sum(1)
  if counts.min() != counts.max() or counts.min() < 1:
    raise ValueError(
        'mask: every row must keep the same number (>= 1) of tokens, got '
        f'visible counts {sorted(set(counts.tolist()))}')
  ids_shuffle = np.argsort(mask, axis=1, kind='stable').astype(np.int32)
  return masking_from_shuffle(jnp.asarray(ids_shuffle), int(counts[0]))


class MlpBlock(nn.Module):
  """Dense(mlp_dim) -> GELU -> Dense(in_dim), with dropout."""
  mlp_dim: int
  dropout: float = 0.
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, *, train: bool) -> jax.Array:
    init = nn.initializers.xavier_uniform()
    y = nn.Dense(self.mlp_dim, kernel_init=init, dtype=self.dtype,
                 name='fc1')(x)
    y = nn.gelu(y, approximate=False)
    y = nn.Dropout(self.dropout)(y, deterministic=not train)
    y = nn.Dense(x.shape[-1], kernel_init=init, dtype=self.dtype,
                 name='fc2')(y)
    return nn.Dropout(self.dropout)(y, deterministic=not train)


class Encoder1DBlock(nn.Module):
  """Pre-LN transformer block: x + MHSA(LN(x)); x + MLP(LN(x)).

  Attributes:
    attention: 'xla' | 'cudnn' | 'blockwise' | 'auto' (models/attention.py).
    dtype: compute dtype (parameters stay float32).
  """
  num_heads: int
  mlp_dim: int
  dropout: float = 0.
  attention: str = 'xla'
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, mask: Any = None, bias: Any = None,
               train: bool = False) -> jax.Array:
    """x [B, S, D]; mask bool broadcastable to [B, heads, S, S] (True =
    attend) or an attention.CausalMask; bias float broadcastable to
    [B, heads, S, S] or an attention.QueryOnTokenBias, added to the
    attention logits."""
    y = nn.LayerNorm(epsilon=LN_EPS, dtype=self.dtype, name='norm1')(x)
    y = nn.MultiHeadDotProductAttention(
        num_heads=self.num_heads, use_bias=True, dtype=self.dtype,
        kernel_init=nn.initializers.xavier_uniform(),
        attention_fn=attention_lib.attention_fn(self.attention, mask, bias),
        dropout_rate=0., deterministic=True, name='attn')(y, y)
    x = x + nn.Dropout(self.dropout)(y, deterministic=not train)
    y = nn.LayerNorm(epsilon=LN_EPS, dtype=self.dtype, name='norm2')(x)
    return x + MlpBlock(self.mlp_dim, self.dropout, dtype=self.dtype,
                        name='mlp')(y, train=train)


# model.remat: what each transformer block keeps for the backward pass.
# 'save_dots' keeps the outputs of the weight matmuls (no batch dimensions),
# so attention scores and elementwise ops are recomputed.
REMAT_POLICIES = {
    'none': None,
    'full': jax.checkpoint_policies.nothing_saveable,
    'save_dots': jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
}


def block_class(remat: str) -> type:
  """Encoder1DBlock, or it wrapped in `nn.remat` with a named policy."""
  if remat not in REMAT_POLICIES:
    raise ValueError(
        f'model.remat: expected one of {sorted(REMAT_POLICIES)}, got '
        f'{remat!r}')
  if remat == 'none':
    return Encoder1DBlock
  # static_argnums counts self: (self, x, mask, bias, train).
  return nn.remat(Encoder1DBlock, policy=REMAT_POLICIES[remat],
                  static_argnums=(4,))


class Transformer(nn.Module):
  """`depth` blocks then a final LayerNorm ('norm'). x: [B, S, D].

  attention, remat ('none' | 'full' | 'save_dots') and dtype apply to every
  block; the output is float32. scan_layers runs the blocks as one
  `lax.scan` over layers (models/layer_scan.py; same parameters and values,
  one layer's rematerialised activations live at a time).
  """
  depth: int
  num_heads: int
  mlp_dim: int
  dropout: float = 0.
  attention: str = 'xla'
  remat: str = 'none'
  dtype: Any = jnp.float32
  scan_layers: bool = False

  @nn.compact
  def __call__(self, x: jax.Array, mask: Any = None, *,
               train: bool, bias: Any = None) -> jax.Array:
    x = x.astype(self.dtype)
    names = [f'block{i:02d}' for i in range(self.depth)]
    if self.scan_layers and self.depth and not self.is_initializing():
      block = Encoder1DBlock(self.num_heads, self.mlp_dim, self.dropout,
                             self.attention, self.dtype, parent=None)
      params = self.variables['params']
      key = (self.make_rng('dropout') if train and self.dropout > 0
             else None)
      x = layer_scan.scan_blocks(
          block, [params[n] for n in names], x, (mask, bias, train),
          policy=REMAT_POLICIES[self.remat], remat=self.remat != 'none',
          dropout_key=key)
    else:   # init always unrolls: it creates the per-layer parameters
      block = block_class(self.remat)
      for name in names:
        x = block(self.num_heads, self.mlp_dim, self.dropout, self.attention,
                  self.dtype, name=name)(x, mask, bias, train)
    return nn.LayerNorm(epsilon=LN_EPS, name='norm')(x.astype(jnp.float32))


class VideoEncoder(nn.Module):
  """ViT video encoder over frame-level p x p patches.

  Attributes:
    image_size: S (square frames).
    patch_size: p (S divisible by p); L = (S / p)**2 tokens per frame.
    num_frames: T.
    width, depth, num_heads, mlp_dim: transformer sizes.
    time_embedding: 'learnable' | 'sincos' (see TimeEmbedding).
    dropout: dropout rate in the blocks.
    positions: 'sincos' (fixed 2-D sin-cos + time_embedding, no cls token)
      or 'cls_tables' (the authors' stored tables and cls token,
      models/position_tables.py; time_embedding is then unused).
  """
  image_size: int
  patch_size: int
  num_frames: int
  width: int
  depth: int
  num_heads: int
  mlp_dim: int
  time_embedding: str = 'learnable'
  dropout: float = 0.
  attention: str = 'xla'
  remat: str = 'none'
  dtype: Any = jnp.float32
  scan_layers: bool = False
  positions: str = 'sincos'

  @property
  def grid(self) -> int:
    return self.image_size // self.patch_size

  def _tables(self) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(cls [D], spatial [L, D], time [T, D]) of 'cls_tables'."""
    return position_tables.ClsPositionTables(
        self.num_frames, self.grid, self.width, name='position_tables')()

  def embed(self, video: jax.Array,
            tables: Optional[tuple[jax.Array, ...]] = None) -> jax.Array:
    """[B,T,S,S,3] in [0,1] -> tokens + embeddings, [B, T*L, D].

    `tables`: the 'cls_tables' arrays when the caller has them (built here
    otherwise).
    """
    if self.positions not in position_tables.ENCODER_POSITIONS:
      raise ValueError(
          f'model.encoder_positions: expected one of '
          f'{position_tables.ENCODER_POSITIONS}, got {self.positions!r}')
    if self.image_size % self.patch_size:
      raise ValueError(
          f'patch_size: must divide image_size {self.image_size}, got '
          f'{self.patch_size}')
    check_video(video, self.num_frames, self.image_size)
    b, t = video.shape[:2]
    x = imagenet_normalize(video.astype(jnp.float32))
    x = x.reshape((b * t,) + x.shape[2:])
    x = nn.Conv(self.width, (self.patch_size,) * 2,
                strides=(self.patch_size,) * 2, padding='VALID',
                kernel_init=nn.initializers.xavier_uniform(),
                name='patch_embed')(x)                       # [BT, g, g, D]
    x = x.reshape(b, t, self.grid * self.grid, self.width)
    if self.positions == 'cls_tables':
      _, pos, time = tables if tables is not None else self._tables()
    else:
      pos = jnp.asarray(sincos_2d(self.grid, self.grid, self.width))
      time = TimeEmbedding(self.num_frames, self.width, self.time_embedding,
                           name='time_embed')()
    x = x + pos[None, None] + time[None, :, None]
    return x.reshape(b, t * self.grid * self.grid, self.width)

  @nn.compact
  def __call__(self, video: jax.Array, keep_idx: Optional[jax.Array] = None,
               *, train: bool = False) -> jax.Array:
    """Encodes the visible tokens.

    Args:
      video: float32 [B, T, S, S, 3] in [0, 1].
      keep_idx: int [B, K] indices into the T*L tokens to encode; None = all.
      train: enables dropout.

    Returns:
      float32 [B, K, D] (K = T*L when keep_idx is None), after the final
      LayerNorm, in the order of keep_idx ('cls_tables': the cls token runs
      first through the blocks and is dropped after the LayerNorm).
    """
    tables = self._tables() if self.positions == 'cls_tables' else None
    x = self.embed(video, tables)
    if keep_idx is not None:
      x = jnp.take_along_axis(x, keep_idx[..., None], axis=1)
    if tables is not None:
      cls = jnp.broadcast_to(tables[0], (x.shape[0], 1, self.width))
      x = jnp.concatenate([cls.astype(x.dtype), x], 1)
    x = Transformer(self.depth, self.num_heads, self.mlp_dim, self.dropout,
                    self.attention, self.remat, self.dtype,
                    self.scan_layers, name='transformer')(x, train=train)
    return x if tables is None else x[:, 1:]


def make_encoder(config: Any, name: str = 'encoder') -> VideoEncoder:
  """The VideoEncoder for a model config (variant, sizes, time embedding)."""
  sizes = decode_variant(config.variant)
  return VideoEncoder(
      image_size=config.image_size, patch_size=config.patch_size,
      num_frames=config.num_frames, width=sizes['width'],
      depth=sizes['depth'], num_heads=sizes['num_heads'],
      mlp_dim=sizes['mlp_dim'], time_embedding=config.time_embedding,
      dropout=config.dropout, name=name,
      positions=config.encoder_positions, **block_options(config))


COMPUTE_DTYPES = ('float32', 'bfloat16', 'float16')
# model.scan_layers: which transformers run their blocks as one lax.scan
# (models/layer_scan.py). The decoder's [K + T*n, dec] activations are what
# remat'd unrolled blocks keep live all at once; the encoder's few visible
# tokens are not, and its scan would stack (copy) its parameters.
SCAN_LAYERS = ('none', 'decoder', 'all')


def block_options(config: Any, part: str = 'encoder') -> dict[str, Any]:
  """attention, remat, dtype and scan_layers of the `part` ('encoder' |
  'decoder') transformer's blocks from a model config (`model.attention`,
  `model.remat`, `model.dtype`, `model.scan_layers` in SCAN_LAYERS)."""
  dtype = config.dtype
  if dtype not in COMPUTE_DTYPES:
    raise ValueError(
        f'model.dtype: expected one of {COMPUTE_DTYPES}, got {dtype!r}')
  name = config.attention
  if name not in attention_lib.ATTENTIONS:
    raise ValueError(f'model.attention: expected one of '
                     f'{attention_lib.ATTENTIONS}, got {name!r}')
  block_class(config.remat)   # validates
  scan = config.scan_layers
  if scan not in SCAN_LAYERS:
    raise ValueError(
        f'model.scan_layers: expected one of {SCAN_LAYERS}, got {scan!r}')
  return dict(attention=name, remat=config.remat,
              dtype=jnp.dtype(dtype), scan_layers=scan in ('all', part))
