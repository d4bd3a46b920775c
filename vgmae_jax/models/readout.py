"""Cross-attention point-tracking readout (paper section 5).

Conventions (normalised coordinates, all in [0, 1]):
  * Queries [B, Q, 3] are (t, y, x) with t_norm = t / (T - 1) (0 when T == 1,
    so the first frame is 0 and the last is 1) and y_norm = y / H,
    x_norm = x / W, where (x, y) are raster pixel coordinates (pixel (i, j)
    has its centre at (j + 0.5, i + 0.5)). `normalize_queries` converts.
  * Output tracks [B, Q, T, 2] are (x, y) normalised the same way
    (x_pixels = x_norm * W); `tracks_to_pixels` converts.

Architecture: encoder tokens [B, T, L, D] -> LayerNorm + learnable temporal
embedding [T, D]; queries -> fixed random Fourier features (64 = 32 sin +
32 cos of 2 pi q B, B [3, 32] ~ N(0, fourier_scale^2) from a fixed seed) ->
Dense(D), repeated over the T frames + learnable query temporal embedding,
LayerNorm; one 16-head cross-attention of the Q * T query tokens on all
T * L tokens, residual; residual MLP (LayerNorm, 4D, GELU); Dense(3):
the first two give (x, y), the third is the occlusion logit.

Position head (`position_head`): 'absolute' (the authors' code) = sigmoid of
the two outputs, a position in [0, 1]; 'offset' = the query's own (x, y)
plus the two outputs, a displacement from the query (unbounded); its
final Dense starts at zero, so an untrained head predicts zero motion
exactly instead of pulling every track toward the image centre.

Two more options (defaults = the paper's single block, Fourier-only queries):
  * `num_blocks` > 1: that many (cross-attention, residual MLP) blocks, each
    with its own weights (block 0 keeps the names of the single block, so
    one-block checkpoints load unchanged).
  * `query_token=True`: the query also carries the content under it: the
    normalised tokens of its frame, bilinearly sampled at its (x, y) on the
    token grid (patch centres, edge-clamped), projected by Dense(D) and
    added to the Fourier embedding, so cross-attention can match the
    query's appearance in the other frames.
  * `frame_tokens=True`: the query token of output frame t also carries
    frame t's normalised tokens at the query's (x, y) (sampled as for
    `query_token`), projected by Dense(D) ('frame_token_proj'), so the
    readout can read the encoder's local motion where the content sits.

The authors' released finetuned readout (`CrossAttentionReadout`,
docs/authors_weights.md) differs in six places, each a field (defaults =
the layout above):
  * `fourier_form='octaves'`: per query coordinate c (t, y, x) the
    fourier_dim / 2 = K octave bands f_k = 2^k pi (float32), features
    [sin(c f_0..f_{K-1}), cos(c f_0..f_{K-1})] per coordinate, coordinates
    concatenated in (t, y, x) order: 3 * fourier_dim features.
  * `query_time='frames'`: the t fed to the Fourier features is the frame
    index in the window (round(t_norm * (T - 1))), not t / (T - 1).
  * `query_hidden` > 0: Fourier features -> Dense(query_hidden, named
    'query_hidden') -> Dense(D) ('query_proj'), no activation between.
  * `token_embed='token'`: a learnable embedding per token
    ('token_pos_embed' [T * L, D], token order t * L + l) instead of one per
    frame ('token_time_embed' [T, D]).
  * `norm_eps`: the LayerNorms' epsilon (torch's default 1e-5 there).
  * `mlp_residual=False`: after the cross-attention residual the MLP output
    replaces the query (x = MLP(x), no LayerNorm before it).
"""
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from vgmae_jax.models import attention as attention_lib
from vgmae_jax.models import vit

POSITION_HEADS = ('absolute', 'offset')
FOURIER_FORMS = ('gaussian', 'octaves')
QUERY_TIMES = ('normalized', 'frames')
TOKEN_EMBEDS = ('frame', 'token')


def normalize_queries(query_points: jax.Array, num_frames: int, height: int,
                      width: int) -> jax.Array:
  """(t, y, x) in frames / raster pixels [..., 3] -> normalised [0, 1]."""
  t_scale = 1. / max(num_frames - 1, 1)
  scale = jnp.asarray([t_scale, 1. / height, 1. / width], jnp.float32)
  return jnp.asarray(query_points, jnp.float32) * scale


def tracks_to_pixels(tracks: jax.Array, height: int,
                     width: int) -> jax.Array:
  """Normalised (x, y) tracks [..., 2] -> raster pixels."""
  return tracks * jnp.asarray([width, height], tracks.dtype)


def fourier_matrix(fourier_dim: int, scale: float) -> np.ndarray:
  """Fixed Gaussian projection [3, fourier_dim / 2] (seed 0)."""
  if fourier_dim % 2:
    raise ValueError(f'fourier_dim: expected an even number, got {fourier_dim}')
  rng = np.random.default_rng(0)
  return (rng.standard_normal((3, fourier_dim // 2)) * scale).astype(
      np.float32)


def octave_features(coords: jax.Array, num_bands: int) -> jax.Array:
  """`fourier_form='octaves'`: [..., C] -> [..., C * 2 * num_bands].

  Feature c * 2K + k is sin(coords_c * f_k) and c * 2K + K + k is
  cos(coords_c * f_k), f_k = 2^k * float32(pi), products in float32.
  """
  freqs = (2.0**np.arange(num_bands)).astype(np.float32) * np.float32(np.pi)
  x = coords.astype(jnp.float32)[..., None] * jnp.asarray(freqs)
  feats = jnp.concatenate([jnp.sin(x), jnp.cos(x)], -1)     # [..., C, 2K]
  return feats.reshape(feats.shape[:-2] + (-1,))


def sample_query_tokens(tokens: jax.Array, queries: jax.Array) -> jax.Array:
  """Tokens under each query: [B, T, L, D] x [B, Q, 3] -> [B, Q, D].

  The L = g * g tokens of a frame sit at patch centres ((j + 0.5) / g in
  normalised x, likewise y). A query (t, y, x) in [0, 1] reads its frame
  round(t * (T - 1)) bilinearly at (x * g - 0.5, y * g - 0.5) on that grid,
  clamped to the edge patches.
  """
  b, t, l, d = tokens.shape
  g = int(round(l ** 0.5))
  if g * g != l:
    raise ValueError(f'tokens: expected a square token grid, got L = {l}')
  frame = jnp.clip(jnp.round(queries[..., 0] * (t - 1)), 0, t - 1).astype(
      jnp.int32)                                              # [B, Q]
  flat = tokens.reshape(b, t * l, d)
  fy = jnp.clip(queries[..., 1] * g - 0.5, 0.0, g - 1.0)
  fx = jnp.clip(queries[..., 2] * g - 0.5, 0.0, g - 1.0)
  y0 = jnp.clip(jnp.floor(fy).astype(jnp.int32), 0, max(g - 2, 0))
  x0 = jnp.clip(jnp.floor(fx).astype(jnp.int32), 0, max(g - 2, 0))
  y1, x1 = jnp.minimum(y0 + 1, g - 1), jnp.minimum(x0 + 1, g - 1)
  wy, wx = (fy - y0)[..., None], (fx - x0)[..., None]

  def at(yi, xi):  # one token per query, gathered from [B, T * L, D]
    index = frame * l + yi * g + xi                           # [B, Q]
    return jnp.take_along_axis(flat, index[..., None], axis=1)  # [B, Q, D]

  return ((1 - wy) * ((1 - wx) * at(y0, x0) + wx * at(y0, x1))
          + wy * ((1 - wx) * at(y1, x0) + wx * at(y1, x1)))


class Readout(nn.Module):
  """The tracking readout head.

  Attributes:
    num_frames: T of the token grid.
    num_heads: cross-attention heads (16, the paper); D % num_heads == 0.
    fourier_dim: Fourier feature count (64).
    fourier_scale: stddev of the Fourier frequencies (cycles per unit).
    mlp_ratio: MLP hidden = mlp_ratio * D.
    attention: the cross-attention implementation (models/attention.py).
    position_head: 'absolute' or 'offset' (module docstring).
    num_blocks: cross-attention + MLP blocks (1, the paper).
    query_token: add the sampled token under the query (module docstring).
    frame_tokens: add each output frame's token at the query's (x, y).
    fourier_form, query_time, query_hidden, token_embed, norm_eps,
      mlp_residual: the authors' layout switches (module docstring).
  """
  num_frames: int
  num_heads: int = 16
  fourier_dim: int = 64
  fourier_scale: float = 10.
  mlp_ratio: int = 4
  attention: str = 'xla'
  position_head: str = 'absolute'
  num_blocks: int = 1
  query_token: bool = False
  frame_tokens: bool = False
  fourier_form: str = 'gaussian'
  query_time: str = 'normalized'
  query_hidden: int = 0
  token_embed: str = 'frame'
  norm_eps: float = vit.LN_EPS
  mlp_residual: bool = True

  def _check_options(self) -> None:
    """ValueError naming the field for an unknown choice."""
    for field, value, choices in (
        ('position_head', self.position_head, POSITION_HEADS),
        ('fourier_form', self.fourier_form, FOURIER_FORMS),
        ('query_time', self.query_time, QUERY_TIMES),
        ('token_embed', self.token_embed, TOKEN_EMBEDS)):
      if value not in choices:
        raise ValueError(f'readout.{field}: expected one of {choices}, got '
                         f'{value!r}')

  def _query_features(self, queries: jax.Array) -> jax.Array:
    """Fourier features of the normalised (t, y, x) queries [B, Q, 3]."""
    coords = queries.astype(jnp.float32)
    if self.query_time == 'frames':
      frames = jnp.round(coords[..., :1] * max(self.num_frames - 1, 1))
      coords = jnp.concatenate([frames, coords[..., 1:]], -1)
    if self.fourier_form == 'octaves':
      return octave_features(coords, self.fourier_dim // 2)
    proj = jnp.asarray(fourier_matrix(self.fourier_dim, self.fourier_scale))
    angles = 2 * jnp.pi * coords @ proj                      # [B, Q, F/2]
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], -1)

  @nn.compact
  def __call__(self, tokens: jax.Array, queries: jax.Array, *,
               train: bool = False) -> dict[str, jax.Array]:
    """Predicts tracks for normalised queries.

    Args:
      tokens: float [B, T, L, D] encoder tokens.
      queries: float [B, Q, 3] (t, y, x) normalised to [0, 1] (module doc).
      train: unused (no dropout); kept for a uniform signature.

    Returns:
      {'tracks': [B, Q, T, 2] (x, y) normalised, 'occlusion_logit':
       [B, Q, T], 'occlusion': [B, Q, T] probability (1 = occluded)}.
    """
    del train
    if tokens.ndim != 4 or tokens.shape[1] != self.num_frames:
      raise ValueError(
          f'tokens: expected [B, {self.num_frames}, L, D], got {tokens.shape}')
    b, t, l, d = tokens.shape
    if queries.ndim != 3 or queries.shape[0] != b or queries.shape[2] != 3:
      raise ValueError(
          f'queries: expected [{b}, Q, 3] (t, y, x) in [0, 1], got '
          f'{queries.shape}')
    self._check_options()
    if d % self.num_heads:
      raise ValueError(
          f'tokens: width {d} must be divisible by num_heads {self.num_heads}')
    if int(self.num_blocks) < 1:
      raise ValueError(f'num_blocks: expected >= 1, got {self.num_blocks}')
    init = nn.initializers.normal(0.02)
    eps = self.norm_eps
    normed = nn.LayerNorm(epsilon=eps, name='token_norm')(tokens)
    if self.token_embed == 'token':
      kv = normed.reshape(b, t * l, d) + self.param(
          'token_pos_embed', init, (t * l, d))
    else:
      kv = normed + self.param('token_time_embed', init, (t, d))[None, :,
                                                                 None]
    kv = kv.reshape(b, t * l, d)

    feats = self._query_features(queries)
    if self.query_hidden:
      feats = nn.Dense(self.query_hidden, name='query_hidden')(feats)
    q = nn.Dense(d, name='query_proj')(feats)               # [B, Q, D]
    if self.query_token:
      q = q + nn.Dense(d, name='query_token_proj')(
          sample_query_tokens(normed, queries))
    q = q[:, :, None] + self.param('query_time_embed', init, (t, d))
    if self.frame_tokens:  # [B, Q, T, D]: frame f's token at the query
      times = jnp.arange(t, dtype=jnp.float32) / max(t - 1, 1)
      per_frame = jnp.stack([
          sample_query_tokens(normed, queries.at[..., 0].set(times[f]))
          for f in range(t)], axis=2)
      q = q + nn.Dense(d, name='frame_token_proj')(per_frame)
    q = nn.LayerNorm(epsilon=eps, name='query_norm')(q)
    num_q = q.shape[1]
    q = q.reshape(b, num_q * t, d)

    x = q
    for i in range(int(self.num_blocks)):
      suffix = f'_{i}' if i else ''
      y = x if i == 0 else nn.LayerNorm(epsilon=eps,
                                        name=f'query_norm{suffix}')(x)
      x = x + nn.MultiHeadDotProductAttention(
          num_heads=self.num_heads,
          kernel_init=nn.initializers.xavier_uniform(),
          attention_fn=attention_lib.attention_fn(self.attention),
          name=f'cross_attention{suffix}')(y, kv)
      mlp = vit.MlpBlock(self.mlp_ratio * d, name=f'mlp{suffix}')
      if self.mlp_residual:
        x = x + mlp(nn.LayerNorm(epsilon=eps, name=f'mlp_norm{suffix}')(x),
                    train=False)
      else:
        x = mlp(x, train=False)
    # 'offset': the head starts at zero, so the untrained readout predicts
    # zero motion exactly (not a random displacement of order the frame).
    head_init = (nn.initializers.zeros if self.position_head == 'offset'
                 else nn.linear.default_kernel_init)
    logits = nn.Dense(3, kernel_init=head_init, name='head')(x).reshape(
        b, num_q, t, 3)
    if self.position_head == 'offset':  # query (x, y) + displacement
      tracks = queries[:, :, None, 2:0:-1].astype(jnp.float32) + logits[
          ..., :2]
    else:
      tracks = jax.nn.sigmoid(logits[..., :2])
    return {
        'tracks': tracks,
        'occlusion_logit': logits[..., 2],
        'occlusion': jax.nn.sigmoid(logits[..., 2]),
    }


class TrackingModel(nn.Module):
  """Encoder (no masking) + Readout, for frozen or finetuned tracking.

  The encoder's parameters live under 'encoder', the same subtree as in
  vgmae.Model and pixel_mae.Model, so a pretraining checkpoint's
  params['encoder'] can be copied in directly.

  Attributes:
    config: `config.model` of the pretrained model (variant, image_size,
      patch_size, num_frames, time_embedding, dropout).
    frozen: stop gradients at the encoder tokens (`jax.lax.stop_gradient`;
      the trainer should also mask the optimiser so weight decay does not
      move the encoder).
    num_heads, fourier_dim, fourier_scale, position_head, num_blocks,
      query_token, frame_tokens, fourier_form, query_time, query_hidden,
      token_embed, norm_eps, mlp_residual: Readout settings.
  """
  config: Any
  frozen: bool = True
  num_heads: int = 16
  fourier_dim: int = 64
  fourier_scale: float = 10.
  position_head: str = 'absolute'
  num_blocks: int = 1
  query_token: bool = False
  frame_tokens: bool = False
  fourier_form: str = 'gaussian'
  query_time: str = 'normalized'
  query_hidden: int = 0
  token_embed: str = 'frame'
  norm_eps: float = vit.LN_EPS
  mlp_residual: bool = True

  def setup(self):
    self.encoder = vit.make_encoder(self.config)
    self.readout = Readout(
        self.config.num_frames, self.num_heads, self.fourier_dim,
        self.fourier_scale,
        attention=vit.block_options(self.config)['attention'],
        position_head=self.position_head, num_blocks=self.num_blocks,
        query_token=self.query_token, frame_tokens=self.frame_tokens,
        fourier_form=self.fourier_form,
        query_time=self.query_time, query_hidden=self.query_hidden,
        token_embed=self.token_embed, norm_eps=self.norm_eps,
        mlp_residual=self.mlp_residual)

  def encode(self, video: jax.Array, *, train: bool = False) -> jax.Array:
    """Encoder tokens [B, T, L, D] for video [B, T, S, S, 3] in [0, 1]."""
    tokens = self.encoder(video, train=train)
    grid = self.config.image_size // self.config.patch_size
    return tokens.reshape(tokens.shape[0], self.config.num_frames,
                          grid * grid, -1)

  def __call__(self, video: jax.Array, queries: jax.Array, *,
               train: bool = False) -> dict[str, jax.Array]:
    """Tracks for video [B,T,S,S,3] in [0,1], queries [B,Q,3] normalised.

    Returns the Readout dict ('tracks' [B,Q,T,2] normalised (x, y),
    'occlusion_logit' and 'occlusion' [B,Q,T]).
    """
    tokens = self.encode(video, train=train and not self.frozen)
    if self.frozen:
      tokens = jax.lax.stop_gradient(tokens)
    return self.readout(tokens, queries, train=train)
