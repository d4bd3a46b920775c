"""Video-GMAE: a masked video autoencoder predicting moving 3-D Gaussians.

Pipeline (paper section 3, "Model"):
  1. ImageNet-normalise the [0, 1] video, embed frame-level p x p patches,
     add the 2-D sin-cos spatial and the time embedding (frame 0: zero).
  2. MAE shuffle, uniform over all T x L tokens; the encoder sees only the
     K = round(T * L * (1 - mask_ratio)) visible tokens (rng stream 'masking').
  3. Decoder input = Dense(enc -> dec)(visible tokens) ++ T x n query tokens
     (frame-major: query t * n + i is Gaussian i of frame t); a query token is
     the shared mask token + a learnable per-query embedding [T * n, dec]
     (init uniform [0, 1), as the authors' code). Masked patch tokens are
     not re-inserted. With `gaussians_per_query` = k > 1 (not in the paper;
     default 1) there are q = n / k queries per frame and each decodes k
     Gaussians (the heads below are k times as wide; Gaussian j * k + s is
     output s of query j): the decoder's cost follows q, not n.
  4. With `causal_decoder`, attention is token-level causal over the whole
     decoder sequence [K visible tokens ; T*n queries] (the authors' decoder
     blocks: `scaled_dot_product_attention(is_causal=True)`): position i
     attends to positions j <= i, so a visible token sees the visible tokens
     before it, and a query sees every visible token and the queries up to
     itself (also those of its own frame). The output then depends on the
     order of the visible tokens (raster order unless
     `token_shuffle_seed` >= 0, `mae.MaskedAutoencoder.encode_visible`).
     Otherwise attention is full (bidirectional, the paper's text).
  5. Heads on the decoder's query outputs (after its final LayerNorm):
     frame 0 -> Dense(dec -> 14, no bias) -> `gaussians.frame0` (rotation
     as `rotation_head` says);
     frames >= 1 -> a separate Dense(dec -> 6, no bias) delta head (mean,
     colour), zero-initialised with `priors.zero_init_delta` so Gaussians
     start static. (The authors apply one shared 14-channel linear to all query
     tokens and ignore the unused channels for t >= 1; the separate head is
     what makes the zero init possible without also zeroing frame 0.)
  6. `gaussians.integrate`, then render every frame with `render.render`
     (camera `make_camera`, white background `BACKGROUND`).
"""
from typing import Any, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp

from vgmae_jax import render
from vgmae_jax.models import attention
from vgmae_jax.models import camera_motion
from vgmae_jax.models import gaussians as gaussians_lib
from vgmae_jax.models import mae
from vgmae_jax.models import vit
from vgmae_jax.models import decoder_priors


def make_camera(model_config: Any) -> 'render.Camera':
  """The render/tracking camera: 90-degree-FOV pinhole at t = (0, 0, tz).

  fx = fy = S / 2 / tan(fov / 2), cx = cy = S / 2, R = I,
  t = (0, 0, camera_tz), S = model_config.image_size.
  """
  size = model_config.image_size
  return render.default_camera(
      height=size, width=size, fov_deg=model_config.camera_fov_deg,
      tz=model_config.camera_tz)


# [3] RGB behind the Gaussians: white, as the paper and the authors' code
# (a white background makes the Gaussians cover the whole frame).
BACKGROUND = (1., 1., 1.)


def background_color() -> jax.Array:
  """`BACKGROUND` as a float32 [3] array."""
  return jnp.asarray(BACKGROUND, jnp.float32)


def render_video(gaussians: dict[str, jax.Array], camera: 'render.Camera',
                 background: jax.Array, **perf_opts) -> dict[str, jax.Array]:
  """Renders Gaussians (docs/conventions.md) for every clip and frame.

  Args:
    gaussians: {'means' [B,T,N,3], 'scales' [B,N,3], 'quats' [B,N,4],
      'opacities' [B,N], 'colors' [B,T,N,3]} in world space.
    camera: render.Camera shared by all clips and frames, or per-frame
      cameras whose fields carry [B, T] leading axes (`model_camera`).
    background: [3] colour behind the Gaussians.
    **perf_opts: passed to render.render (e.g. tile size).

  Returns:
    {'image': [B,T,H,W,3], 'alpha': [B,T,H,W]}.
  """
  def one_frame(means, colors, scales, quats, opacities, cam):
    out = render.render(means, scales, quats, opacities, colors, cam,
                        background, **perf_opts)
    return {'image': out['image'], 'alpha': out['alpha']}

  cam_axis = 0 if render.is_per_frame(camera) else None
  per_frame = jax.vmap(one_frame, in_axes=(0, 0, None, None, None, cam_axis))
  per_clip = jax.vmap(per_frame, in_axes=(0, 0, 0, 0, 0, cam_axis))
  return per_clip(gaussians['means'], gaussians['colors'],
                  gaussians['scales'], gaussians['quats'],
                  gaussians['opacities'], camera)


def model_camera(model_config: Any, aux: dict[str, Any]) -> 'render.Camera':
  """The camera a model output renders with: aux['camera'] (per-frame
  cameras [B, T], `model.camera_motion = 'pose'`) or the shared paper
  camera (`make_camera`)."""
  if 'camera' in aux:
    return aux['camera']
  return make_camera(model_config)


class Model(mae.MaskedAutoencoder):
  """Video-GMAE; `config` is `config.model` (configs/pretrain.py).

  Config fields used: variant, image_size, patch_size, num_frames,
  num_gaussians, gaussians_per_query, mask_ratio, time_embedding, encoder_positions,
  token_shuffle_seed, causal_decoder, rotation_head, delta_mean,
  delta_color, color_delta_form, mean_bound, mean_bound_z,
  delta_mean_bound, scale_max, opacity_bias, camera_fov_deg, camera_tz,
  camera_motion, render_tile_size, dropout, and the small-budget priors
  `priors.*` (models/decoder_priors.py; configs/pretrain.py defines every
  field, off by default): mean_init, zero_init_delta, head_init_scale,
  decoder_pos_embed, decoder_locality (0 = off), query_from_patches,
  color_init ('none' | 'visible' | 'visible_all'), color_init_sigma.

  RNG streams: 'masking' (random masking; not needed for mask_ratio=0 or a
  given mask) and 'dropout' (only when train=True and dropout > 0).
  Parameters: 'encoder' (vit.VideoEncoder), 'decoder_embed', 'mask_token'
  [dec], 'query_embed' [T*q, dec], 'decoder', 'gaussian_head' [dec, 14k],
  'delta_head' [dec, 6k] (q = n / k, k = gaussians_per_query).
  """

  def setup(self):
    super().setup()   # encoder, decoder_embed, mask_token, decoder
    cfg = self.config
    dec = vit.decode_variant(cfg.variant)['decoder_width']
    query_init = nn.initializers.uniform(1.0)     # U[0, 1)
    per_query = cfg.num_gaussians // decoder_priors.num_queries(cfg)
    self.query_embed = self.param(
        'query_embed', query_init,
        (cfg.num_frames * decoder_priors.num_queries(cfg), dec))
    self.gaussian_head = nn.Dense(
        per_query * gaussians_lib.NUM_CHANNELS, use_bias=False,
        kernel_init=nn.initializers.variance_scaling(
            cfg.priors.head_init_scale, 'fan_in', 'truncated_normal'))
    delta_init = (nn.initializers.zeros if cfg.priors.zero_init_delta
                  else nn.initializers.lecun_normal())
    self.delta_head = nn.Dense(
        per_query * gaussians_lib.NUM_DELTA_CHANNELS, use_bias=False,
        kernel_init=delta_init)
    camera_motion.check_option(cfg.camera_motion)
    if cfg.camera_motion == 'pose':
      self.camera_embed = self.param(
          'camera_embed', query_init, (cfg.num_frames - 1, dec))
      self.camera_head = nn.Dense(
          camera_motion.NUM_POSE_CHANNELS, use_bias=False,
          kernel_init=nn.initializers.zeros)

  def _patch_tokens_at_queries(self, tokens: jax.Array,
                               keep_idx: jax.Array) -> jax.Array:
    """[B, T*n, dec]: for query (t, i) the embedded token of the patch under
    Gaussian i's initial grid cell in frame t if that patch is visible, else 0
    (`query_from_patches`, see `query_patch_cells`). keep_idx: int [B, K]."""
    cfg = self.config
    b, _, dim = tokens.shape
    num_tokens = cfg.num_frames * self.tokens_per_frame
    full = jnp.zeros((b, num_tokens, dim), tokens.dtype)
    full = full.at[jnp.arange(b)[:, None], keep_idx].set(tokens)
    return full[:, decoder_priors.query_patch_cells(cfg)]

  def _locality_bias(self, keep_idx: jax.Array) -> attention.QueryOnTokenBias:
    """The decoder's logit bias (see `locality_bias`) for the visible tokens
    keep_idx int [B, K], as a per-block structure: it equals the dense
    [B, heads, K + T*n, K + T*n] array (zero except query rows on token
    columns) but 'blockwise' attention never materialises that array."""
    heads = vit.decode_variant(self.config.variant)['decoder_num_heads']
    # [H, T*n, T*L]
    table = jnp.asarray(decoder_priors.locality_bias(self.config, heads))
    extra = self._num_camera_tokens()
    if extra:  # camera tokens attend without a locality bias
      table = jnp.pad(table, ((0, 0), (0, extra), (0, 0)))
    return attention.QueryOnTokenBias(table, keep_idx)

  def _num_camera_tokens(self) -> int:
    """T - 1 camera query tokens for camera_motion 'pose', else 0."""
    cfg = self.config
    return cfg.num_frames - 1 if cfg.camera_motion == 'pose' else 0

  def decode(self, visible: jax.Array, *, train: bool = False,
             keep_idx: Optional[jax.Array] = None,
             patch_colors: Optional[jax.Array] = None) -> tuple[
                 dict[str, jax.Array], jax.Array, Optional[jax.Array]]:
    """Encoder tokens [B, K, D] -> (G, delta_means [B,T-1,N,3], pose).

    pose: [B, T, 7] per-frame camera poses relative to frame 0
    (`camera_motion.py`; frame 0's are zero) for camera_motion 'pose', else
    None.

    The paper's decoder (section 2.2): embed the visible tokens, append T*n
    learnable queries, run the transformer, read frame 0's queries with the
    Gaussian head and frames 1..T-1's with the delta head, activate and
    integrate the deltas. Each small-budget option (configs/pretrain.py,
    off by default) is one named piece: `_embed` (decoder_pos_embed,
    query_from_patches), `_transformer` (causal_decoder, decoder_locality),
    `_add_color_prior` (color_init) and
    `_activate` (mean_init via `decoder_priors.initial_mean_offset`).

    Args:
      visible: float [B, K, D] encoder outputs of the visible tokens.
      train: enables dropout.
      keep_idx: int [B, K] indices of those tokens among the T*L tokens; used
        by `decoder_pos_embed`, `decoder_locality`, `query_from_patches` and
        `color_init` (None = all T*L tokens in order).
      patch_colors: float [B, K, 3] mean RGB of those tokens' patches; needed
        for `color_init` 'visible' / 'visible_all'.
    """
    cfg = self.config
    b, k = visible.shape[:2]
    if keep_idx is None and self._uses_token_positions():
      keep_idx = decoder_priors.all_if_none(
          None, b, k, cfg.num_frames * self.tokens_per_frame)
    tokens, queries = self._embed(visible, keep_idx)
    if cfg.camera_motion == 'pose':
      cams = jnp.broadcast_to(self.mask_token + self.camera_embed,
                              (b,) + self.camera_embed.shape)
      queries = jnp.concatenate([queries, cams.astype(queries.dtype)], 1)
    x = self._transformer(tokens, queries, keep_idx, train=train)
    pose = None
    if cfg.camera_motion == 'pose':
      x, x_cam = x
      pose = camera_motion.pose_with_frame0(self.camera_head(x_cam))
    raw0, raw_delta = self.gaussian_head(x[:, 0]), self.delta_head(x[:, 1:])
    # [.., q, k * C] -> [.., n, C]: Gaussian j * k + s is output s of query j.
    raw0 = raw0.reshape(b, cfg.num_gaussians, -1)
    raw_delta = raw_delta.reshape(b, cfg.num_frames - 1, cfg.num_gaussians, -1)
    if cfg.priors.color_init != 'none':
      raw0, raw_delta = self._add_color_prior(raw0, raw_delta, keep_idx,
                                              patch_colors)
    gaussians, delta_means = self._activate(raw0, raw_delta)
    return gaussians, delta_means, pose

  def _uses_token_positions(self) -> bool:
    """Whether an option needs each visible token's index (keep_idx)."""
    p = self.config.priors
    return bool(p.decoder_pos_embed or p.decoder_locality
                or p.query_from_patches or p.color_init != 'none')

  def _embed(self, visible: jax.Array, keep_idx: Optional[jax.Array]
             ) -> tuple[jax.Array, jax.Array]:
    """Decoder inputs: tokens [B, K, dec] and queries [B, T*q, dec].

    Queries are mask token + per-query embedding; `decoder_pos_embed` adds
    fixed sin-cos (x, y, t) embeddings to both, `query_from_patches` adds
    the embedded visible token under each query's grid cell.
    """
    cfg = self.config
    queries = self.mask_token + self.query_embed          # [T*q, dec]
    tokens = self.decoder_embed(visible)
    if cfg.priors.decoder_pos_embed:
      token_pos, query_pos = decoder_priors.decoder_position_embeddings(
          cfg, tokens.shape[-1])
      tokens = tokens + jnp.asarray(token_pos)[keep_idx]
      queries = queries + query_pos
    queries = jnp.broadcast_to(queries[None],
                               (tokens.shape[0],) + queries.shape)
    if cfg.priors.query_from_patches:
      queries = queries + self._patch_tokens_at_queries(tokens, keep_idx)
    return tokens, queries

  def _transformer(self, tokens: jax.Array, queries: jax.Array,
                   keep_idx: Optional[jax.Array], *, train: bool
                   ) -> jax.Array:
    """The decoder transformer; returns the query outputs [B, T, q, dec]
    (and, with camera tokens after the Gaussian queries, their outputs
    [B, T-1, dec] as a second value).

    `causal_decoder`: token-level causal attention over [tokens ; queries]
    (`attention.CausalMask`); `decoder_locality` > 0 biases query->token
    attention to nearby patches.
    """
    cfg = self.config
    t, n = cfg.num_frames, decoder_priors.num_queries(cfg)
    b, k = tokens.shape[:2]
    x = jnp.concatenate([tokens, queries], 1)
    mask = attention.CausalMask() if cfg.causal_decoder else None
    bias = (self._locality_bias(keep_idx) if cfg.priors.decoder_locality
            else None)
    x = self.decoder(x, mask, train=train, bias=bias)[:, k:]
    gaussian_out = x[:, :t * n].reshape(b, t, n, -1)
    if self._num_camera_tokens():
      return gaussian_out, x[:, t * n:]
    return gaussian_out

  def _add_color_prior(self, raw0: jax.Array, raw_delta: jax.Array,
                       keep_idx: jax.Array, patch_colors: Optional[jax.Array]
                       ) -> tuple[jax.Array, jax.Array]:
    """`color_init`: colour logits start at nearby visible pixels' colours
    (`decoder_priors.visible_color_prior`); 'visible_all' sets every frame's
    colour through the delta-colour channels."""
    cfg = self.config
    if patch_colors is None:
      raise ValueError("patch_colors: needed for color_init="
                       f"{cfg.priors.color_init!r}")
    all_frames = cfg.priors.color_init == 'visible_all'
    if all_frames and not cfg.delta_color:
      raise ValueError("color_init='visible_all' sets every frame's colour "
                       'and needs delta_color=True (got False); use '
                       "'visible' for frame 0 only")
    prior = decoder_priors.visible_color_prior(
        cfg, patch_colors, keep_idx, all_frames=all_frames)
    if all_frames:  # [B, T, n, 3]; deltas as color_delta_form applies
      form = cfg.color_delta_form
      if form == 'paper':
        step = jnp.diff(prior, axis=1)
      elif form == 'absolute':
        step = prior[:, 1:]
      else:
        step = prior[:, 1:] - prior[:, :1]
      raw_delta = raw_delta.at[..., gaussians_lib.DELTA_COLOR].add(step)
      prior = prior[:, 0]
    raw0 = raw0.at[..., gaussians_lib.COLOR].add(prior)
    return raw0, raw_delta

  def _activate(self, raw0: jax.Array, raw_delta: jax.Array
                ) -> tuple[dict[str, jax.Array], jax.Array]:
    """Head activations and delta integration (models/gaussians.py)."""
    cfg = self.config
    first = gaussians_lib.frame0(
        raw0, mean_bound=decoder_priors.mean_bounds(cfg),
        scale_max=cfg.scale_max,
        opacity_bias=cfg.opacity_bias,
        mean_offset=decoder_priors.initial_mean_offset(cfg),
        rotation=cfg.rotation_head)
    return gaussians_lib.integrate(
        first, raw_delta,
        delta_mean_bound=cfg.delta_mean_bound, delta_mean=cfg.delta_mean,
        delta_color=cfg.delta_color,
        color_delta_form=cfg.color_delta_form)

  def __call__(self, video: jax.Array, *, train: bool,
               mask_ratio: Optional[float] = None,
               mask: Optional[Any] = None) -> tuple[dict[str, jax.Array],
                                                    dict[str, jax.Array]]:
    """Masked encode, decode to Gaussians, render.

    Args:
      video: float32 [B, T, S, S, 3] in [0, 1], T = num_frames,
        S = image_size.
      train: enables dropout (masking applies either way).
      mask_ratio: overrides config.mask_ratio (e.g. 0. = see everything).
      mask: optional concrete bool [B, T*L] (True = hidden, same count per
        row) used instead of random masking.

    Returns:
      (out, aux): out = {'render': [B,T,S,S,3], 'alpha': [B,T,S,S]};
      aux = {'gaussians': G (docs/conventions.md layout), 'mask': bool [B, T*L],
      'delta_means': [B, T-1, N, 3]}; with camera_motion 'pose' also
      'camera_pose' [B, T, 7] and 'camera' (per-frame render.Camera whose
      fields carry [B, T]).
    """
    cfg = self.config
    visible, keep_idx, mask, _ = self.encode_visible(
        video, train=train, mask_ratio=mask_ratio, mask=mask)
    patch_colors = None
    if cfg.priors.color_init != 'none':
      patch_colors = jnp.take_along_axis(
          decoder_priors.patch_mean_colors(video, cfg.patch_size),
          keep_idx[..., None], 1)
    gaussians, delta_means, pose = self.decode(visible, train=train,
                                               keep_idx=keep_idx,
                                               patch_colors=patch_colors)
    aux = {'gaussians': gaussians, 'mask': mask, 'delta_means': delta_means}
    if pose is not None:
      aux['camera_pose'] = pose
      aux['camera'] = camera_motion.cameras_from_pose(make_camera(cfg), pose)
    rendered = render_video(
        gaussians, model_camera(cfg, aux), background_color(),
        **render_options(cfg))
    out = {'render': rendered['image'], 'alpha': rendered['alpha']}
    return out, aux

  def reconstruct(self, video: jax.Array, mask_ratio: float = 0.,
                  mask: Optional[Any] = None):
    """`__call__` with train=False and a given ratio or mask (visualisation).

    Use as `model.apply(params, video, method=model.reconstruct,
    rngs={'masking': key})` (rng unneeded for mask_ratio=0 or a given mask).
    """
    return self(video, train=False, mask_ratio=mask_ratio, mask=mask)


def render_options(model_config: Any) -> dict[str, Any]:
  """Performance options for render.render from the model config."""
  return {'tile_size': int(model_config.render_tile_size)}
