"""Gradient accumulation (`config.grad_accum_steps`) inside one train step.

The global batch [B, ...] is split into `grad_accum_steps` equal
micro-batches [B / steps, ...] (each still sharded over the 'data' axis),
and `jax.lax.scan` adds up their gradients, so activations exist for one
micro-batch at a time while the optimiser sees the mean gradient of the whole
batch. For a loss that is a mean over equal-sized clips this equals the
full-batch gradient up to float rounding.

Accumulation lives inside one jitted `train_step`, so the train state (and
every checkpoint) only exists at accumulation boundaries: a run resumes at
the last completed optimiser step, never mid-accumulation, and there is no
partial-gradient state to save.
"""
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp


def check_batch(batch_size: int, grad_accum_steps: int,
                num_devices: int) -> int:
  """The micro-batch size; raises before compiling if it does not divide.

  Args:
    batch_size: global clips per optimiser step (config.batch_size).
    grad_accum_steps: micro-batches per step (>= 1).
    num_devices: devices of the mesh over all processes (processes x local
      devices); each micro-batch is split over them.

  Raises:
    ValueError: naming batch_size, grad_accum_steps and the device count.
  """
  if grad_accum_steps < 1:
    raise ValueError(
        f'grad_accum_steps: expected an integer >= 1, got {grad_accum_steps}')
  if batch_size % (grad_accum_steps * num_devices):
    raise ValueError(
        f'batch_size must be divisible by grad_accum_steps x devices = '
        f'{grad_accum_steps} x {num_devices} = '
        f'{grad_accum_steps * num_devices}, got batch_size={batch_size}')
  return batch_size // grad_accum_steps


def value_and_grad(loss_fn: Callable, params: Any,
                   batch: Mapping[str, jax.Array], grad_accum_steps: int
                   ) -> tuple[tuple[jax.Array, Any], Any]:
  """`jax.value_and_grad(loss_fn, has_aux=True)` averaged over micro-batches.

  Args:
    loss_fn: (params, batch, micro_index int32 scalar) -> (scalar loss,
      metrics dict of scalars); the index lets it fold distinct rngs per
      micro-batch.
    params: the pytree to differentiate.
    batch: dict of arrays with a leading batch axis B.
    grad_accum_steps: number of micro-batches (B divisible by it).

  Returns:
    ((mean loss, mean metrics), mean grads), like jax.value_and_grad.
  """
  grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
  if grad_accum_steps == 1:
    return grad_fn(params, batch, jnp.int32(0))
  b = jax.tree.leaves(batch)[0].shape[0]
  if b % grad_accum_steps:
    raise ValueError(f'batch: leading size {b} must be divisible by '
                     f'grad_accum_steps={grad_accum_steps}')
  # [B, ...] -> [steps, B / steps, ...]: micro-batch i takes clips i::steps,
  # so each micro-batch keeps an even share of every device's clips.
  micro = jax.tree.map(
      lambda x: jnp.swapaxes(
          x.reshape((b // grad_accum_steps, grad_accum_steps) + x.shape[1:]),
          0, 1), batch)

  def body(acc, inputs):
    i, mb = inputs
    (loss, metrics), grads = grad_fn(params, mb, i)
    return jax.tree.map(jnp.add, acc, ((loss, metrics), grads)), None

  shapes = jax.eval_shape(grad_fn, params,
                          jax.tree.map(lambda x: x[0], micro), jnp.int32(0))
  zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
  total, _ = jax.lax.scan(
      body, zeros, (jnp.arange(grad_accum_steps, dtype=jnp.int32), micro))
  return jax.tree.map(lambda x: x / grad_accum_steps, total)
