"""Video-GMAE pretraining: pure train/eval steps and `train_and_evaluate`.

The state and optimiser are `train_state`'s, the loop is `loop.run_steps`
(shared with the readout); this module adds the pretraining steps, the
held-out reconstruction eval (`evaluate_clips`) and the run's outputs.

Data parallelism is `jax.jit` + `NamedSharding` over a 1-D `'data'` mesh
(`train.sharding`): the batch is split over devices along axis 0, the
train state is replicated, XLA inserts the gradient all-reduce. The same code
runs on 1 CPU, on N forced CPU devices and on many hosts after
`jax.distributed.initialize()` (see `vgmae_jax.main`, docs/training.md).

Resume order in `train_and_evaluate`: the newest checkpoint in
`<workdir>/checkpoints` that passes its integrity check, else
`config.init_from` (params only, from a checkpoint directory or an `.npz` of
`checkpointing.export_npz`, checked the same way), else scratch. Step convention: `state.step` = number of completed updates; the
checkpoint at step s holds the state after s updates and the data iterator
restarts at batch index s.
"""
import functools
import os
from typing import Any, Callable, Mapping

from absl import logging
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from vgmae_jax import models
from vgmae_jax.models import decoder_priors
from vgmae_jax.train import checkpointing
from vgmae_jax.train import delta_head
from vgmae_jax.train import finite_guard
from vgmae_jax.train import grad_accum
from vgmae_jax.train import interruptions
from vgmae_jax.train import loop
from vgmae_jax.train import losses
from vgmae_jax.train import metric_writers
from vgmae_jax.train import run_status
from vgmae_jax.train import sharding
from vgmae_jax.train import train_state
from vgmae_jax.viz import draw
from vgmae_jax.viz import media_io
from vgmae_jax.viz import model_pictures
from vgmae_jax.viz import plots


def train_step(state: train_state.TrainState, batch: Mapping[str, jax.Array], *,
               model: Any, loss_fn: Callable, lr_fn: Callable,
               grad_accum_steps: int = 1
               ) -> tuple[train_state.TrainState, dict[str, jax.Array]]:
  """One optimiser update (pure; bind keywords with functools.partial).

  Args:
    state: the train state (replicated).
    batch: {'video': float32 [B, T, H, W, 3] in [0, 1]}, sharded over 'data'.
    model: the linen module; called as `apply(..., video, train=True)`.
    loss_fn: `losses.LOSSES[name]`, (out, aux, batch) -> (loss, metrics).
    lr_fn: the schedule (for logging the lr of this update).
    grad_accum_steps: micro-batches averaged into this update
      (vgmae_jax/train/grad_accum.py; micro-batch i folds i into the rngs).

  Returns:
    (new_state, metrics): metrics are float32 scalars: 'loss', the loss
    function's metrics (e.g. 'psnr'), 'psnr_floor' (mean-colour PSNR of the
    batch), 'lr', 'l2_grads', 'l2_params' (after the update), 'l2_updates'
    and 'nonfinite' (`finite_guard.nonfinite_code`: 0 = the update was
    applied; otherwise params and opt_state are those of `state`).
  """
  rngs = train_state.step_rngs(state.rng, state.step)

  def compute_loss(params, micro_batch, index):
    micro_rngs = rngs if grad_accum_steps == 1 else {
        k: jax.random.fold_in(key, index) for k, key in rngs.items()}
    out, aux = model.apply({'params': params}, micro_batch['video'],
                           train=True, rngs=micro_rngs)
    return loss_fn(out, aux, micro_batch)

  (loss, metrics), grads = grad_accum.value_and_grad(
      compute_loss, state.params, batch, grad_accum_steps)
  # One fused finiteness check; a non-finite update is not applied.
  params, opt_state, l2_updates, code = finite_guard.guarded_update(
      state.tx, loss, grads, state.params, state.opt_state)
  metrics = {
      'loss': loss,
      **metrics,
      'psnr_floor': losses.mean_color_psnr(batch['video']),
      'lr': lr_fn(state.step),
      'l2_grads': optax.global_norm(grads),
      'l2_params': optax.global_norm(params),
      'l2_updates': l2_updates,
      finite_guard.CODE_KEY: code,
  }
  new_state = state.replace(step=state.step + 1, params=params,
                            opt_state=opt_state)
  return new_state, jax.tree.map(lambda x: jnp.asarray(x, jnp.float32),
                                 metrics)


def eval_step(params: Any, batch: Mapping[str, jax.Array], rng: jax.Array, *,
              model: Any, loss_fn: Callable) -> dict[str, jax.Array]:
  """Held-out reconstruction with the training mask ratio, per clip.

  Args:
    params: model params.
    batch: {'video': float32 [B, T, H, W, 3] in [0, 1]}.
    rng: key for the 'masking' stream (fixed across evals => same masks).
    model, loss_fn: as in `train_step`.

  Returns:
    dict of float32 [B]: 'loss' (the batch loss, broadcast), 'psnr' (each
    clip's PSNR of the clipped render, dB; only for models with a render),
    'psnr_full' (the same with mask ratio 0, i.e. the encoder sees every
    token, as the zero-shot tracker runs it; models with a render) and
    'psnr_floor' (each clip's mean-colour PSNR).
  """
  video = batch['video']
  out, aux = model.apply({'params': params}, video, train=False,
                         rngs={'masking': rng})
  loss, _ = loss_fn(out, aux, batch)
  b = video.shape[0]
  result = {
      'loss': jnp.full((b,), loss, jnp.float32),
      'psnr_floor': jax.vmap(lambda v: losses.mean_color_psnr(v[None]))(video),
  }
  if 'render' in out:
    result['psnr'] = losses.psnr_per_clip(
        jnp.clip(out['render'], 0.0, 1.0), video)
    full, _ = model.apply({'params': params}, video, train=False,
                          mask_ratio=0.0)
    result['psnr_full'] = losses.psnr_per_clip(
        jnp.clip(full['render'], 0.0, 1.0), video)
  return result


def jit_steps(model: Any, loss_fn: Callable, lr_fn: Callable,
              state_shardings: Any, mesh: jax.sharding.Mesh,
              grad_accum_steps: int = 1) -> tuple[Callable, Callable]:
  """Jits `train_step` and `eval_step` with explicit shardings.

  Args:
    model, loss_fn, lr_fn: bound into the steps with functools.partial.
    state_shardings: train_state.TrainState of NamedShardings (e.g. replicated).
    mesh: the mesh; batches are sharded over 'data'.

  Returns:
    (train_fn, eval_fn): `train_fn(state, batch) -> (state, metrics)` donates
    `state`; `eval_fn(params, batch, rng) -> per-clip metrics` (replicated).
  """
  data_sh = sharding.data_sharding(mesh)
  rep = sharding.replicated_sharding(mesh)
  train_fn = jax.jit(
      functools.partial(train_step, model=model, loss_fn=loss_fn, lr_fn=lr_fn,
                        grad_accum_steps=grad_accum_steps),
      in_shardings=(state_shardings, data_sh),
      out_shardings=(state_shardings, rep), donate_argnums=0)
  eval_fn = jax.jit(
      functools.partial(eval_step, model=model, loss_fn=loss_fn),
      in_shardings=(state_shardings.params, data_sh, rep), out_shardings=rep)
  return train_fn, eval_fn


_OPTIMIZER_FIELDS = ('lr', 'warmup_steps', 'total_steps', 'weight_decay',
                     'b1', 'b2', 'grad_clip', 'delta_lr_mult',
                     'grad_accum_steps')


@functools.lru_cache(maxsize=4)
def _cached_components(model_name, model_config, optimizer_items, mesh):
  """(model, tx, lr_fn, train_fn, eval_fn), reused across calls in a process.

  Repeated `train_and_evaluate` calls with the same model, optimiser and mesh
  (notebooks, resume tests) then reuse the compiled steps.
  """
  config = ml_collections.ConfigDict(
      {'model_name': model_name, 'model': model_config.as_configdict(),
       **dict(optimizer_items)})
  model = models.create_model(model_name, model_config)
  tx, lr_fn = train_state.create_optimizer(config)
  abstract = train_state.abstract_train_state(config, mesh, model=model, tx=tx)
  train_fn, eval_fn = jit_steps(model,
                                losses.make_loss_fn(model_name, model_config),
                                lr_fn,
                                jax.tree.map(lambda x: x.sharding, abstract),
                                mesh, config.grad_accum_steps)
  return model, tx, lr_fn, train_fn, eval_fn


def _restore_or_initialize(config, mesh, model, tx, ckpt):
  """Resume order: workdir checkpoint, then config.init_from, then scratch.

  The workdir's newest checkpoint that passes its integrity check is used
  (`checkpointing.Checkpointer.restore`: failing ones are reported and moved
  aside; none passing raises `NoVerifiedCheckpointError`).

  Returns:
    (state, start_step, description, verified): `verified` is False when
    the state comes from a checkpoint or release file without digests.
  """
  abstract = train_state.abstract_train_state(config, mesh, model=model, tx=tx)
  if ckpt.all_steps():
    state, meta = ckpt.restore(abstract)
    step, verified = ckpt.last_restore
    start = int(meta['data']['start_step'])
    if int(jax.device_get(state.step)) != step:
      raise ValueError(f'checkpoint {step} in {ckpt.directory} holds state '
                       f'step {int(state.step)}')
    how = f'resumed from {ckpt.directory} at step {step}'
    return state, start, how + ('' if verified else ' (unverified)'), verified
  state = train_state.create_train_state(
      config, jax.random.PRNGKey(config.seed), mesh, model=model, tx=tx)
  if config.init_from:
    params, verified = train_state.load_init_params(
        config.init_from, abstract, fresh=state.params, return_verified=True,
        grow_window_gaussians=(decoder_priors.num_queries(config.model)
                               if config.init_grow_window else 0),
        grow_budget_per_query=(int(config.model.gaussians_per_query)
                               if config.init_grow_budget else 0))
    params = delta_head.scale_delta_head(params,
                                         float(config.init_delta_scale))
    return (state.replace(params=params), 0,
            f'params initialised from {config.init_from}', verified)
  return state, 0, 'initialised from scratch', True


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str, *,
                       stop_at_step: int | None = None,
                       preemption: Any = None,
                       after_training: run_status.AfterTrainingFn | None = None
                       ) -> train_state.TrainState:
  """Trains (resuming if possible), evaluates and writes the run's files.

  Args:
    config: the pretraining config (configs/pretrain.py).
    workdir: run directory: checkpoints/, metrics.jsonl, tensorboard/,
      final_metrics.json, training_curve.png, reconstruction.png
      (held-out inputs, masked inputs, renders, errors).
    stop_at_step: if set, save and return once `state.step` reaches it (as
      on preemption; a later call resumes). For time-limited jobs and tests.
    preemption: a `interruptions.PreemptionWatcher` (default: a new one
      handling SIGTERM).
    after_training: `(config, workdir, params) -> metrics dict or None`,
      run after the final eval when `config.track_eval.enabled`
      (`run_post_training_eval`); its metrics join final_metrics.json.

  Returns:
    The final (or last saved) TrainState.

  A finished workdir (`run_status.is_finished`) is not rewritten: the
  restored state is returned.

  Raises:
    FloatingPointError: a non-finite step (`finite_guard`); the newest
      checkpoint is the last finite one (a non-finite state is never saved).
    run_status.TrackEvalError: the post-training tracking eval failed; the
      training outputs and checkpoint are written first.
  """
  watcher = preemption or interruptions.PreemptionWatcher()
  try:
    return _train_and_evaluate(config, workdir, stop_at_step, watcher,
                               after_training)
  finally:
    if preemption is None:
      watcher.restore_handlers()


def _train_and_evaluate(config, workdir, stop_at_step, watcher,
                        after_training):
  """The body of `train_and_evaluate`."""
  # Imported here: it pulls in TensorFlow, which `train` itself never needs.
  # pylint: disable-next=g-import-not-at-top
  from vgmae_jax.data import input_pipeline
  mesh = sharding.make_mesh()
  logging.info('Devices: %s', sharding.describe(mesh))
  is_main = jax.process_index() == 0
  grad_accum.check_batch(config.batch_size, config.grad_accum_steps,
                         mesh.devices.size)
  model, tx, _, p_train_step, p_eval_step = _cached_components(
      config.model_name, ml_collections.FrozenConfigDict(config.model),
      tuple((k, config[k]) for k in _OPTIMIZER_FIELDS if k in config), mesh)
  ckpt = checkpointing.Checkpointer(os.path.join(workdir, 'checkpoints'),
                                    keep=config.keep_checkpoints)
  state, start, how, verified = _restore_or_initialize(config, mesh, model,
                                                       tx, ckpt)
  if start >= config.total_steps and run_status.is_finished(config, workdir):
    logging.info('%s', run_status.finished_line(workdir))
    ckpt.close()
    return state  # finished: final_metrics.json etc. are not rewritten
  logging.info('Train state %s (%d params).', how, sum(
      x.size for x in jax.tree.leaves(state.params)))
  writer = metric_writers.MetricWriter(workdir, enabled=is_main)
  writer.truncate_after(start)
  if is_main:
    with open(os.path.join(workdir, 'config.json'), 'w') as f:
      f.write(config.to_json_best_effort(indent=2))

  run_eval = _HeldOutEval(config, p_eval_step, mesh, writer,
                          input_pipeline.create_eval_clips)
  timer = loop.StepTimer(config.total_steps)
  iterator = None
  if start < config.total_steps:
    iterator = input_pipeline.create_pretrain_iterator(
        config, split='train', seed=config.seed,
        process_index=jax.process_index(),
        process_count=jax.process_count(), start_step=start)
    logging.info('Training steps %d..%d, global batch %d (%d per process).',
                 start + 1, config.total_steps, config.batch_size,
                 sharding.local_batch_size(config.batch_size, mesh))
  try:
    state, last_row, stopped = loop.run_steps(
        config, state, p_train_step, iterator, start=start, mesh=mesh,
        ckpt=ckpt, writer=writer, watcher=watcher, timer=timer,
        stop_at_step=stop_at_step, run_eval=run_eval,
        start_verified=verified)
  finally:
    if hasattr(iterator, 'close'):
      iterator.close()
    ckpt.wait_until_finished()
  if stopped:
    ckpt.close()
    writer.close()
    return state
  _finish_run(config, workdir, model, state, last_row, timer, run_eval,
              ckpt, writer, after_training)
  return state


class _HeldOutEval:
  """`run_eval(step, params)` of the loop: the held-out reconstruction eval
  (`evaluate_clips`), its clips built on first use, written under 'eval'."""

  def __init__(self, config, p_eval_step, mesh, writer, create_eval_clips):
    self._config, self._step_fn = config, p_eval_step
    self._mesh, self._writer = mesh, writer
    self._create = create_eval_clips
    self.rng = jax.random.fold_in(jax.random.PRNGKey(config.seed), 0x5EED)
    self.clips = None

  def __call__(self, step, params):
    if self.clips is None:
      self.clips = self._create(self._config, self._config.eval_num_clips)
    metrics = evaluate_clips(self._step_fn, params, self.clips, self._mesh,
                             self.rng, self._config.batch_size)
    self._writer.write(step, metrics, prefix='eval')
    log_eval_side_by_side(step, metrics)
    return metrics


def _finish_run(config, workdir, model, state, last_row, timer, run_eval,
                ckpt, writer, after_training):
  """After the last step: the final eval, final_metrics.json, the
  post-training (tracking) eval and the pictures; closes ckpt and writer.
  A failed tracking eval is re-raised after everything else is written."""
  is_main = jax.process_index() == 0
  final_step = int(jax.device_get(state.step))
  final = {'step': final_step, 'wall_time_s': timer.elapsed(),
           **{f'train/{k}': v for k, v in last_row.items()}}
  final.update(run_eval(final_step, state.params))
  ckpt.close()
  if is_main:
    metric_writers.write_json(os.path.join(workdir, 'final_metrics.json'),
                              final)
  try:
    tracking, tracking_error = run_status.run_post_training_eval(
        config, workdir, state, after_training), None
  except run_status.TrackEvalError as e:
    cause = e.__cause__
    tracking = {'track_eval/error': f'{type(cause).__name__}: {cause}'}
    tracking_error = e
  if is_main:
    if tracking:
      final.update({k if '/' in k else f'track/{k}': v
                    for k, v in dict(tracking).items()})
      metric_writers.write_json(os.path.join(workdir, 'final_metrics.json'),
                                final)
    plots.plot_training_curves(metric_writers.read_jsonl(writer.jsonl_path),
                               os.path.join(workdir, 'training_curve.png'))
    try:
      save_reconstruction_png(
          model, jax.device_get(state.params), run_eval.clips,
          os.path.join(workdir, 'reconstruction.png'), rng=run_eval.rng)
    except Exception:  # pylint: disable=broad-except
      logging.exception('Could not draw reconstruction.png.')
  writer.close()
  if tracking_error is not None:
    raise tracking_error


def log_eval_side_by_side(step: int, metrics: Mapping[str, float]) -> str:
  """Prints (process 0) and returns the eval line: PSNR next to the floor.

  'eval @ step s: reconstruction PSNR x dB vs mean-colour floor y dB (+z dB)'
  and, where present, '; unmasked x' dB (+z' dB)' (`eval/psnr_full`).
  """
  if 'eval/psnr' not in metrics:
    loss = metrics.get('eval/loss', float('nan'))
    line = f'eval @ step {step}: loss {loss:.4f}'
  else:
    psnr, floor = metrics['eval/psnr'], metrics['eval/psnr_floor']
    line = (f'eval @ step {step}: reconstruction PSNR {psnr:.2f} dB vs '
            f'mean-colour floor {floor:.2f} dB ({psnr - floor:+.2f} dB)')
    if 'eval/psnr_full' in metrics:
      full = metrics['eval/psnr_full']
      line += f'; unmasked {full:.2f} dB ({full - floor:+.2f} dB)'
  if jax.process_index() == 0:
    print(line, flush=True)
  return line


def evaluate_clips(eval_fn: Callable, params: Any, clips: np.ndarray,
                   mesh: jax.sharding.Mesh, rng: jax.Array,
                   batch_size: int) -> dict[str, float]:
  """Means of `eval_fn` per-clip metrics over `clips` [n, T, H, W, 3].

  Every process holds all clips (deterministic); chunks are padded to a
  multiple of the device count and the padding is dropped.
  """
  ndev = mesh.devices.size
  chunk = max(ndev, -(-min(batch_size, len(clips)) // ndev) * ndev)
  data_sharding = sharding.data_sharding(mesh)
  sums, count = {}, 0
  for i, start in enumerate(range(0, len(clips), chunk)):
    part = np.asarray(clips[start:start + chunk], np.float32)
    valid = len(part)
    if valid < chunk:
      part = np.concatenate([part, np.repeat(part[:1], chunk - valid, 0)])
    video = jax.make_array_from_callback(part.shape, data_sharding,
                                         lambda idx, p=part: p[idx])
    key = sharding.replicate(jax.device_get(jax.random.fold_in(rng, i)), mesh)
    out = jax.device_get(eval_fn(params, {'video': video}, key))
    for k, v in out.items():
      sums[k] = sums.get(k, 0.0) + float(np.sum(v[:valid]))
    count += valid
  return {f'eval/{k}': v / max(count, 1) for k, v in sums.items()}


def save_reconstruction_png(model: Any, params: Any, clips: np.ndarray,
                            path: str, *, rng: jax.Array,
                            num_clips: int = 2) -> None:
  """Writes held-out input frames next to their masked input and renders.

  Args:
    model: the pretraining model (vgmae: `out['render']`; other models are
      skipped).
    params: its params (replicated or host-local).
    clips: float32 [n, T, S, S, 3] in [0, 1] held-out clips.
    path: output PNG.
    rng: masking key (the training mask ratio is used, as in eval).
    num_clips: how many clips (rows of panels) to draw.
  """
  video = jnp.asarray(clips[:num_clips])
  out, aux = jax.jit(lambda p, v: model.apply(
      {'params': p}, v, train=False, rngs={'masking': rng}))(params, video)
  if 'render' not in out:
    logging.info('No render to draw for this model; skipping %s.', path)
    return
  renders = np.clip(np.asarray(jax.device_get(out['render'])), 0., 1.)
  mask = np.asarray(jax.device_get(aux['mask']))
  side = clips.shape[2] // model.config.patch_size
  panels = []
  for i in range(renders.shape[0]):
    masked = model_pictures.mask_video(clips[i], mask[i],
                                       grid=(clips.shape[1], side, side))
    panels.append(plots.reconstruction_figure(
        clips[i], renders[i], masked=masked, title=f'held-out clip {i}'))
  media_io.save_png(draw.image_grid([[p] for p in panels]), path)
