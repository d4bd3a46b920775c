"""The train state shared by pretraining and the readout: optimiser, init.

* `TrainState`: {step, params, opt_state, rng} (+ the static optax `tx`),
  one pytree.
* `create_optimizer`: AdamW + clipping with the warm-up / cosine schedule
  (`create_learning_rate_fn`, no decay on 1-D params, the delta head's own
  rate via `delta_head`).
* `create_train_state` / `abstract_train_state`: the state initialised in
  (or described with) its replicated sharding, never on one device first.
* `step_rngs`: the named per-step keys (`fold_in(rng, step)`).
* `load_init_params`: `config.init_from` params (an `.npz` or a checkpoint)
  placed like the state's params.
"""
import functools
from typing import Any, Callable

from absl import logging
import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from vgmae_jax import models
from vgmae_jax.models import position_tables
from vgmae_jax.train import checkpoint_digests
from vgmae_jax.train import checkpointing
from vgmae_jax.train import delta_head
from vgmae_jax.train import sharding

RNG_STREAMS = ('masking', 'dropout')


@flax.struct.dataclass
class TrainState:
  """Everything that changes during training (one pytree; `tx` is static).

  Attributes:
    step: int32 scalar, number of batches consumed (= completed optimiser
      updates, unless the finite guard skipped some; `finite_guard`).
    params: the model's 'params' collection.
    opt_state: the optax state of `tx`.
    rng: uint32 [2] root key of the training randomness (per-step keys are
      `fold_in(rng, step)`), constant over training.
    tx: the optax transformation (not a pytree node, not checkpointed).
  """
  step: jax.Array
  params: Any
  opt_state: Any
  rng: jax.Array
  tx: optax.GradientTransformation = flax.struct.field(pytree_node=False)


def create_learning_rate_fn(config: ml_collections.ConfigDict
                            ) -> Callable[[jax.Array], jax.Array]:
  """Linear warm-up to `config.lr`, then cosine decay to 0 (the paper's).

  lr(s) = lr * (s + 1) / warmup_steps for s < warmup_steps (the first update
  is not wasted with lr 0), then
  lr(s) = lr * (1 + cos(pi * p)) / 2, p = (s - warmup) /
  (total_steps - warmup) clipped to [0, 1].
  `s` is the index of the update (0-based). Built from optax's linear and
  cosine schedules (`optax.warmup_cosine_decay_schedule` starts at lr 0 and
  ends its warm-up one update later).
  """
  base, warmup = float(config.lr), int(config.warmup_steps)
  total = int(config.total_steps)
  warm = optax.linear_schedule(base / max(1, warmup), base, max(0, warmup - 1))
  cosine = optax.cosine_decay_schedule(base, max(1, total - warmup))
  return optax.join_schedules([warm, cosine], [warmup])


def weight_decay_mask(params: Any) -> Any:
  """True for params that get weight decay: kernels/embeddings (ndim > 1).

  Biases, LayerNorm scales and other 1-D (or scalar) params are excluded,
  and so are the frozen position tables of `encoder_positions='cls_tables'`
  (`position_tables.FROZEN_TABLES`: no gradient, and no decay either, so
  they keep their values as in the authors' code).
  """
  def decays(path, p):
    name = getattr(path[-1], 'key', None) if path else None
    return jnp.ndim(p) > 1 and name not in position_tables.FROZEN_TABLES
  return jax.tree_util.tree_map_with_path(decays, params)


def clip_by_global_norm(max_norm: float) -> optax.GradientTransformation:
  """`optax.clip_by_global_norm` with the scale applied as one multiply.

  Same trigger (global norm < max_norm: unchanged) and state (EmptyState);
  a clipped leaf is `t * (max_norm / norm)` instead of optax's
  `(t / norm) * max_norm` (within 2 float32 ulp of it). XLA fuses a
  multiply by a scalar into every consumer, but not a divide: optax's
  clipped gradient of every leaf was stored (330 M floats for 'large'),
  beside the raw gradients, inside the optimiser update
  (docs/log/2026-12-24_training_speed_memory.md).
  """
  def update_fn(updates, state, params=None):
    del params
    g_norm = jnp.sqrt(optax.tree.norm(updates, squared=True))
    trigger = jnp.squeeze(g_norm < max_norm)
    scale = jnp.where(trigger, 1.0, max_norm / g_norm)
    return jax.tree.map(lambda t: t * scale.astype(t.dtype), updates), state
  return optax.GradientTransformation(optax.init_empty_state, update_fn)


def adamw_optimizer(config: ml_collections.ConfigDict
                    ) -> tuple[optax.GradientTransformation, Callable]:
  """AdamW + global-norm clipping with the warm-up/cosine schedule.

  Fields read: lr, warmup_steps, total_steps, weight_decay, b1, b2,
  grad_clip (the readout's optimiser; pretraining adds the delta head's
  rate, `create_optimizer`).

  Returns:
    (tx, lr_fn): `tx` = clip_by_global_norm(grad_clip) (skipped if <= 0) then
    AdamW(lr_fn, b1, b2, weight_decay, mask=weight_decay_mask).
  """
  lr_fn = create_learning_rate_fn(config)
  return _clipped(config, _adamw(config, lr_fn)), lr_fn


def create_optimizer(config: ml_collections.ConfigDict
                     ) -> tuple[optax.GradientTransformation, Callable]:
  """The pretraining optimiser: `adamw_optimizer` with the delta head at
  `config.delta_lr_mult` times the rate (`delta_head.with_delta_head_rate`).

  Returns:
    (tx, lr_fn) as `adamw_optimizer`.
  """
  lr_fn = create_learning_rate_fn(config)
  adamw = delta_head.with_delta_head_rate(_adamw(config, lr_fn), config,
                                          lr_fn)
  return _clipped(config, adamw), lr_fn


def _adamw(config: ml_collections.ConfigDict,
           lr_fn: Callable) -> optax.GradientTransformation:
  return optax.adamw(lr_fn, b1=config.b1, b2=config.b2,
                     weight_decay=config.weight_decay, mask=weight_decay_mask)


def _clipped(config: ml_collections.ConfigDict,
             tx: optax.GradientTransformation
             ) -> optax.GradientTransformation:
  """clip_by_global_norm(grad_clip) then `tx` (no clipping if <= 0)."""
  if config.grad_clip <= 0:
    return optax.chain(tx)
  return optax.chain(clip_by_global_norm(config.grad_clip), tx)


def _init_fn(rng: jax.Array, *, model: Any, tx: Any,
             video_shape: tuple[int, ...]) -> TrainState:
  init_rng, state_rng = jax.random.split(rng)
  keys = jax.random.split(init_rng, 1 + len(RNG_STREAMS))
  rngs = {'params': keys[0], **dict(zip(RNG_STREAMS, keys[1:]))}
  variables = model.init(rngs, jnp.zeros(video_shape, jnp.float32),
                         train=False)
  extra = set(variables) - {'params'}
  if extra:
    raise ValueError(f'model has non-param collections {sorted(extra)}; the '
                     'trainer only handles params')
  params = variables['params']
  return TrainState(step=jnp.zeros((), jnp.int32), params=params,
                    opt_state=tx.init(params), rng=state_rng, tx=tx)


def _video_shape(config) -> tuple[int, ...]:
  m = config.model
  return (1, m.num_frames, m.image_size, m.image_size, 3)


def _state_init(config, model, tx) -> tuple[Callable, TrainState]:
  """(init(rng) -> TrainState, its abstract value); None model / tx mean
  `models.create_model` / `create_optimizer`."""
  if model is None:
    model = models.create_model(config.model_name, config.model)
  if tx is None:
    tx = create_optimizer(config)[0]
  init = functools.partial(_init_fn, model=model, tx=tx,
                           video_shape=_video_shape(config))
  return init, jax.eval_shape(init, jax.ShapeDtypeStruct((2,), jnp.uint32))


def abstract_train_state(config: ml_collections.ConfigDict,
                         mesh: jax.sharding.Mesh, *, model: Any = None,
                         tx: Any = None) -> TrainState:
  """The train state as `jax.ShapeDtypeStruct`s with the mesh's shardings.

  Nothing is allocated (`jax.eval_shape`); used as the restore target and
  for compiled cost analysis.
  """
  _, abstract = _state_init(config, model, tx)
  return checkpointing.abstract_with_shardings(
      abstract, sharding.state_shardings(abstract, mesh))


def create_train_state(config: ml_collections.ConfigDict, rng: jax.Array,
                       mesh: jax.sharding.Mesh, *, model: Any = None,
                       tx: Any = None) -> TrainState:
  """Initialises the train state directly in its (replicated) sharding.

  `jax.eval_shape` gives the structure, `jax.jit(init, out_shardings=...)`
  materialises it on every device of `mesh` at once, so parameters never sit
  on one device first.

  Args:
    config: the pretraining config (uses model_name, model, optimiser fields).
    rng: uint32 [2] key (`jax.random.PRNGKey(seed)`); split into the init key
      and the state's training key.
    mesh: the device mesh.
    model: optional prebuilt module (default: `models.create_model`).
    tx: optional optax transformation (default: `create_optimizer`).

  Returns:
    TrainState with step 0.
  """
  init, abstract = _state_init(config, model, tx)
  shardings = sharding.state_shardings(abstract, mesh)
  rng = sharding.replicate(np.asarray(jax.device_get(rng), np.uint32), mesh)
  return jax.jit(init, in_shardings=sharding.replicated_sharding(mesh),
                 out_shardings=shardings)(rng)


def step_rngs(rng: jax.Array, step: jax.Array) -> dict[str, jax.Array]:
  """Named per-step keys: split(fold_in(rng, step)) into RNG_STREAMS."""
  keys = jax.random.split(jax.random.fold_in(rng, step), len(RNG_STREAMS))
  return dict(zip(RNG_STREAMS, keys))


# Params of options a checkpoint can be grown with (`config.init_from` of a
# model without them): they keep their fresh initialisation (the per-frame
# camera's tokens and zero-initialised head: the grown model starts with the
# static camera, i.e. exactly the checkpoint's renders' camera).
GROWABLE_PARAMS = ('camera_embed', 'camera_head')


def growable_missing(shapes: Any, abstract: Any) -> list[str]:
  """Param names in `abstract` but not in `shapes` that `GROWABLE_PARAMS`
  allows to start fresh ('/'-joined paths, sorted)."""
  flat_loaded = flax.traverse_util.flatten_dict(flax.core.unfreeze(shapes),
                                                sep='/')
  flat_abstract = flax.traverse_util.flatten_dict(
      flax.core.unfreeze(abstract), sep='/')
  return sorted(k for k in set(flat_abstract) - set(flat_loaded)
                if k.split('/')[0] in GROWABLE_PARAMS)


# Params with one block of rows per frame (rows per frame; None: q, the
# query tokens per frame): the encoder's and the pixel decoder's time embeddings
# ([T - 1, D], frames 1..T-1) and the Gaussian decoder's queries ([T*q, D]).
FRAME_PARAMS = {'encoder/time_embed/time_embed': 1,
                'decoder_time_embed/time_embed': 1, 'query_embed': None}


def grow_window(flat: dict[str, np.ndarray], flat_target: dict[str, Any],
                num_gaussians: int, source: str) -> tuple[dict, list[str]]:
  """A model of T0 frames' params for a window of T > T0 frames.

  Each of `FRAME_PARAMS` is extended by repeating its last frame's rows
  (the new frames start as the last trained frame, told apart by the fixed
  positional terms and by training); the rest is unchanged.

  Args:
    flat: '/'-joined name -> array, as loaded.
    flat_target: name -> the target's ShapeDtypeStruct (or array).
    num_gaussians: n, the rows per frame of 'query_embed' (q =
      num_gaussians / gaussians_per_query: `decoder_priors.num_queries`).
    source: config.init_from, named in errors.

  Returns:
    (the grown flat params, the names grown).

  Raises:
    ValueError: a frame param whose loaded rows are not a whole number of
      frames fewer than the target's, or whose other axes differ.
  """
  out, grown = dict(flat), []
  for name, per_frame in FRAME_PARAMS.items():
    if name not in flat or name not in flat_target:
      continue
    value = np.asarray(flat[name])
    shape = tuple(flat_target[name].shape)
    if value.shape == shape:
      continue
    rows = num_gaussians if per_frame is None else per_frame
    extra = shape[0] - value.shape[0]
    if (value.shape[1:] != shape[1:] or extra <= 0 or extra % rows
        or value.shape[0] < rows):
      raise ValueError(
          f'config.init_from={source!r}: {name} has shape {value.shape}; '
          f'config.init_grow_window needs fewer whole frames of {rows} '
          f'row(s) than the model\'s {shape}')
    last = value[-rows:]
    out[name] = np.concatenate([value] + [last] * (extra // rows), 0)
    grown.append(name)
  return out, grown


# Params whose shapes follow the Gaussian budget: q = n / k query rows per
# frame, k x 14 and k x 6 head columns (models/vgmae.py); `grow_budget`
# tiles the heads.
GROW_BUDGET_PARAMS = ('gaussian_head/kernel', 'delta_head/kernel')
BUDGET_PARAMS = ('query_embed',) + GROW_BUDGET_PARAMS


def grow_budget(flat: dict[str, np.ndarray], flat_target: dict[str, Any],
                per_query: int, source: str) -> tuple[dict, list[str]]:
  """A model of n0 = q Gaussians (one per query) as one of n = k q.

  The heads' columns (`GROW_BUDGET_PARAMS`) are tiled k times, so the k
  Gaussians of a query start as copies of its one Gaussian (each placed at
  its own point of the query cell's sub-grid by the mean initialisation,
  `gaussians.grid_mean_offset`); the queries and the rest are unchanged.

  Args:
    flat: '/'-joined name -> array, as loaded.
    flat_target: name -> the target's ShapeDtypeStruct (or array).
    per_query: k (model.gaussians_per_query).
    source: config.init_from, named in errors.

  Returns:
    (the grown flat params, the names grown).

  Raises:
    ValueError: a head whose loaded columns times k are not the target's.
  """
  out, grown = dict(flat), []
  for name in GROW_BUDGET_PARAMS:
    if name not in flat or name not in flat_target:
      continue
    value = np.asarray(flat[name])
    shape = tuple(flat_target[name].shape)
    if value.shape == shape:
      continue
    if value.shape[:-1] != shape[:-1] or value.shape[-1] * per_query != (
        shape[-1]):
      raise ValueError(
          f'config.init_from={source!r}: {name} has shape {value.shape}; '
          f'config.init_grow_budget needs 1/{per_query} of the model\'s '
          f'{shape} columns (a model of one Gaussian per query)')
    out[name] = np.tile(value, (1,) * (value.ndim - 1) + (per_query,))
    grown.append(name)
  return out, grown


def _check_same_structure(shapes: Any, abstract: Any, source: str,
                          allow_missing: Any = ()) -> None:
  """ValueError naming config.init_from unless the nested dict `shapes`
  (shape tuples) has the names and shapes of the params `abstract` (but
  the '/'-joined names in `allow_missing`)."""
  flat_loaded = flax.traverse_util.flatten_dict(flax.core.unfreeze(shapes),
                                                sep='/')
  flat_abstract = flax.traverse_util.flatten_dict(
      flax.core.unfreeze(abstract), sep='/')
  missing = sorted(set(flat_abstract) - set(flat_loaded) - set(allow_missing))
  unexpected = sorted(set(flat_loaded) - set(flat_abstract))
  wrong = sorted(k for k in set(flat_abstract) & set(flat_loaded)
                 if tuple(flat_loaded[k]) != tuple(flat_abstract[k].shape))
  if missing or unexpected or wrong:
    shapes = [(k, tuple(flat_loaded[k]), tuple(flat_abstract[k].shape))
              for k in wrong[:5]]
    budget = set(wrong) & set(BUDGET_PARAMS)
    hint = (f' ({", ".join(sorted(budget))}: set model.num_gaussians and '
            'model.gaussians_per_query as the checkpoint was trained, or '
            'config.init_grow_budget=True to tile the heads of a model of '
            'one Gaussian per query)'
            if budget else '')
    raise ValueError(
        f'config.init_from={source!r} does not match the model: missing '
        f'{missing[:5]}, unexpected {unexpected[:5]}, wrong shapes (saved, '
        f'model) {shapes}{hint}')


def load_init_params(path: str, abstract_state: Any, *,
                     fresh: Any = None, return_verified: bool = False,
                     grow_window_gaussians: int = 0,
                     grow_budget_per_query: int = 0) -> Any:
  """Params for `config.init_from`, placed like `abstract_state.params`.

  Args:
    path: an `.npz` from `checkpointing.export_npz` (checked against the
      digest in its `.json`), a checkpoint directory, or a workdir
      containing `checkpoints/` (its newest step that passes its integrity
      check is used; only its params are read, so the run that wrote it may
      have had another optimiser, e.g. `config.delta_lr_mult`).
    abstract_state: TrainState of ShapeDtypeStructs with shardings.
    fresh: the freshly initialised params; with it, params of
      `GROWABLE_PARAMS` the checkpoint lacks keep these values.
    return_verified: also return whether digests vouched for the params.
    grow_window_gaussians: n > 0: the `.npz` may hold a model of fewer
      frames; its per-frame params grow to this model's window
      (`grow_window`, config.init_grow_window; n is the query rows per
      frame, num_gaussians / gaussians_per_query).
    grow_budget_per_query: k > 1: the `.npz` may hold a model of one
      Gaussian per query; its heads grow to k Gaussians per query
      (`grow_budget`, config.init_grow_budget).

  Returns:
    The params pytree (jax.Arrays in the abstract shardings); the names
    kept fresh are logged in one line. With `return_verified`, (params,
    verified), verified False for a release file or checkpoint from before
    digests existed.
  """
  target = abstract_state.params
  flat_target = flax.traverse_util.flatten_dict(flax.core.unfreeze(target),
                                                sep='/')
  if path.endswith('.npz'):
    loaded = checkpointing.load_npz(path)
    verified = checkpoint_digests.verify_release(path)  # warned once above
    if grow_window_gaussians or grow_budget_per_query > 1:
      flat_loaded = flax.traverse_util.flatten_dict(
          flax.core.unfreeze(loaded), sep='/')
      if grow_window_gaussians:
        flat_loaded, grown_rows = grow_window(
            flat_loaded, flat_target, int(grow_window_gaussians), path)
        if grown_rows:
          logging.info('config.init_from=%s: %s grown to the model\'s '
                       'window (the last frame\'s rows repeated)', path,
                       ', '.join(grown_rows))
      if grow_budget_per_query > 1:
        flat_loaded, tiled = grow_budget(
            flat_loaded, flat_target, int(grow_budget_per_query), path)
        if tiled:
          logging.info('config.init_from=%s: %s tiled %d times (each '
                       'query\'s Gaussians start as copies of its one)',
                       path, ', '.join(tiled), grow_budget_per_query)
      loaded = flax.traverse_util.unflatten_dict(flat_loaded, sep='/')
    shapes = jax.tree.map(np.shape, loaded)
  elif grow_window_gaussians or grow_budget_per_query > 1:
    what = ('init_grow_window' if grow_window_gaussians else
            'init_grow_budget')
    raise ValueError(f'config.{what}: needs config.init_from to '
                     f'be a release .npz, got {path!r}')
  else:
    with checkpointing.Checkpointer(checkpointing.checkpoint_directory(path),
                                    read_only=True) as ckpt:
      if not ckpt.all_steps():
        raise ValueError(f'config.init_from={path!r}: no checkpoint in it')
      step = ckpt.usable_step()  # the newest that passes its check
      shapes = ckpt.saved_params_shapes(step)
  grown = growable_missing(shapes, target) if fresh is not None else []
  # Checked first: a restore would fit another model's arrays into these
  # shapes without a word.
  _check_same_structure(shapes, target, path, allow_missing=grown)
  if path.endswith('.npz'):
    flat = flax.traverse_util.flatten_dict(flax.core.unfreeze(loaded),
                                           sep='/')
    def place(value, target):  # every process has the whole file
      value = np.asarray(value, target.dtype)
      return jax.make_array_from_callback(value.shape, target.sharding,
                                          lambda index: value[index])
    restored = {k: place(flat[k], flat_target[k]) for k in flat_target
                if k not in grown}
  else:
    # Params only (the run that wrote them may have had another optimiser).
    partial_target = flax.traverse_util.unflatten_dict(
        {k: v for k, v in flat_target.items() if k not in grown}, sep='/')
    with checkpointing.Checkpointer(checkpointing.checkpoint_directory(path),
                                    read_only=True) as ckpt:
      restored = flax.traverse_util.flatten_dict(
          flax.core.unfreeze(ckpt.restore_params(partial_target, step)),
          sep='/')
      verified = ckpt.last_restore.verified
  if grown:
    flat_fresh = flax.traverse_util.flatten_dict(flax.core.unfreeze(fresh),
                                                 sep='/')
    restored.update({k: flat_fresh[k] for k in grown})
    logging.info('config.init_from=%s has no %s: freshly initialised', path,
                 ', '.join(grown))
  params = flax.traverse_util.unflatten_dict(restored, sep='/')
  return (params, verified) if return_verified else params
