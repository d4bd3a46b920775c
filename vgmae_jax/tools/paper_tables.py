r"""The paper's Tables 1-3 at small scale: pretrain, read out, score, tabulate.

  python -m vgmae_jax.tools.paper_tables --workdir=DIR [--quick] \
      [--config=configs/paper_tables.py --config.pretrain.total_steps=400]
  python -m vgmae_jax.tools.paper_tables --workdir=DIR \
      --config=configs/paper_tables.py:shipped   # on pretrained/tiny_2frame.npz

Tables (held-out synthetic videos, TAP-Vid metrics at 256x256, percent):
  1  frozen readout on Video-GMAE vs the pixel-MAE baseline encoder (same
     encoder, same pretraining budget), plus a no-pretraining control.
  2  our rows: zero-shot (the Gaussian tracker), frozen and finetuned
     readouts, and the zero-motion floor.
  3  left: delta ablations (mean / colour deltas integrated or not), AJ of
     the readout in `table3_mode` (the paper: finetuned); right: number of
     frames F, scored with the authors' windowed protocol (`evals.protocols`
     'paper': non-overlapping F-frame windows re-queried at their first
     frame) on the first F frames ('Stride = F') and the first
     `short_stride` frames ('Stride = 2') of each window.
With `config.base_checkpoint` the Tables 1-2 Video-GMAE encoder is that
checkpoint (not pretrained here) and Table 1's pixel-MAE is pretrained with
the checkpoint's recorded config (`checkpoint_pretrain_config`).
Writes DIR/tables.md (with the command, the scale and the wall times),
DIR/tables.json, and keeps every run in DIR/pretrain/<name> and
DIR/readout/<name> (resumable: a rerun re-evaluates only).
"""
import json
import os
import sys
import time
from typing import Any, Mapping, Sequence

from absl import flags
from absl import logging
import jax
import ml_collections

from vgmae_jax import cli
from vgmae_jax import config_files
from vgmae_jax.evals import loading
from vgmae_jax.evals import post_training
from vgmae_jax.evals import protocols
from vgmae_jax.readout import predict as readout_predict
from vgmae_jax.readout import trainer as readout_trainer
from vgmae_jax.tools import table_cells
from vgmae_jax.train import trainer

DELTAS = {'mean+color': (True, True), 'mean': (True, False),
          'color': (False, True), 'none': (False, False)}
# Scene parameters of the synthetic data, shared by pretraining, readout
# training and the held-out videos.
_SCENE_KEYS = ('synthetic_camera_pan', 'synthetic_texture_scale')
def pretrain_config(config: ml_collections.ConfigDict, *,
                    model_name: str = 'vgmae', frames: int | None = None,
                    deltas: str = 'mean+color') -> ml_collections.ConfigDict:
  """configs/pretrain.py:tiny with `config.pretrain` and the row's switches."""
  pretrain = config_files.load_module('configs/pretrain.py')
  p = config.pretrain
  c = pretrain.get_config(f'tiny,model_name={model_name}')
  with c.unlocked():
    c.seed = config.seed
    for key in ('image_size', 'patch_size', 'num_gaussians', 'mask_ratio'):
      c.model[key] = p[key]
    c.model.num_frames = int(frames or config.base_frames)
    c.model.delta_mean, c.model.delta_color = DELTAS[deltas]
    if not c.model.delta_color and c.model.priors.color_init == 'visible_all':
      # No colour deltas: every frame shows frame 0's colours, so only
      # frame 0's colour prior applies.
      c.model.priors.color_init = 'visible'
    for key in ('batch_size', 'total_steps', 'warmup_steps', 'lr',
                'eval_num_clips'):
      c[key] = p[key]
    c.data.synthetic_resolution = p.synthetic_resolution
    c.data.synthetic_num_train = p.synthetic_num_train
    c.data.synthetic_num_eval = max(4, c.eval_num_clips)
    c.log_every = max(1, min(c.log_every, p.total_steps // 4))
    c.checkpoint_every = p.total_steps
    c.track_eval.enabled = False     # scored here, on the shared examples
  return c


def checkpoint_pretrain_config(config: ml_collections.ConfigDict, *,
                               model_name: str = 'vgmae'
                               ) -> ml_collections.ConfigDict:
  """The pretraining config recorded with `config.base_checkpoint`.

  model_name 'vgmae': an evaluation-only run of the checkpoint itself
  (total_steps 0, init_from the checkpoint: its held-out PSNR on this
  config's clips; `Runner` then reads out the checkpoint). Any other
  model_name: a run of that model with the checkpoint's data, batch, steps
  and schedule (Table 1's same-budget baseline).

  Raises:
    FileNotFoundError: no checkpoint at `config.base_checkpoint`.
  """
  path = post_training.resolve_pretrained(config.base_checkpoint)
  if not path:
    raise FileNotFoundError(
        f'config.base_checkpoint: no checkpoint at '
        f'{config.base_checkpoint!r} (from the working directory or the '
        'repository root)')
  recorded, _, _ = loading.load_model(path)
  c = ml_collections.ConfigDict(recorded.to_dict())
  with c.unlocked():
    c.model_name = model_name
    c.seed = config.seed
    c.init_from = path if model_name == 'vgmae' else ''
    if model_name == 'vgmae':
      c.total_steps = 0
    c.eval_every = 0
    c.eval_num_clips = config.pretrain.eval_num_clips
    c.data.synthetic_num_eval = max(c.data.synthetic_num_eval,
                                    c.eval_num_clips)
    c.track_eval.enabled = False     # scored here, on the shared examples
  return c


def readout_config(config: ml_collections.ConfigDict,
                   pre: ml_collections.ConfigDict, *, mode: str,
                   init_from: str, repeat: int = 0
                   ) -> ml_collections.ConfigDict:
  """configs/readout.py:tiny on `pre`'s encoder with `config.readout`;
  `repeat` i trains with seed config.seed + i (readout init, data order,
  crops and windows; same encoder)."""
  readout = config_files.load_module('configs/readout.py')
  r, e = config.readout, config.eval
  c = readout.get_config(f'tiny,mode={mode}')
  with c.unlocked():
    c.seed = config.seed + int(repeat)
    c.model = ml_collections.ConfigDict(pre.model.to_dict())
    c.init_from = init_from
    for key in ('batch_size', 'total_steps', 'warmup_steps', 'lr',
                'log_every'):
      c[key] = r[key]
    c.checkpoint_every = r.total_steps
    c.data.num_tracks = r.num_tracks
    c.data.window_start = r.window_start
    for key in _SCENE_KEYS + ('synthetic_resolution', 'synthetic_num_train'):
      c.data[key] = pre.data[key]
    if r.synthetic_num_train:
      c.data.synthetic_num_train = r.synthetic_num_train
    for key in ('num_videos', 'synthetic_num_frames', 'synthetic_resolution',
                'synthetic_num_points', 'resolution', 'query_mode'):
      c.eval[key] = e[key]
    for key in _SCENE_KEYS:   # held-out scenes like the training ones
      c.eval[key] = pre.data[key]
  return c


class StoppedError(RuntimeError):
  """A run stopped early (SIGTERM / preemption) after saving a checkpoint."""


class Runner:
  """Runs (or resumes) pretraining and readout runs under one workdir."""

  def __init__(self, config: ml_collections.ConfigDict, workdir: str,
               scene: ml_collections.ConfigDict | None = None):
    """`scene`: the pretraining `data` config whose scenes (camera pan,
    texture scale) the held-out videos show (default: `pretrain_config`)."""
    self.config = config
    self.workdir = workdir
    self.wall = {}
    self._pre = {}
    self._readouts = {}
    scene = scene if scene is not None else pretrain_config(config).data
    e = ml_collections.ConfigDict(dict(
        dataset='synthetic', protocol='tapvid', paper_score_frames=5,
        **{key: scene[key] for key in _SCENE_KEYS}, **config.eval.to_dict()))
    self.examples = readout_predict.create_eval_examples(e)

  def pretrain(self, name: str, pre: ml_collections.ConfigDict
               ) -> dict[str, Any]:
    """Pretrains (or resumes) run `name`: {'workdir', 'init' (what readouts
    and the zero-shot tracker load: the workdir, or for a 0-step run from
    `init_from` that checkpoint), 'config', 'final' (its final metrics)}."""
    if name not in self._pre:
      workdir = os.path.join(self.workdir, 'pretrain', name)
      start = time.time()
      print(f'== pretraining {name} ({pre.model_name}, '
            f'{pre.model.num_frames} frames, deltas mean={pre.model.delta_mean}'
            f' colour={pre.model.delta_color})', flush=True)
      state = trainer.train_and_evaluate(pre, workdir)
      self.wall[f'pretrain/{name}'] = time.time() - start
      step = int(jax.device_get(state.step))
      if step < pre.total_steps:
        raise StoppedError(
            f'pretraining {name} stopped at step {step}/{pre.total_steps}; its '
            f'checkpoint is in {workdir}: rerun the same command to resume')
      with open(os.path.join(workdir, 'final_metrics.json')) as f:
        final = json.load(f)
      init = workdir
      if pre.total_steps == 0 and pre.init_from:
        init = pre.init_from
      self._pre[name] = {'workdir': workdir, 'init': init, 'config': pre,
                         'final': final}
    return self._pre[name]

  def readout(self, name: str, pre_name: str | None,
              pre: ml_collections.ConfigDict, mode: str, repeat: int = 0
              ) -> dict[str, Any]:
    """Trains the `mode` readout on `pre_name`'s encoder (None = random);
    `repeat` i > 0: the same with readout seed config.seed + i."""
    key = f'{pre_name or "random"}_{mode}' + (f'_s{repeat}' if repeat else '')
    if key not in self._readouts:
      init = self.pretrain(pre_name, pre)['init'] if pre_name else ''
      config = readout_config(self.config, pre, mode=mode, init_from=init,
                              repeat=repeat)
      start = time.time()
      print(f'== readout {key} ({name})', flush=True)
      state, final = readout_trainer.train_and_evaluate(
          config, os.path.join(self.workdir, 'readout', key),
          examples=self.examples)
      self.wall[f'readout/{key}'] = time.time() - start
      if final.get('stopped'):
        raise StoppedError(
            f'readout {key} stopped at step {final["step"]}/'
            f'{config.total_steps}; rerun the same command to resume')
      self._readouts[key] = {'config': config, 'final': final,
                             'model': readout_predict.create_model(config),
                             'params': state.params}
    return self._readouts[key]

  def readouts(self, name: str, pre_name: str | None,
               pre: ml_collections.ConfigDict, mode: str
               ) -> list[dict[str, Any]]:
    """`readout` for each of the `config.readout_repeats` readout seeds."""
    return [self.readout(name, pre_name, pre, mode, repeat=i)
            for i in range(int(self.config.readout_repeats))]

  def zero_shot(self, pre_name: str, pre: ml_collections.ConfigDict
                ) -> dict[str, Any]:
    """Zero-shot tracker + zero-motion means (tapvid protocol)."""
    run = self.pretrain(pre_name, pre)
    start = time.time()
    print(f'== zero-shot tracking with {pre_name}', flush=True)
    cfg, model, params = loading.load_model(run['init'])
    evaluation = protocols.run_zero_shot_eval(
        model, params, cfg.model, self.examples, protocol='tapvid',
        query_mode=self.config.eval.query_mode,
        resolution=self.config.eval.resolution)
    self.wall[f'zero_shot/{pre_name}'] = time.time() - start
    return evaluation['means']

  def paper_protocol(self, readout_run: Mapping[str, Any], window: int,
                     score_frames: int) -> dict[str, dict[str, float]]:
    """Means of the readout and of zero motion (same windows, same scored
    frames) under the authors' windowed protocol: {'readout': ...,
    'zero_motion': ...}."""
    trackers = protocols.make_trackers(['zero_motion'])
    trackers['readout'] = readout_predict.make_readout_tracker(
        readout_run['model'], readout_run['params'])
    evaluation = protocols.evaluate_examples(
        self.examples, trackers, protocol='paper',
        resolution=self.config.eval.resolution, window=window,
        score_frames=score_frames)
    return evaluation['means']


def _pre_name(model_name, frames, deltas):
  name = f'{model_name}_f{frames}'
  return name if deltas == 'mean+color' else f'{name}_{deltas}'


def run_comparisons(config: ml_collections.ConfigDict, workdir: str
                    ) -> dict[str, Any]:
  """Runs the configured tables.

  Table 3 always pretrains its encoders with `config.pretrain` (also when
  `config.base_checkpoint` sets the Tables 1-2 encoder).

  Returns:
    {'tables': [...], 'wall': {run: seconds}, 'scale': the scale line}.
  """
  tables = [t.strip() for t in str(config.tables).split(',') if t.strip()]
  enc = _encoders(config)
  runner = Runner(config, workdir, scene=enc['base'].data)
  out = []
  if '1' in tables:
    out.append(_table1(config, runner, enc))
  if '2' in tables:
    out.append(_table2(config, runner, enc))
  if '3' in tables:
    out.append(_table3_deltas(config, runner, enc['frames']))
    out.append(_table3_frames(config, runner))
  recorded = enc['pixel_mae'] if config.base_checkpoint else None
  return {'tables': out, 'wall': runner.wall,
          'scale': describe_scale(config, recorded)}


def _encoders(config: ml_collections.ConfigDict) -> dict[str, Any]:
  """The Tables 1-2 encoders: {'base', 'pixel_mae' (None unless from the
  base checkpoint's budget; Table 1 builds its own), 'frames', 'base_name',
  'pixel_mae_name', 'label'}."""
  f0 = int(config.base_frames)
  enc = {'base': pretrain_config(config, frames=f0), 'pixel_mae': None,
         'frames': f0, 'base_name': _pre_name('vgmae', f0, 'mean+color'),
         'pixel_mae_name': _pre_name('pixel_mae', f0, 'mean+color'),
         'label': 'Video-GMAE'}
  if config.base_checkpoint:
    base = checkpoint_pretrain_config(config)
    f0 = int(base.model.num_frames)
    enc.update(base=base, frames=f0, base_name='vgmae_checkpoint',
               pixel_mae=checkpoint_pretrain_config(
                   config, model_name='pixel_mae'),
               pixel_mae_name=f'pixel_mae_f{f0}_ckpt_budget',
               label=f'Video-GMAE ({os.path.basename(base.init_from)})')
  return enc


def _table1(config, runner, enc) -> dict[str, Any]:
  """Table 1: frozen readouts on the pixel-MAE and Video-GMAE encoders (and
  the random-encoder control)."""
  cols = [m for m, _ in table_cells.METRICS]
  readout_cells = table_cells.readout_cells
  pix = enc['pixel_mae']
  if not config.base_checkpoint:
    pix = pretrain_config(config, model_name='pixel_mae', frames=enc['frames'])
  rows = []
  for label, name, pre in (
      ('pixel-MAE (MAE-ST style)', enc['pixel_mae_name'], pix),
      (enc['label'], enc['base_name'], enc['base'])):
    runs = runner.readouts(label, name, pre, 'frozen')
    rows.append([label, *readout_cells(runs), table_cells.psnr_cell(
        runner.pretrain(name, pre)['final'])])
  if config.random_encoder_row:
    runs = runner.readouts('no pretraining', None, enc['base'], 'frozen')
    rows.append(['random encoder (control)', *readout_cells(runs), '-'])
  return {'name': 'table1', 'title': 'Table 1: frozen readout, '
          'Video-GMAE vs pixel-MAE encoder (same pretraining budget)',
          'columns': ['encoder', *cols, *table_cells.seed_columns(config),
                      'pretrain eval'],
          'rows': rows}


def _table2(config, runner, enc) -> dict[str, Any]:
  """Table 2: zero-shot, frozen and finetuned readouts, zero motion."""
  cols = [m for m, _ in table_cells.METRICS]
  seed_cols = table_cells.seed_columns(config)
  readout_cells = table_cells.readout_cells
  mean_cells = table_cells.mean_cells
  base_name, base = enc['base_name'], enc['base']
  means = runner.zero_shot(base_name, base)
  frozen = runner.readouts('frozen', base_name, base, 'frozen')
  tuned = runner.readouts('finetune', base_name, base, 'finetune')
  # Deterministic rows fill the per-seed column with their single value.
  extra = [[f'{100 * means[k]["average_jaccard"]:.1f}'] * len(
      seed_cols) for k in ('zero_shot', 'zero_motion')]
  return {'name': 'table2', 'title': 'Table 2: our rows on held-out '
          'synthetic videos (TAP-Vid strided, 256x256)',
          'columns': ['method', *cols, *seed_cols],
          'rows': [['Video-GMAE zero-shot',
                    *mean_cells(means['zero_shot']), *extra[0]],
                   ['Video-GMAE frozen', *readout_cells(frozen)],
                   ['Video-GMAE finetune', *readout_cells(tuned)],
                   ['zero-motion floor',
                    *mean_cells(means['zero_motion']), *extra[1]]]}


def _table3_deltas(config, runner, f0) -> dict[str, Any]:
  """Table 3 (left): the delta ablations' readout AJ."""
  cols = [m for m, _ in table_cells.METRICS]
  mode = config.table3_mode
  rows = []
  for deltas in config.delta_variants:
    name = _pre_name('vgmae', f0, deltas)
    pre = pretrain_config(config, frames=f0, deltas=deltas)
    runs = runner.readouts(deltas, name, pre, mode)
    mean_on, color_on = DELTAS[deltas]
    cells = table_cells.readout_cells(runs)
    rows.append(['yes' if mean_on else '-', 'yes' if color_on else '-',
                 cells[0], *cells[len(cols):]])
  return {'name': 'table3_deltas', 'title': f'Table 3 (left): delta '
          f'ablations, {mode} readout AJ', 'columns': [
              'delta mean', 'delta colour', 'AJ',
              *table_cells.seed_columns(config)], 'rows': rows}


def _table3_frames(config, runner) -> dict[str, Any]:
  """Table 3 (right): readout AJ by frame count F under the windowed
  protocol, 'Stride = F' and 'Stride = short_stride', zero motion beside."""
  mode = config.table3_mode
  rows = []
  short = int(config.short_stride)
  for frames in config.frames:
    name = _pre_name('vgmae', frames, 'mean+color')
    pre = pretrain_config(config, frames=frames)
    runs = runner.readouts(f'F={frames}', name, pre, mode)
    row = [frames]
    for score_frames in (frames, short):
      per_seed = [runner.paper_protocol(run, frames, score_frames)
                  for run in runs]
      # Readout AJ over seeds (mean ± sd), zero motion (one value).
      row += [table_cells.seed_cells(
                  [[100 * m['readout']['average_jaccard']]
                   for m in per_seed])[0],
              100 * per_seed[0]['zero_motion']['average_jaccard']]
    rows.append(row)
  return {'name': 'table3_frames', 'title': f'Table 3 (right): frames '
          f'F, {mode} readout AJ, windowed protocol (zero motion on '
          'the same windows and scored frames beside it)',
          'columns': ['frames F', 'Stride = F', 'zero motion',
                      f'Stride = {short}', 'zero motion'],
          'rows': rows}


def describe_scale(config: ml_collections.ConfigDict,
                   recorded: ml_collections.ConfigDict | None = None) -> str:
  """The scale line of tables.md; `recorded`: the base checkpoint's
  pretraining config (with its steps), when `config.base_checkpoint` is set."""
  r, e = config.readout, config.eval
  if recorded is None:
    p = config.pretrain
    scene = pretrain_config(config).data
    encoders = (
        f'tiny encoder (ViT 128-d, 4 blocks), {p.image_size}x{p.image_size} '
        f'frames, {p.patch_size}-px patches, {p.num_gaussians} Gaussians, '
        f'mask ratio {p.mask_ratio}; pretraining {p.total_steps} steps x batch '
        f'{p.batch_size} on {p.synthetic_num_train} synthetic videos')
  else:
    m, scene = recorded.model, recorded.data
    encoders = (
        f'Tables 1-2 encoder: the checkpoint {config.base_checkpoint} '
        f'({recorded.variant} ViT, {m.image_size}x{m.image_size} frames, '
        f'{m.num_frames}-frame windows at frame stride '
        f'{scene.frame_stride}, {m.patch_size}-px patches, '
        f'{m.num_gaussians} Gaussians, colour deltas '
        f'{"on" if m.delta_color else "off"}, mask ratio {m.mask_ratio}; '
        f'pretrained {recorded.total_steps} steps x batch '
        f'{recorded.batch_size} on {scene.synthetic_num_train} synthetic '
        'videos); the pixel-MAE baseline pretrained here with that same '
        'config')
  return (f'Scale: {encoders} (camera pan '
          f'{"on" if scene.synthetic_camera_pan else "off"}, texture scale '
          f'{scene.synthetic_texture_scale:g}, for every run); readouts '
          f'{r.total_steps} steps x batch {r.batch_size} x {r.num_tracks} '
          f'tracks (lr {r.lr:g}); evaluation on {e.num_videos} held-out '
          f'{e.synthetic_num_frames}-frame synthetic videos, '
          f'{e.synthetic_num_points} tracks each, {e.query_mode} queries, '
          f'scored at {e.resolution}x{e.resolution}.')


def write_tables(workdir: str, config: ml_collections.ConfigDict,
                 results: Mapping[str, Any], command: str,
                 wall_time_s: float) -> str:
  """Writes tables.md / tables.json (`table_cells.write_tables`, with
  the scale line of `describe_scale` if `results` has none); returns the
  markdown."""
  results = {**results, 'scale': results.get('scale')
             or describe_scale(config)}
  return table_cells.write_tables(workdir, config, results, command,
                                        wall_time_s)


def main(argv: Sequence[str]) -> None:
  del argv  # cli.run rejects extra arguments
  paper_tables_config = config_files.load_module('configs/paper_tables.py')
  config = flags.FLAGS.config
  if config is None:
    config = paper_tables_config.get_config(
        'quick' if flags.FLAGS.quick else None)
  base = config.base_checkpoint
  root = config_files.REPO_ROOT
  if base and not any(os.path.exists(p) for p in (base,
                                                  os.path.join(root, base))):
    raise cli.UsageError(f'--config.base_checkpoint: no such checkpoint: '
                         f'{base!r} (tried the working directory and the '
                         'repository root)')
  start = time.time()
  try:
    results = run_comparisons(config, flags.FLAGS.workdir)
  except StoppedError as e:   # preempted: checkpoints saved, no tables yet
    logging.warning('%s', e)
    return
  command = 'python -m vgmae_jax.tools.paper_tables ' + ' '.join(sys.argv[1:])
  text = write_tables(flags.FLAGS.workdir, config, results, command,
                      time.time() - start)
  logging.info('Wrote %s', os.path.join(flags.FLAGS.workdir, 'tables.md'))
  print(text, flush=True)


def _define_flags():
  """CLI flags (only when run as a script; shared names are reused)."""
  cli.define_config_and_workdir(
      'configs/paper_tables.py[:quick] (default: built in).',
      'Output directory.', config_required=False)
  flags.DEFINE_bool('quick', False, 'Tiny smoke-test scale (tests).')


if __name__ == '__main__':
  _define_flags()
  cli.run(main)
