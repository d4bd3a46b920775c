"""Attention implementations chosen by `model.attention`.

Every transformer block (encoder, decoder, readout) calls `attend`, which
dispatches on a name:

  * 'xla': `flax.linen.dot_product_attention`, the reference. Keeps the
    [B, heads, Sq, Sk] scores and probabilities for the backward pass.
  * 'cudnn': `jax.nn.dot_product_attention(implementation='cudnn')`, the fused
    flash kernel on NVIDIA GPUs. cuDNN takes half precision only, so float32
    query/key/value are cast to bfloat16 and the output back (use
    model.dtype='bfloat16' to avoid the casts). Masks and biases are passed
    dense ([B|1, heads|1, Sq, Sk]); only the scores are never materialised.
  * 'blockwise': pure JAX memory-efficient attention (any backend): queries and
    keys in chunks, online softmax, and a `jax.custom_vjp` whose backward
    recomputes each block from the saved output and log-sum-exp. Memory is
    O(Sq + Sk) per head plus one [B, heads, q_chunk, k_chunk] block; masks and
    biases given as `CausalMask` / `QueryOnTokenBias` are built per block
    and never as [B, heads, Sq, Sk] arrays.
  * 'auto': `resolve_attention` picks per backend and size: 'xla' when the
    score matrix is small (Sq * Sk <= AUTO_XLA_MAX_SCORES, where keeping it is
    cheap and XLA's fused kernels are fastest), else 'cudnn' on GPU with a
    half-precision compute dtype, else 'blockwise'.

Masks are bool, True = may attend; biases are float and added to the logits
after the 1/sqrt(head_dim) scaling (flax's convention). Masks and biases are
constants for differentiation (zero cotangent), which holds for every caller.
Layout: query [B, Sq, heads, head_dim], key/value [B, Sk, heads, head_dim].
"""
import functools
import math
from typing import Any, Optional, Union

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

ATTENTIONS = ('xla', 'cudnn', 'blockwise', 'auto')
# 'auto' keeps 'xla' at or below this many scores per (clip, head).
AUTO_XLA_MAX_SCORES = 1 << 20
Q_CHUNK = 512
K_CHUNK = 512


@flax.struct.dataclass
class CausalMask:
  """The token-level causal mask: position i attends to positions j <= i.

  allowed[i, j] = j <= i over the whole sequence (lower-triangular, the
  diagonal included), aligned at the top-left when Sq != Sk: what
  `torch.nn.functional.scaled_dot_product_attention(..., is_causal=True)`
  applies, and `jax.nn.dot_product_attention(..., is_causal=True)`. Built per
  block from row and column indices; it holds no arrays.
  """

  def block(self, rows: jax.Array, cols: jax.Array) -> jax.Array:
    """bool [1, 1, len(rows), len(cols)]."""
    return (cols[None, :] <= rows[:, None])[None, None]


@flax.struct.dataclass
class QueryOnTokenBias:
  """Logit bias of query tokens on context tokens, gathered from a table.

  For the sequence [K context tokens ; Q query tokens]:
  bias[b, h, i, j] = table[h, i - K, keep_idx[b, j]] when i >= K > j, else 0.

  table: float [heads, Q, N] (N = all tokens keep_idx indexes into);
  keep_idx: int [B, K].
  """
  table: jax.Array
  keep_idx: jax.Array

  def block(self, rows: jax.Array, cols: jax.Array) -> jax.Array:
    """float [B, heads, len(rows), len(cols)]."""
    k = self.keep_idx.shape[1]
    q_rows = jnp.clip(rows - k, 0, self.table.shape[1] - 1)
    tokens = self.keep_idx[:, jnp.clip(cols, 0, k - 1)]          # [B, kc]
    vals = jnp.take(self.table[:, q_rows], tokens, axis=2)       # [H,qc,B,kc]
    vals = jnp.moveaxis(vals, 2, 0)
    inside = (rows[:, None] >= k) & (cols[None, :] < k)
    return jnp.where(inside, vals, jnp.zeros((), vals.dtype))


Structured = Union[CausalMask, QueryOnTokenBias]


def dense(spec: Any, sq: int, sk: int) -> Optional[jax.Array]:
  """A mask/bias as an array broadcastable to [B, heads, sq, sk]."""
  if spec is None or not hasattr(spec, 'block'):
    return spec
  return spec.block(jnp.arange(sq), jnp.arange(sk))


def resolve_attention(name: str, sq: int, sk: int, dtype: Any = jnp.float32,
                      backend: Optional[str] = None) -> str:
  """The concrete implementation ('xla' | 'cudnn' | 'blockwise') for `name`.

  Args:
    name: one of ATTENTIONS (model.attention).
    sq, sk: query and key lengths.
    dtype: compute dtype of query/key/value.
    backend: jax backend name; default `jax.default_backend()`.

  Raises:
    ValueError: unknown name, or 'cudnn' on a backend without cuDNN.
  """
  if name not in ATTENTIONS:
    raise ValueError(
        f'model.attention: expected one of {ATTENTIONS}, got {name!r}')
  backend = backend or jax.default_backend()
  if name == 'cudnn' and backend not in ('gpu', 'cuda'):
    raise ValueError(
        f"model.attention='cudnn' needs an NVIDIA GPU with cuDNN, but the "
        f"backend is {backend!r}; use 'blockwise' (any backend), 'xla' or "
        "'auto'")
  if name != 'auto':
    return name
  if sq * sk <= AUTO_XLA_MAX_SCORES:
    return 'xla'
  if backend in ('gpu', 'cuda') and jnp.dtype(dtype) in (
      jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16)):
    return 'cudnn'
  return 'blockwise'


def attend(name: str, query: jax.Array, key: jax.Array, value: jax.Array, *,
           mask: Any = None, bias: Any = None, dtype: Any = None,
           precision: Any = None, q_chunk: Optional[int] = None,
           k_chunk: Optional[int] = None) -> jax.Array:
  """Multi-head attention [B, Sq, H, D] with the named implementation.

  Args:
    name: one of ATTENTIONS.
    query: [B, Sq, H, D]; key, value: [B, Sk, H, D].
    mask: None, a bool array broadcastable to [B, H, Sq, Sk] (True = attend)
      or a CausalMask.
    bias: None, a float array broadcastable to [B, H, Sq, Sk] or a
      QueryOnTokenBias.
    dtype: computation dtype for 'xla' (flax's argument).
    precision: matmul precision.
    q_chunk, k_chunk: block sizes for 'blockwise' (default: the module's
      Q_CHUNK, K_CHUNK, read at call time).

  Returns:
    [B, Sq, H, D] in query's dtype.
  """
  sq, sk = query.shape[1], key.shape[1]
  impl = resolve_attention(name, sq, sk, query.dtype)
  if impl == 'xla':
    return nn.dot_product_attention(
        query, key, value, bias=dense(bias, sq, sk),
        mask=dense(mask, sq, sk), dtype=dtype, precision=precision)
  if impl == 'cudnn':
    half = (query.dtype if query.dtype in (jnp.bfloat16, jnp.float16)
            else jnp.bfloat16)
    b = dense(bias, sq, sk)
    causal = isinstance(mask, CausalMask)   # cuDNN's own causal masking
    out = jax.nn.dot_product_attention(
        query.astype(half), key.astype(half), value.astype(half),
        bias=None if b is None else b.astype(half),
        mask=None if causal else dense(mask, sq, sk), is_causal=causal,
        implementation='cudnn')
    return out.astype(query.dtype)
  return blockwise_attention(query, key, value, mask=mask, bias=bias,
                             q_chunk=q_chunk or Q_CHUNK,
                             k_chunk=k_chunk or K_CHUNK,
                             precision=precision)


def attention_fn(name: str, mask: Any = None, bias: Any = None):
  """An `attention_fn` for flax's MultiHeadDotProductAttention.

  The mask and bias are bound here (flax's own mask argument is not used).
  """
  def fn(query, key, value, dtype=None, precision=None):
    return attend(name, query, key, value, mask=mask, bias=bias, dtype=dtype,
                  precision=precision)
  return fn


def blockwise_attention(query: jax.Array, key: jax.Array, value: jax.Array,
                        *, mask: Any = None, bias: Any = None,
                        q_chunk: int = Q_CHUNK, k_chunk: int = K_CHUNK,
                        precision: Any = None) -> jax.Array:
  """Memory-efficient attention, equal to 'xla' up to float rounding.

  Shapes as in `attend`. Sequences are zero-padded to whole chunks; padded
  keys get -inf logits, padded query rows are dropped. Softmax statistics are
  float32 whatever the input dtype.
  """
  b, sq, h, d = query.shape
  sk = key.shape[1]
  if key.shape != (b, sk, h, d) or value.shape != key.shape:
    raise ValueError(
        f'key, value: expected [{b}, Sk, {h}, {d}], got {key.shape} and '
        f'{value.shape}')
  qc, kc = min(q_chunk, sq), min(k_chunk, sk)
  sq_pad, sk_pad = -(-sq // qc) * qc, -(-sk // kc) * kc
  q = jnp.pad(query, ((0, 0), (0, sq_pad - sq), (0, 0), (0, 0)))
  k = jnp.pad(key, ((0, 0), (0, sk_pad - sk), (0, 0), (0, 0)))
  v = jnp.pad(value, ((0, 0), (0, sk_pad - sk), (0, 0), (0, 0)))
  mask, bias = _pad_dense(mask, sq_pad, sk_pad), _pad_dense(bias, sq_pad,
                                                            sk_pad)
  # [B, H, S, D] inside.
  q, k, v = (jnp.swapaxes(x, 1, 2) for x in (q, k, v))
  out = _flash(q, k, v, mask, bias, sk, qc, kc, precision)
  return jnp.swapaxes(out, 1, 2)[:, :sq]


def _pad_dense(spec: Any, sq_pad: int, sk_pad: int) -> Any:
  """Dense masks/biases as rank-4 arrays padded to the padded lengths."""
  if spec is None or hasattr(spec, 'block'):
    return spec
  x = jnp.asarray(spec)
  x = x.reshape((1,) * (4 - x.ndim) + x.shape)
  pads = [(0, 0), (0, 0)]
  for axis, size in ((2, sq_pad), (3, sk_pad)):
    pads.append((0, 0) if x.shape[axis] == 1 else (0, size - x.shape[axis]))
  return jnp.pad(x, pads)


def _block(spec: Any, q0: jax.Array, k0: jax.Array, qc: int,
           kc: int) -> Optional[jax.Array]:
  """The [.., qc, kc] block of a mask/bias starting at rows q0, cols k0."""
  if spec is None:
    return None
  if hasattr(spec, 'block'):
    return spec.block(q0 + jnp.arange(qc), k0 + jnp.arange(kc))
  if spec.shape[2] != 1:
    spec = jax.lax.dynamic_slice_in_dim(spec, q0, qc, axis=2)
  if spec.shape[3] != 1:
    spec = jax.lax.dynamic_slice_in_dim(spec, k0, kc, axis=3)
  return spec


def _scores(q_blk, k_blk, mask, bias, q0, k0, sk, precision):
  """float32 logits [B, H, qc, kc] of one block, masked and biased."""
  qc, kc = q_blk.shape[2], k_blk.shape[2]
  s = jnp.einsum('bhqd,bhkd->bhqk', q_blk, k_blk, precision=precision,
                 preferred_element_type=jnp.float32)
  bias_blk = _block(bias, q0, k0, qc, kc)
  if bias_blk is not None:
    s = s + bias_blk.astype(jnp.float32)
  mask_blk = _block(mask, q0, k0, qc, kc)
  if mask_blk is not None:
    s = jnp.where(mask_blk, s, jnp.finfo(jnp.float32).min)
  valid = (k0 + jnp.arange(kc)) < sk
  return jnp.where(valid, s, -jnp.inf)


def _chunks(x: jax.Array, size: int) -> jax.Array:
  """[B, H, S, D] -> [S / size, B, H, size, D]."""
  b, h, s, d = x.shape
  return jnp.moveaxis(x.reshape(b, h, s // size, size, d), 2, 0)


def _unchunk(x: jax.Array) -> jax.Array:
  n, b, h, size, d = x.shape
  return jnp.moveaxis(x, 0, 2).reshape(b, h, n * size, d)


def _forward(q, k, v, mask, bias, sk, qc, kc, precision):
  """(out [B,H,Sq,D], lse float32 [B,H,Sq]) by online softmax."""
  scale = 1. / math.sqrt(q.shape[-1])
  qs = q * jnp.asarray(scale, q.dtype)
  k_chunks, v_chunks = _chunks(k, kc), _chunks(v, kc)
  nk = k_chunks.shape[0]

  def one_query_chunk(args):
    i, q_blk = args
    q0 = i * qc

    def body(carry, j):
      m, l, acc = carry
      s = _scores(q_blk, k_chunks[j], mask, bias, q0, j * kc, sk, precision)
      m_new = jnp.maximum(m, s.max(-1))
      p = jnp.exp(s - m_new[..., None])
      corr = jnp.exp(m - m_new)
      l = l * corr + p.sum(-1)
      acc = acc * corr[..., None] + jnp.einsum(
          'bhqk,bhkd->bhqd', p.astype(v.dtype), v_chunks[j],
          precision=precision, preferred_element_type=jnp.float32)
      return (m_new, l, acc), None

    shape = q_blk.shape[:3]
    init = (jnp.full(shape, -jnp.inf, jnp.float32),
            jnp.zeros(shape, jnp.float32),
            jnp.zeros(q_blk.shape, jnp.float32))
    (m, l, acc), _ = jax.lax.scan(body, init, jnp.arange(nk))
    return (acc / l[..., None]).astype(q.dtype), m + jnp.log(l)

  q_chunks = _chunks(qs, qc)
  out, lse = jax.lax.map(one_query_chunk,
                         (jnp.arange(q_chunks.shape[0]), q_chunks))
  lse = jnp.moveaxis(lse, 0, 2).reshape(lse.shape[1], lse.shape[2], -1)
  return _unchunk(out), lse


@functools.partial(jax.custom_vjp, nondiff_argnums=(5, 6, 7, 8))
def _flash(q, k, v, mask, bias, sk, qc, kc, precision):
  return _forward(q, k, v, mask, bias, sk, qc, kc, precision)[0]


def _flash_fwd(q, k, v, mask, bias, sk, qc, kc, precision):
  out, lse = _forward(q, k, v, mask, bias, sk, qc, kc, precision)
  return out, (q, k, v, mask, bias, out, lse)


def _flash_bwd(sk, qc, kc, precision, res, g):
  q, k, v, mask, bias, out, lse = res
  scale = 1. / math.sqrt(q.shape[-1])
  qs = q * jnp.asarray(scale, q.dtype)
  delta = jnp.sum(g.astype(jnp.float32) * out.astype(jnp.float32), -1)
  q_chunks, g_chunks = _chunks(qs, qc), _chunks(g, qc)
  lse_chunks = _chunks(lse[..., None], qc)[..., 0]
  delta_chunks = _chunks(delta[..., None], qc)[..., 0]
  k_chunks, v_chunks = _chunks(k, kc), _chunks(v, kc)
  nq = q_chunks.shape[0]

  def one_key_chunk(dq, j):
    k_blk, v_blk = k_chunks[j], v_chunks[j]

    def body(carry, i):
      dk, dv = carry
      s = _scores(q_chunks[i], k_blk, mask, bias, i * qc, j * kc, sk,
                  precision)
      p = jnp.exp(s - lse_chunks[i][..., None])              # [B,H,qc,kc]
      g_blk = g_chunks[i]
      dv = dv + jnp.einsum('bhqk,bhqd->bhkd', p.astype(g.dtype), g_blk,
                           precision=precision,
                           preferred_element_type=jnp.float32)
      dp = jnp.einsum('bhqd,bhkd->bhqk', g_blk, v_blk, precision=precision,
                      preferred_element_type=jnp.float32)
      ds = p * (dp - delta_chunks[i][..., None])
      dq_i = jnp.einsum('bhqk,bhkd->bhqd', ds.astype(k.dtype), k_blk,
                        precision=precision,
                        preferred_element_type=jnp.float32)
      dk = dk + jnp.einsum('bhqk,bhqd->bhkd', ds.astype(q.dtype),
                           q_chunks[i], precision=precision,
                           preferred_element_type=jnp.float32)
      return (dk, dv), dq_i

    zeros = jnp.zeros(k_blk.shape, jnp.float32)
    (dk, dv), dq_parts = jax.lax.scan(body, (zeros, zeros), jnp.arange(nq))
    return dq + _unchunk(dq_parts), (dk, dv)

  dq, (dk, dv) = jax.lax.scan(one_key_chunk, jnp.zeros(q.shape, jnp.float32),
                              jnp.arange(k_chunks.shape[0]))
  dq = (dq * scale).astype(q.dtype)
  dk, dv = _unchunk(dk).astype(k.dtype), _unchunk(dv).astype(v.dtype)
  return dq, dk, dv, _zero_cotangent(mask), _zero_cotangent(bias)


def _zero_cotangent(tree: Any) -> Any:
  """Zero cotangents for a mask/bias (float0 for integer and bool leaves)."""
  def zero(x):
    if jnp.issubdtype(x.dtype, jnp.inexact):
      return jnp.zeros_like(x)
    return np.zeros(x.shape, jax.dtypes.float0)
  return jax.tree.map(zero, tree)


_flash.defvjp(_flash_fwd, _flash_bwd)
