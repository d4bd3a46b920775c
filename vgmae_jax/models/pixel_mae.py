"""Pixel-reconstruction MAE baseline (MAE-ST style, paper Table 1).

Same encoder as Video-GMAE (vit.VideoEncoder on frame-level patches, same
masking). Decoder: Dense(enc -> dec) of the visible tokens, mask tokens
re-inserted at the hidden positions (unshuffle), + decoder spatial sin-cos
and time embeddings, decoder blocks + LayerNorm, Dense(dec -> p * p * 3).

Targets are the ImageNet-normalised input patches, flattened in (row in
patch, column in patch, RGB) order, optionally normalised per patch
(`norm_pix_loss`, MAE's per-patch mean/variance). The loss
(`losses.LOSSES['pixel_mae']`) averages only over hidden tokens.
"""
from typing import Any, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp

from vgmae_jax.models import mae
from vgmae_jax.models import vit


def patchify(video: jax.Array, patch_size: int) -> jax.Array:
  """[B, T, S, S, C] -> [B, T * L, p * p * C] (frame-major, raster patches)."""
  b, t, h, w, c = video.shape
  p = patch_size
  x = video.reshape(b, t, h // p, p, w // p, p, c)
  x = x.transpose(0, 1, 2, 4, 3, 5, 6)
  return x.reshape(b, t * (h // p) * (w // p), p * p * c)


def unpatchify(patches: jax.Array, num_frames: int, image_size: int,
               patch_size: int) -> jax.Array:
  """Inverse of `patchify`: [B, T * L, p * p * C] -> [B, T, S, S, C]."""
  b = patches.shape[0]
  p, g = patch_size, image_size // patch_size
  c = patches.shape[-1] // (p * p)
  x = patches.reshape(b, num_frames, g, g, p, p, c)
  x = x.transpose(0, 1, 2, 4, 3, 5, 6)
  return x.reshape(b, num_frames, image_size, image_size, c)


def to_pixels(patches: jax.Array) -> jax.Array:
  """Un-normalises ImageNet-normalised patches [..., p*p*3] to [0, 1] RGB."""
  shape = patches.shape
  x = patches.reshape(shape[:-1] + (-1, 3))
  x = x * jnp.asarray(vit.IMAGENET_STD) + jnp.asarray(vit.IMAGENET_MEAN)
  return x.reshape(shape)


class Model(mae.MaskedAutoencoder):
  """Pixel MAE. `config` is `config.model` (configs/pretrain.py).

  Config fields used: variant, image_size, patch_size, num_frames,
  mask_ratio, time_embedding, dropout, norm_pix_loss (default False).
  The encoder, decoder embedding, mask token, decoder and `encode` are
  `mae.MaskedAutoencoder`'s.
  """

  def setup(self):
    super().setup()
    cfg = self.config
    dec = vit.decode_variant(cfg.variant)['decoder_width']
    self.decoder_time_embed = vit.TimeEmbedding(
        cfg.num_frames, dec, cfg.time_embedding)
    self.decoder_pred = nn.Dense(
        cfg.patch_size**2 * 3, kernel_init=nn.initializers.xavier_uniform())

  def __call__(self, video: jax.Array, *, train: bool,
               mask_ratio: Optional[float] = None,
               mask: Optional[Any] = None):
    """Masked encode and patch reconstruction.

    Args:
      video: float32 [B, T, S, S, 3] in [0, 1].
      train: enables dropout (masking applies either way).
      mask_ratio: overrides config.mask_ratio.
      mask: optional concrete bool [B, T*L] (True = hidden).

    Returns:
      (out, aux): out = {'pred': [B, T*L, p*p*3]} (in target space);
      aux = {'mask': bool [B, T*L] True = hidden,
      'target': [B, T*L, p*p*3]}.
    """
    cfg = self.config
    b = video.shape[0]
    num_tokens = cfg.num_frames * self.tokens_per_frame
    visible, _, mask, ids_restore = self.encode_visible(
        video, train=train, mask_ratio=mask_ratio, mask=mask)
    x = self.decoder_embed(visible)                        # [B, K, dec]
    k, dec = x.shape[1:]
    fill = jnp.broadcast_to(self.mask_token, (b, num_tokens - k, dec))
    x = jnp.concatenate([x, fill], 1)
    x = jnp.take_along_axis(x, ids_restore[..., None], axis=1)  # unshuffle
    grid = cfg.image_size // cfg.patch_size
    pos = jnp.asarray(vit.sincos_2d(grid, grid, dec))
    time = self.decoder_time_embed()
    x = x.reshape(b, cfg.num_frames, grid * grid, dec)
    x = (x + pos[None, None] + time[None, :, None]).reshape(b, num_tokens, dec)
    pred = self.decoder_pred(self.decoder(x, train=train))
    target = patchify(vit.imagenet_normalize(video.astype(jnp.float32)),
                      cfg.patch_size)
    if cfg.norm_pix_loss:
      mean = target.mean(-1, keepdims=True)
      var = target.var(-1, keepdims=True)
      target = (target - mean) / jnp.sqrt(var + 1e-6)
    target = jax.lax.stop_gradient(target)
    return {'pred': pred}, {'mask': mask, 'target': target}
