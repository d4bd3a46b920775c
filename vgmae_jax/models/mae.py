"""What the two masked video autoencoders share (Video-GMAE, pixel MAE).

`MaskedAutoencoder` is the base of `vgmae.Model` and `pixel_mae.Model`: the
encoder (`vit.make_encoder` on frame-level patches), the decoder embedding
of the visible tokens (Dense, encoder width -> decoder width), the learnable
mask token [dec], the decoder Transformer (the variant's decoder depth,
heads and MLP width; `vit.decode_variant`), `encode` (unmasked tokens) and
`encode_visible` (check the video, pick the visible tokens, encode them).
A subclass calls `super().setup()` first and then adds its own decoder
inputs and heads; the parameter names ('encoder', 'decoder_embed',
'mask_token', 'decoder') and their initialisation are the models' own.
"""
from typing import Any, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from vgmae_jax.models import vit


def shuffle_visible(keep_idx: jax.Array, ids_restore: jax.Array,
                    seed: int) -> tuple[jax.Array, jax.Array]:
  """Reorders the visible tokens by a fixed permutation (`token_shuffle_seed`).

  The K visible tokens of every clip are put in the order
  `numpy.random.default_rng(seed).permutation(K)` of their raster order
  (the same permutation for every clip and call); the hidden tokens keep
  their places after them. The authors' `random_masking` shuffles the tokens
  with fresh noise at every call, also at mask ratio 0; with a token-level
  causal decoder (`causal_decoder`) the output depends on that order, so it
  is made explicit here: raster order by default (seed < 0, nothing done).

  Args:
    keep_idx: int [B, K] visible token indices (raster order).
    ids_restore: int [B, N] each token's position in [visible ; hidden].
    seed: the permutation's seed (>= 0).

  Returns:
    (keep_idx [B, K], ids_restore [B, N]) in the new order.
  """
  k = keep_idx.shape[1]
  perm = np.random.default_rng(seed).permutation(k)
  # Position p of the old order moves to inverse[p]; hidden ones stay.
  table = np.concatenate([np.argsort(perm), np.arange(k, ids_restore.shape[1])])
  return (keep_idx[:, perm],
          jnp.asarray(table, ids_restore.dtype)[ids_restore])


class MaskedAutoencoder(nn.Module):
  """Encoder + decoder trunk; `config` is `config.model`.

  Config fields used here: variant, image_size, patch_size, num_frames,
  time_embedding, encoder_positions, token_shuffle_seed, dropout and the
  block options (`vit.block_options`).
  """
  config: Any

  def setup(self):
    cfg = self.config
    sizes = vit.decode_variant(cfg.variant)
    dec = sizes['decoder_width']
    self.encoder = vit.make_encoder(cfg)
    self.decoder_embed = nn.Dense(
        dec, kernel_init=nn.initializers.xavier_uniform())
    self.mask_token = self.param(
        'mask_token', nn.initializers.normal(0.02), (dec,))
    self.decoder = vit.Transformer(
        sizes['decoder_depth'], sizes['decoder_num_heads'],
        sizes['decoder_mlp_dim'], cfg.dropout,
        **vit.block_options(cfg, 'decoder'))

  @property
  def tokens_per_frame(self) -> int:
    """L, the patches of one frame."""
    return (self.config.image_size // self.config.patch_size)**2

  def encode(self, video: jax.Array, *, train: bool = False) -> jax.Array:
    """Unmasked encoder tokens [B, T, L, D] (after the final LayerNorm).

    Args:
      video: float32 [B, T, S, S, 3] in [0, 1].
      train: enables dropout.
    """
    tokens = self.encoder(video, train=train)
    return tokens.reshape(tokens.shape[0], self.config.num_frames,
                          self.tokens_per_frame, -1)

  def encode_visible(self, video: jax.Array, *, train: bool,
                     mask_ratio: Optional[float] = None,
                     mask: Optional[Any] = None
                     ) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """The masked encoder pass both models start their `__call__` with.

    Args:
      video: float32 [B, T, S, S, 3] in [0, 1].
      train: enables dropout.
      mask_ratio: overrides config.mask_ratio (random masking uses the
        'masking' rng stream when some tokens are hidden).
      mask: optional concrete bool [B, T*L] (True = hidden).

    Returns:
      (visible [B, K, D] encoder outputs, keep_idx int32 [B, K] (raster
       order, or `shuffle_visible`'s when token_shuffle_seed >= 0),
       mask bool [B, T*L], ids_restore int32 [B, T*L]).
    """
    cfg = self.config
    vit.check_video(video, cfg.num_frames, cfg.image_size)
    keep_idx, mask, ids_restore = vit.select_tokens(
        self, video.shape[0], cfg.num_frames * self.tokens_per_frame,
        mask=mask,
        mask_ratio=cfg.mask_ratio if mask_ratio is None else mask_ratio)
    if cfg.token_shuffle_seed >= 0:
      keep_idx, ids_restore = shuffle_visible(keep_idx, ids_restore,
                                              cfg.token_shuffle_seed)
    visible = self.encoder(video, keep_idx, train=train)
    return visible, keep_idx, mask, ids_restore
