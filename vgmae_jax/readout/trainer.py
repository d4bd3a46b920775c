r"""Supervised tracking readout: frozen or finetuned encoder (paper section 5).

  python -m vgmae_jax.readout.trainer --config=configs/readout.py:tiny \
      --config.init_from=/tmp/tiny --workdir=/tmp/tiny_readout [--sweep]

Model: `readout.TrackingModel` (encoder without masking + cross-attention
readout); its 'encoder' params are copied from a pretraining checkpoint's
params['encoder'] (Video-GMAE or the pixel-MAE baseline; `config.init_from`).
Modes: 'frozen' (the encoder gets no gradient, `stop_gradient` in the model,
and no update: `optax.multi_transform` sends the encoder subtree to
`optax.set_to_zero`, so AdamW's weight decay cannot move it either) and
'finetune' (everything trains). Optimiser: `train_state.adamw_optimizer`
(AdamW, warm-up + cosine, clipping, no decay on 1-D params) with the
readout config's values.

Loss (`readout_loss`, as in the authors' code): huber_weight (100) x
Huber(delta 1) on normalised (x, y), averaged over the coordinates of points
visible in the target, + occlusion_weight (0.1) x BCE(occlusion logit,
target occluded) averaged over all points and frames.

Training mirrors `train.trainer`: one pure `train_step(state, batch)`,
jitted with the batch sharded over the 'data' mesh axis and the state
replicated (`train.sharding`); resume order workdir checkpoint, then
`init_from`, then a random encoder; `metrics.jsonl` + TensorBoard via
`metric_writers`; Orbax checkpoints via `checkpointing` (state + config +
data position; data is deterministic per step, `track_pipeline`). At the end
the readout is scored on held-out videos (`readout.predict`, TAP-Vid
metrics, next to the zero-motion floor) and `final_metrics.json` is written.
"""
import functools
import json
import os
from typing import Any, Callable, Mapping, Sequence

from absl import flags
from absl import logging
import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from vgmae_jax import cli
from vgmae_jax.data import photo_sets
from vgmae_jax.evals import loading
from vgmae_jax.models import readout
from vgmae_jax.readout import predict as readout_predict
from vgmae_jax.train import checkpointing
from vgmae_jax.train import interruptions
from vgmae_jax.train import loop
from vgmae_jax.train import metric_writers
from vgmae_jax.train import sharding
from vgmae_jax.train import train_state

_OPTIMIZER_FIELDS = ('lr', 'warmup_steps', 'total_steps', 'weight_decay',
                     'b1', 'b2', 'grad_clip')


def readout_loss(out: Mapping[str, jax.Array], batch: Mapping[str, Any], *,
                 huber_weight: float = 100.0, huber_delta: float = 1.0,
                 occlusion_weight: float = 0.1
                 ) -> tuple[jax.Array, dict[str, jax.Array]]:
  """The readout loss (module docstring).

  Args:
    out: TrackingModel output: 'tracks' [B, Q, T, 2] normalised (x, y),
      'occlusion_logit' [B, Q, T].
    batch: 'target_tracks' [B, Q, T, 2] normalised, 'target_occluded' bool
      [B, Q, T].
    huber_weight, huber_delta, occlusion_weight: loss settings.

  Returns:
    (loss, metrics) with metrics 'huber', 'bce' (unweighted terms),
    'occlusion_accuracy' and 'position_error' (mean normalised distance of
    visible points).
  """
  target = jnp.asarray(batch['target_tracks'], jnp.float32)
  occluded = jnp.asarray(batch['target_occluded'], bool)
  visible = (~occluded).astype(jnp.float32)
  err = optax.huber_loss(out['tracks'], target, delta=huber_delta)
  count = jnp.maximum(visible.sum(), 1.0)
  huber = jnp.sum(err * visible[..., None]) / (2.0 * count)
  bce = jnp.mean(optax.sigmoid_binary_cross_entropy(
      out['occlusion_logit'], occluded.astype(jnp.float32)))
  loss = huber_weight * huber + occlusion_weight * bce
  dist = jnp.linalg.norm(out['tracks'] - target, axis=-1)
  metrics = {
      'huber': huber, 'bce': bce,
      'occlusion_accuracy': jnp.mean(
          ((out['occlusion_logit'] > 0) == occluded).astype(jnp.float32)),
      'position_error': jnp.sum(dist * visible) / count,
  }
  return loss, metrics


def param_labels(params: Any, mode: str) -> Any:
  """'frozen' for params['encoder'] leaves in frozen mode, else 'train'."""
  return {k: jax.tree.map(
      lambda _, k=k: 'frozen' if (k == 'encoder' and mode == 'frozen')
      else 'train', v) for k, v in params.items()}


def create_optimizer(config: ml_collections.ConfigDict
                     ) -> tuple[optax.GradientTransformation, Callable]:
  """`train_state.adamw_optimizer`; frozen: the encoder goes to set_to_zero."""
  tx, lr_fn = train_state.adamw_optimizer(config)
  if config.mode == 'frozen':
    tx = optax.multi_transform(
        {'train': tx, 'frozen': optax.set_to_zero()},
        functools.partial(param_labels, mode='frozen'))
  return tx, lr_fn


def _init_fn(rng, *, model, tx, shapes):
  init_rng, state_rng = jax.random.split(rng)
  video_shape, query_shape = shapes
  variables = model.init({'params': init_rng},
                         jnp.zeros(video_shape, jnp.float32),
                         jnp.zeros(query_shape, jnp.float32))
  params = flax.core.unfreeze(variables)['params']
  return train_state.TrainState(step=jnp.zeros((), jnp.int32), params=params,
                                opt_state=tx.init(params), rng=state_rng, tx=tx)


def _shapes(config):
  m = config.model
  return ((1, m.num_frames, m.image_size, m.image_size, 3),
          (1, config.data.num_tracks, 3))


def _abstract_and_init(config, mesh, model, tx):
  init = functools.partial(_init_fn, model=model, tx=tx,
                           shapes=_shapes(config))
  abstract = jax.eval_shape(init, jax.ShapeDtypeStruct((2,), jnp.uint32))
  shardings = sharding.state_shardings(abstract, mesh)
  return (checkpointing.abstract_with_shardings(abstract, shardings),
          jax.jit(init, in_shardings=sharding.replicated_sharding(mesh),
                  out_shardings=shardings))


def train_step(state: train_state.TrainState, batch: Mapping[str, jax.Array], *,
               model: readout.TrackingModel, lr_fn: Callable,
               loss_weights: Mapping[str, float]
               ) -> tuple[train_state.TrainState, dict[str, jax.Array]]:
  """One update (pure; bind keywords with functools.partial).

  Args:
    state: replicated train state.
    batch: `track_pipeline` batch, sharded over 'data'.
    model: the TrackingModel (frozen models stop gradients at the tokens).
    lr_fn: schedule (logged).
    loss_weights: `readout_loss` keywords.

  Returns:
    (new_state, metrics): 'loss', the `readout_loss` metrics, 'lr',
    'l2_grads', 'l2_params', 'l2_updates' (float32 scalars).
  """
  rngs = train_state.step_rngs(state.rng, state.step)

  def compute_loss(params):
    out = model.apply({'params': params}, batch['video'], batch['queries'],
                      train=True, rngs={'dropout': rngs['dropout']})
    return readout_loss(out, batch, **loss_weights)

  (loss, metrics), grads = jax.value_and_grad(compute_loss, has_aux=True)(
      state.params)
  updates, opt_state = state.tx.update(grads, state.opt_state, state.params)
  params = optax.apply_updates(state.params, updates)
  if model.frozen:  # bit-identical encoder (p + 0 could flip a -0.0)
    params = {**params, 'encoder': state.params['encoder']}
  metrics = {'loss': loss, **metrics, 'lr': lr_fn(state.step),
             'l2_grads': optax.global_norm(grads),
             'l2_params': optax.global_norm(params),
             'l2_updates': optax.global_norm(updates)}
  new_state = state.replace(step=state.step + 1, params=params,
                            opt_state=opt_state)
  return new_state, jax.tree.map(lambda x: jnp.asarray(x, jnp.float32),
                                 metrics)


@functools.lru_cache(maxsize=8)
def _components(frozen_config, mesh):
  """(model, abstract state, init_fn, train_fn), reused within a process."""
  config = ml_collections.ConfigDict(frozen_config)
  model = readout_predict.create_model(config)
  tx, lr_fn = create_optimizer(config)
  abstract, init_fn = _abstract_and_init(config, mesh, model, tx)
  state_sh = jax.tree.map(lambda x: x.sharding, abstract)
  train_fn = jax.jit(
      functools.partial(train_step, model=model, lr_fn=lr_fn,
                        loss_weights=dict(config.loss)),
      in_shardings=(state_sh, sharding.data_sharding(mesh)),
      out_shardings=(state_sh, sharding.replicated_sharding(mesh)),
      donate_argnums=0)
  return model, abstract, init_fn, train_fn


def components(config: ml_collections.ConfigDict, mesh: jax.sharding.Mesh):
  """(model, abstract_state, init_fn, train_fn) for `config` on `mesh`."""
  key = ml_collections.FrozenConfigDict({
      'mode': config.mode,
      'model': readout_predict.encoder_config(config.model),
      'readout': config.readout, 'loss': config.loss,
      'data': {'num_tracks': config.data.num_tracks},
      **{k: config[k] for k in _OPTIMIZER_FIELDS}})
  return _components(key, mesh)


def load_encoder_params(config: ml_collections.ConfigDict) -> Any:
  """params['encoder'] of the pretraining checkpoint `config.init_from`.

  Raises:
    ValueError: its encoder fields differ from `config.model`.
  """
  path = config.init_from
  pre_cfg = ''
  if path.endswith('.npz') and not os.path.isfile(path[:-4] + '.json'):
    pre_cfg = config.pretrain_config
  pre, _, params = loading.load_model(path, pretrain_config=pre_cfg)
  wrong = {k: (pre.model[k], config.model[k])
           for k in readout_predict.ENCODER_FIELDS
           if pre.model[k] != config.model[k]}
  if wrong:
    raise ValueError(
        f'config.init_from={path!r}: the pretrained encoder has '
        + ', '.join(f'model.{k}={a!r} (config has {b!r})'
                    for k, (a, b) in wrong.items())
        + '; pass --config.model.<field>=<value> to match it')
  return jax.device_get(flax.core.unfreeze(params)['encoder'])


def _with_encoder(state, encoder, abstract):
  target = abstract.params['encoder']
  got = jax.tree.map(np.shape, encoder)
  want = jax.tree.map(lambda x: tuple(x.shape), target)
  if got != want:
    raise ValueError('config.init_from: encoder params do not match the '
                     'readout model (check config.model)')
  placed = jax.tree.map(lambda x, t: jax.device_put(
      np.asarray(x, t.dtype), t.sharding), encoder, target)
  return state.replace(params={**state.params, 'encoder': placed})


def _format_line(step, total, row):
  def get(key, fmt):
    return format(row[key], fmt) if key in row else '-'
  return (f'step {step:>6d}/{total} | loss {get("loss", ".4f")} | huber '
          f'{get("huber", ".5f")} | bce {get("bce", ".4f")} | occ acc '
          f'{get("occlusion_accuracy", ".3f")} | lr {get("lr", ".2e")} | '
          f'{get("steps_per_s", ".2f")} steps/s | ETA '
          f'{metric_writers.format_duration(row.get("eta_s", float("nan")))}')


def _eval_row(evaluation):
  return {f'eval/{name}/{metric}': float(value)
          for name, means in evaluation['means'].items()
          for metric, value in means.items()}


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str, *,
                       examples: Any = None, stop_at_step: int | None = None
                       ) -> tuple[train_state.TrainState, dict[str, Any]]:
  """Trains the readout (resuming), evaluates, writes the run's files.

  Args:
    config: the readout config (configs/readout.py).
    workdir: checkpoints/, metrics.jsonl, tensorboard/, config.json,
      final_metrics.json, eval_metrics.json (header, means, per video).
    examples: held-out eval examples (default `create_eval_examples`).
    stop_at_step: save and return once this step is reached.

  Returns:
    (state, final metrics dict with 'eval/readout/average_jaccard', ...).
  """
  from vgmae_jax.data import track_pipeline  # pylint: disable=g-import-not-at-top
  mesh = sharding.make_mesh()
  is_main = jax.process_index() == 0
  model, abstract, init_fn, train_fn = components(config, mesh)
  ckpt = checkpointing.Checkpointer(os.path.join(workdir, 'checkpoints'),
                                    keep=config.keep_checkpoints)
  verified = True
  if ckpt.all_steps():  # the newest checkpoint that passes its check
    state, meta = ckpt.restore(abstract)
    step, verified = ckpt.last_restore
    start, how = int(meta['data']['start_step']), f'resumed at {step}'
  else:
    state = init_fn(np.asarray(jax.random.PRNGKey(config.seed), np.uint32))
    start, how = 0, 'random encoder'
    if config.init_from:
      state = _with_encoder(state, load_encoder_params(config), abstract)
      how = f'encoder from {config.init_from}'
  logging.info('Readout (%s) state: %s.', config.mode, how)
  writer = metric_writers.MetricWriter(workdir, enabled=is_main)
  writer.truncate_after(start)
  if is_main:
    with open(os.path.join(workdir, 'config.json'), 'w') as f:
      f.write(config.to_json_best_effort(indent=2))
  if examples is None and config.eval.num_videos != 0:
    examples = readout_predict.create_eval_examples(config.eval)

  def run_eval(step, params):
    evaluation = readout_predict.evaluate_readout(
        config, model, params, examples=examples)
    row = _eval_row(evaluation)
    writer.write(step, row, prefix='eval')
    if is_main:
      print(f'eval @ step {step}: readout AJ '
            f'{100 * row["eval/readout/average_jaccard"]:.2f} vs zero-motion '
            f'{100 * row["eval/zero_motion/average_jaccard"]:.2f}',
            flush=True)
    return evaluation, row

  timer = loop.StepTimer(int(config.total_steps))
  iterator = track_pipeline.create_track_iterator(config, seed=config.seed,
                                                  start_step=start)
  watcher = interruptions.PreemptionWatcher()
  try:
    state, _, stopped = loop.run_steps(
        config, state, train_fn, iterator, start=start, mesh=mesh, ckpt=ckpt,
        writer=writer, watcher=watcher, timer=timer, stop_at_step=stop_at_step,
        run_eval=run_eval, start_verified=verified,
        eval_every=config.eval.eval_every if examples else 0,
        format_line=_format_line)
  finally:
    iterator.close()
    watcher.restore_handlers()
    ckpt.wait_until_finished()
    ckpt.close()
  if stopped:
    return state, {'step': int(jax.device_get(state.step)), 'stopped': True}
  final = {'step': int(jax.device_get(state.step)), 'mode': config.mode,
           'lr': config.lr, 'init_from': config.init_from,
           'seed': config.seed, 'wall_time_s': timer.elapsed()}
  if examples:
    evaluation, row = run_eval(final['step'], state.params)
    final.update(row)
    if is_main:  # per-video rows, re-scorable with the header's protocol
      metric_writers.write_json(os.path.join(workdir, 'eval_metrics.json'), {
          'header': {**evaluation['header'], 'dataset': config.eval.dataset,
                     'mode': config.mode, 'step': final['step']},
          'means': evaluation['means'], 'per_video': evaluation['rows']})
  if is_main:
    metric_writers.write_json(os.path.join(workdir, 'final_metrics.json'),
                              final)
  writer.close()
  return state, final


def sweep_lrs(config: ml_collections.ConfigDict, workdir: str,
              lrs: Sequence[float] = (5e-5, 1e-4, 3e-4), *,
              examples: Any = None) -> dict[str, Any]:
  """Trains one readout per learning rate; the best by held-out AJ.

  Runs go to `<workdir>/lr_<lr>` (each resumable); writes
  `<workdir>/sweep.json`.

  Returns:
    {'best_lr', 'best_average_jaccard', 'results': {lr: final metrics}}.
  """
  if examples is None:
    examples = readout_predict.create_eval_examples(config.eval)
  results = {}
  for lr in lrs:
    run_config = ml_collections.ConfigDict(config.to_dict())
    run_config.lr = float(lr)
    _, final = train_and_evaluate(run_config, os.path.join(
        workdir, f'lr_{lr:g}'), examples=examples)
    results[f'{lr:g}'] = final
  best = max(results, key=lambda k: results[k].get(
      'eval/readout/average_jaccard', -1.0))
  summary = {'best_lr': float(best), 'best_average_jaccard': results[best].get(
      'eval/readout/average_jaccard'), 'results': results}
  if jax.process_index() == 0:
    metric_writers.write_json(os.path.join(workdir, 'sweep.json'), summary)
    print('lr sweep (held-out AJ): ' + ', '.join(
        f'{k}: {100 * v.get("eval/readout/average_jaccard", float("nan")):.2f}'
        for k, v in results.items()) + f' -> best {best}', flush=True)
  return summary


def check_config(config: ml_collections.ConfigDict) -> None:
  """Usage errors found before anything is built: missing input paths.

  Raises:
    cli.UsageError: naming `--config.init_from` or
      `--config.data.kubric_data_dir`; held-out photos the readout trains
      on (`photo_sets.check_held_out`).
  """
  if config.eval.dataset == 'photos':
    try:
      photo_sets.check_held_out(config.eval.photo_split, config.data,
                                'the readout (--config.data)')
    except ValueError as e:
      raise cli.UsageError(f'--config.eval.photo_split: {e}') from None
  if config.init_from:
    cli.require_path('config.init_from', config.init_from,
                     'pretraining checkpoint (workdir, checkpoint dir or '
                     '.npz)')
  if config.data.dataset == 'kubric':
    cli.require_path('config.data.kubric_data_dir',
                     config.data.kubric_data_dir, 'tfds data_dir (MOVi-E)')


def _define_flags():
  """CLI flags, defined only when run as a script (importing this module
  next to another entry point never clashes; shared names are reused)."""
  cli.define_config_and_workdir('Readout config (configs/readout.py).',
                                'Run directory.')
  flags.DEFINE_bool('sweep', False,
                    'Run config.sweep_lrs and report the best.')


def main(argv):
  del argv  # cli.run rejects extra arguments
  config, workdir = flags.FLAGS.config, flags.FLAGS.workdir
  check_config(config)
  if flags.FLAGS.sweep:
    sweep_lrs(config, workdir, tuple(config.sweep_lrs))
  else:
    _, final = train_and_evaluate(config, workdir)
    print(json.dumps(final, indent=1, default=str))


if __name__ == '__main__':
  _define_flags()
  cli.run(main)
