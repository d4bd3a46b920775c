"""Finite-state guard: a non-finite update is never applied, logged or saved.

Device side (inside the jitted train step):
  `nonfinite_code(loss, grads, params)` is one fused check of the loss, the
  gradients and the updated parameters; it returns a float32 bit mask
  (0 = all finite, +1 loss, +2 gradients, +4 parameters).
  `keep_if_nonfinite(code, old, new)` selects `old` wherever the code is not
  0, so the state after a bad step is the state before it (the step counter,
  i.e. the data position, still advances: the bad batch is consumed).
  `guarded_update(tx, loss, grads, params, opt_state)` is the optimiser
  update with both (and the update's global norm): the same values, computed
  so that neither the update nor the updated state is stored beside the old
  state (see its docstring).
Host side (the training loop, `train.loop.run_steps`):
  `Monitor` reads the per-step codes at logging/checkpoint steps (no extra
  device sync) and, by `config.on_nonfinite`:
    'stop': raises `FloatingPointError` at the first non-finite step (one
      line naming the step, what went non-finite, the newest verified
      checkpoint to resume from and, when the run started from a verified
      state, the learning-rate advice); nothing after the last check is
      saved.
    'skip': the update is dropped and counted (`skipped_steps` in the logged
      row); more than `config.max_nonfinite_skips` consecutive skips stops
      the run as above.
  Skipped steps are left out of the logged averages.
`tree_all_finite` is the host check `checkpointing.Checkpointer.save` runs
before every save, so keep-N never replaces a finite checkpoint with a
broken one.
"""
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

LOSS, GRADS, PARAMS = 1, 2, 4
CODE_KEY = 'nonfinite'
MODES = ('stop', 'skip')
_NAMES = ((LOSS, 'loss'), (GRADS, 'gradients'), (PARAMS, 'parameters'))


def _all_finite(tree: Any) -> jax.Array:
  leaves = [jnp.isfinite(x).all() for x in jax.tree.leaves(tree)
            if jnp.issubdtype(jnp.result_type(x), jnp.inexact)]
  return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


def nonfinite_code(loss: jax.Array, grads: Any, params: Any) -> jax.Array:
  """float32 scalar bit mask: +1 loss, +2 grads, +4 updated params non-finite.

  Args:
    loss: the scalar loss.
    grads: the gradient pytree.
    params: the parameters after the update.
  """
  return _code(_all_finite(loss), _all_finite(grads), _all_finite(params))


def _code(loss_ok: jax.Array, grads_ok: jax.Array,
          params_ok: jax.Array) -> jax.Array:
  """The float32 bit mask of `nonfinite_code` from the three flags."""
  bad = jnp.stack([~loss_ok, ~grads_ok, ~params_ok]).astype(jnp.float32)
  return jnp.sum(bad * jnp.asarray([LOSS, GRADS, PARAMS], jnp.float32))


def keep_if_nonfinite(code: jax.Array, old: Any, new: Any) -> Any:
  """`new` if `code` is 0, else `old` (same pytree structure), on device."""
  ok = code == 0
  return jax.tree.map(lambda a, b: jnp.where(ok, b, a), old, new)


def _square_sum_and_finite(update: jax.Array, param: jax.Array
                           ) -> tuple[jax.Array, jax.Array]:
  """(sum(update**2), all(isfinite(param + update))) as one variadic reduce.

  One reduction is the only consumer of `update`, so XLA fuses the whole
  update computation into it and stores nothing of the leaf's size; two
  reductions each made CPU XLA store the update (and the is-finite mask).
  """
  new = (param + update).astype(param.dtype)       # optax.apply_updates
  sq = jnp.square(update).astype(jnp.float32)
  return jax.lax.reduce(
      (sq, jnp.isfinite(new)), (np.float32(0), np.bool_(True)),
      lambda a, b: (a[0] + b[0], jnp.logical_and(a[1], b[1])),
      tuple(range(update.ndim)))


def guarded_update(tx: optax.GradientTransformation, loss: jax.Array,
                   grads: Any, params: Any, opt_state: Any
                   ) -> tuple[Any, Any, jax.Array, jax.Array]:
  """The update of `tx`, applied only when `nonfinite_code` is 0.

  Returns (params, opt_state, l2_updates, code): the values of computing the
  update once, `keep_if_nonfinite(code, old, new)`, and the global norm of
  the update (`optax.global_norm(updates)`, for metrics). It is computed in
  two passes: the first only feeds the finiteness check and the norm (one
  fused reduction per leaf, so the updated tree is not stored); the second
  recomputes it inside a `lax.cond` taken when the code is 0, writing over
  the (donated) old state. Selecting after one pass instead keeps the new
  parameters and both Adam moments (3 x the parameters) live beside the old
  state until the whole-tree check is known (docs/log/
  2026-12-24_training_speed_memory.md, "Measured memory").
  """
  updates, _ = tx.update(grads, opt_state, params)
  parts = [_square_sum_and_finite(u, p) for u, p in
           zip(jax.tree.leaves(updates), jax.tree.leaves(params))]
  l2_updates = jnp.sqrt(sum(sq for sq, _ in parts))
  params_ok = jnp.all(jnp.stack([ok for _, ok in parts]))
  code = _code(_all_finite(loss), _all_finite(grads), params_ok)

  def update():
    updates, new_opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), new_opt_state

  params, opt_state = jax.lax.cond(
      code == 0, update, lambda: (params, opt_state))
  return params, opt_state, l2_updates, code


def describe(code: float) -> str:
  """E.g. 'gradients and parameters' for code 6."""
  names = [name for bit, name in _NAMES if int(code) & bit]
  if len(names) > 1:
    return ', '.join(names[:-1]) + ' and ' + names[-1]
  return names[0] if names else 'nothing'


def tree_all_finite(tree: Any) -> bool:
  """True if every floating leaf of `tree` is finite (syncs to host)."""
  return bool(jax.device_get(_all_finite(tree)))


def count_nonfinite_leaves(tree: Any) -> tuple[int, int]:
  """(non-finite floating leaves, floating leaves) of `tree` (host)."""
  leaves = [x for x in jax.tree.leaves(tree)
            if jnp.issubdtype(jnp.result_type(x), jnp.inexact)]
  bad = sum(not np.isfinite(np.asarray(jax.device_get(x))).all()
            for x in leaves)
  return bad, len(leaves)


class Monitor:
  """Host-side bookkeeping of the per-step codes (see module docstring).

  Attributes:
    mode: 'stop' or 'skip'.
    max_consecutive: the longest run of skipped steps tolerated ('skip').
    skipped: total skipped steps so far (this process).
    consecutive: length of the current run of skipped steps.
  """

  def __init__(self, mode: str = 'stop', max_consecutive: int = 10):
    if mode not in MODES:
      raise ValueError(f"config.on_nonfinite must be one of {MODES}, got "
                       f'{mode!r}')
    if max_consecutive < 0:
      raise ValueError('config.max_nonfinite_skips must be >= 0, got '
                       f'{max_consecutive}')
    self.mode = mode
    self.max_consecutive = int(max_consecutive)
    self.skipped = 0
    self.consecutive = 0

  @classmethod
  def from_config(cls, config: Any) -> 'Monitor':
    """From `config.on_nonfinite` / `config.max_nonfinite_skips`."""
    return cls(str(config.on_nonfinite), int(config.max_nonfinite_skips))

  def observe(self, rows: Sequence[Mapping[str, Any]], first_step: int,
              resume_hint: Callable[[], str]) -> list[Mapping[str, Any]]:
    """Checks rows[i] (the metrics of step first_step + i).

    Args:
      rows: host metric dicts with the CODE_KEY entry.
      first_step: the step of rows[0] (1-based, the state after it).
      resume_hint: called only on failure (it may wait for pending saves),
        e.g. -> 'the newest verified checkpoint is step 10 in DIR
        (rerunning resumes from it) (lower config.lr or raise
        config.warmup_steps)': where to resume from and what to change.

    Returns:
      The rows of applied (finite) steps.

    Raises:
      FloatingPointError: one line; 'stop' at the first non-finite step,
        'skip' when the consecutive-skip limit is passed.
    """
    kept = []
    for i, row in enumerate(rows):
      code = float(row[CODE_KEY])
      if code == 0:
        self.consecutive = 0
        kept.append(row)
        continue
      step = first_step + i
      what = describe(code)
      if self.mode == 'stop':
        raise FloatingPointError(
            f"Non-finite {what} at step {step} (config.on_nonfinite='stop'): "
            f'the update was not applied and nothing after it was saved; '
            f'{resume_hint()}.')
      self.skipped += 1
      self.consecutive += 1
      if self.consecutive > self.max_consecutive:
        raise FloatingPointError(
            f'Non-finite {what} at step {step}: {self.consecutive} '
            f'consecutive updates skipped (config.max_nonfinite_skips='
            f'{self.max_consecutive}): stopping; {resume_hint()}.')
    return kept
