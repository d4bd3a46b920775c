"""The per-frame delta head's own optimisation (Video-GMAE, tiny recipes).

3-D Gaussian splatting trains Gaussian positions with their own learning
rate; these helpers give the decoder's delta head (the per-frame motion of
every Gaussian) the same kind of treatment, each a config option that is off
by default:

  * `config.delta_lr_mult` != 1: the delta head trains with Adam at
    `delta_lr_mult * lr(step)` and no weight decay (`with_delta_head_rate`).
  * `config.init_delta_scale` != 1: after `config.init_from`, the delta
    head's kernel is multiplied by it (`scale_delta_head`). When the delta
    bound changes from b0 to b1, b0 / b1 keeps the small-motion response
    (b * tanh(r) ~ b * r) while the larger bound stops saturating.
"""
from typing import Any, Callable

import jax
import ml_collections
import optax

DELTA_HEADS = ('delta_head', 'delta_mean_head')


def delta_head_labels(params: Any) -> Any:
  """'delta' for the per-frame delta head(s) of Video-GMAE, else 'default'."""
  def label(path, _):
    names = [getattr(k, 'key', str(k)) for k in path]
    return 'delta' if any(n in DELTA_HEADS for n in names) else 'default'
  return jax.tree_util.tree_map_with_path(label, params)


def scale_delta_head(params: Any, scale: float) -> Any:
  """params with every delta-head kernel multiplied by `scale`."""
  if scale == 1.0:
    return params
  labels = delta_head_labels(params)
  return jax.tree.map(lambda p, l: p * scale if l == 'delta' else p,
                      params, labels)


def with_delta_head_rate(tx: optax.GradientTransformation,
                         config: ml_collections.ConfigDict,
                         lr_fn: Callable[[Any], Any]
                         ) -> optax.GradientTransformation:
  """`tx` for every param but the delta head, which gets Adam at
  `config.delta_lr_mult * lr_fn(step)` (b1, b2 from config, no weight
  decay); `tx` itself when the multiplier is 1."""
  mult = float(config.delta_lr_mult)
  if mult <= 0:
    raise ValueError(f'config.delta_lr_mult: expected > 0, got {mult}')
  if mult == 1.0:
    return tx
  delta_adam = optax.adam(lambda s: mult * lr_fn(s), b1=config.b1,
                          b2=config.b2)
  return optax.multi_transform({'default': tx, 'delta': delta_adam},
                               delta_head_labels)
