"""Transformer blocks run as one `lax.scan` over layers (`model.scan_layers`).

The unrolled blocks (`vit.Transformer` without the option) are separate HLO
computations; XLA may schedule the rematerialised forward of every block
before the backward of the next one, so with `model.remat` all blocks'
recomputed activations can be live at once (measured on CPU: ~350 MB per
base decoder block, docs/log/2026-12-24_training_speed_memory.md). Inside
a scan the backward runs one layer per iteration, so only one layer's
recomputed activations are live, plus the stacked layer inputs [depth, B, S, D].

The parameters keep the unrolled layout ('block00', 'block01', ... each its
own subtree), so checkpoints, weight-decay masks and every other consumer
see the same tree; the per-layer subtrees are stacked inside the step (one
copy of the blocks' parameters, and of their gradients, per step). The
values equal the unrolled blocks' up to float rounding; with dropout > 0 the
dropout masks come from per-layer keys split from the module's 'dropout'
stream (same distribution, different draws from the unrolled blocks').
"""
from typing import Any, Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


def stack_trees(trees: Sequence[Any]) -> Any:
  """Stacks equal-structured pytrees along a new leading axis."""
  return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def scan_blocks(block: nn.Module, layer_params: Sequence[Any], x: jax.Array,
                args: tuple, *, policy: Optional[Any] = None,
                remat: bool = False,
                dropout_key: Optional[jax.Array] = None) -> jax.Array:
  """Applies `block` once per entry of `layer_params`, in order, in a scan.

  Args:
    block: an unbound module (`parent=None`); called as
      `block.apply({'params': p}, x, *args)`.
    layer_params: per-layer parameter subtrees, all of one structure.
    x: the first layer's input; each layer's output has its shape and dtype.
    args: the further positional arguments of every call (closed over).
    policy: `jax.checkpoint` policy when `remat`.
    remat: rematerialise each layer in the backward pass (only the layer
      inputs are saved).
    dropout_key: if given, layer i gets rngs {'dropout': split(key)[i]}.

  Returns:
    The last layer's output.
  """
  depth = len(layer_params)
  keys = None if dropout_key is None else jax.random.split(dropout_key, depth)

  def body(carry, inputs):
    params, key = inputs
    rngs = None if key is None else {'dropout': key}
    return block.apply({'params': params}, carry, *args, rngs=rngs), None

  if remat:
    body = jax.checkpoint(body, policy=policy, prevent_cse=False)
  x, _ = jax.lax.scan(body, x, (stack_trees(layer_params), keys))
  return x
