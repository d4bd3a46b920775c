"""The encoder's stored position tables and cls token (`encoder_positions`).

`model.encoder_positions = 'cls_tables'` is the token layout of the Video-GMAE
authors' released checkpoints (their training type 'interpolate',
docs/authors_weights.md): instead of today's fixed 2-D sin-cos embedding plus
`vit.TimeEmbedding`, the encoder adds two stored tables and runs with a cls
token:

  * `pos_embed` [1 + L, D]: row 0 is the cls token's position, rows 1..L the
    patches in raster order (row-major, L = g * g). MAE's 2-D sin-cos
    convention (`mae_sincos_2d`): the FIRST half of the channels encodes the
    patch's column, the second half its row (the opposite of
    `vit.sincos_2d`), and the cls row is zero.
  * `pos_embed_t` [T, D]: frame t's row, added to every patch of frame t;
    1-D sin-cos of t with row 0 set to zero (`mae_sincos_time`).
  * `cls_token` [D]: prepended (plus `pos_embed[0]`) before the first block,
    after the visible tokens are chosen, and dropped after the final
    LayerNorm, so the encoder's outputs are patch tokens only.

The tables are parameters (a converted checkpoint brings its own values) but
frozen, as in the authors' code (requires_grad=False): the module returns
them through `jax.lax.stop_gradient`, and `train_state.weight_decay_mask`
leaves `FROZEN_TABLES` out of weight decay. Fresh values equal the authors'
initialisation.
"""
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

ENCODER_POSITIONS = ('sincos', 'cls_tables')
# Parameter names that are never trained (no gradient, no weight decay).
FROZEN_TABLES = ('pos_embed', 'pos_embed_t')


def mae_sincos_1d(positions: np.ndarray, dim: int) -> np.ndarray:
  """float64 [M, dim]: [sin(p * w_i), cos(p * w_i)], w_i = 10000^(-2i/dim)."""
  if dim % 2:
    raise ValueError(f'dim: expected an even width, got {dim}')
  omega = 1.0 / 10000.0**(np.arange(dim // 2, dtype=np.float64) / (dim / 2.0))
  angles = np.asarray(positions, np.float64).reshape(-1)[:, None] * omega
  return np.concatenate([np.sin(angles), np.cos(angles)], 1)


def mae_sincos_2d(grid: int, dim: int) -> np.ndarray:
  """float32 [1 + grid^2, dim]: a zero cls row, then patch (row r, col c) at
  row 1 + r * grid + c as [sincos_{dim/2}(c), sincos_{dim/2}(r)]."""
  if dim % 4:
    raise ValueError(f'dim: expected a width divisible by 4, got {dim}')
  rows, cols = np.meshgrid(np.arange(grid), np.arange(grid), indexing='ij')
  table = np.concatenate([mae_sincos_1d(cols, dim // 2),
                          mae_sincos_1d(rows, dim // 2)], 1)
  return np.concatenate([np.zeros((1, dim)), table], 0).astype(np.float32)


def mae_sincos_time(num_frames: int, dim: int) -> np.ndarray:
  """float32 [T, dim]: 1-D sin-cos of the frame index, row 0 zero."""
  table = mae_sincos_1d(np.arange(num_frames), dim)
  table[0] = 0.0
  return table.astype(np.float32)


class ClsPositionTables(nn.Module):
  """The cls token and the two frozen tables (module docstring).

  Attributes:
    num_frames: T.
    grid: g (L = g * g patches per frame).
    width: D.
  """
  num_frames: int
  grid: int
  width: int

  @nn.compact
  def __call__(self) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Returns (cls [D] = cls_token + pos_embed[0], spatial [L, D],
    time [T, D]); the tables without gradient."""
    d = self.width
    cls_token = self.param('cls_token', nn.initializers.zeros, (d,))
    pos = self.param('pos_embed', lambda *_: jnp.asarray(
        mae_sincos_2d(self.grid, d)), (1 + self.grid**2, d))
    time = self.param('pos_embed_t', lambda *_: jnp.asarray(
        mae_sincos_time(self.num_frames, d)), (self.num_frames, d))
    pos, time = jax.lax.stop_gradient(pos), jax.lax.stop_gradient(time)
    return cls_token + pos[0], pos[1:], time
