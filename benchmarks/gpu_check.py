r"""GPU check: renderer, base train step per attention, tiny steps/s; one table.

  bash benchmarks/gpu_check.sh                 # one H100: < 8 min, the table
                                               # + benchmarks/results_gpu_check.json
  python -m benchmarks.gpu_check --json=out.json --budget_s=400
  python -m benchmarks.gpu_check --tiny        # the same code at tiny sizes (CPU)
  python -m benchmarks.gpu_check --parts=train --attention=blockwise \
      --batch_sizes=8 --remat=full

Rows (a check the backend cannot run, or that does not fit, is 'n/a (why)'):
  renderer fwd+bwd  `vgmae.render_video` forward + backward of sum(image *
                    ramp) on random Gaussians in the model's layout
                    (`bench_render.make_video_gaussians`): 128 clips x 16
                    frames at 224x224, 256 Gaussians per frame, the base
                    model's camera and tile size. If the compiled program does
                    not fit the device it runs as `lax.map` over chunks of
                    clips, and the row names the chunk.
  base train step   the trainer's own jitted step (`bench_train._step_fn`) of
                    configs/pretrain.py:base (ViT-B/16, 512x8 decoder, 16 x
                    224 x 224, 256 Gaussians, float32) on one device, for
                    each model.attention in blockwise | cudnn | xla and batch
                    8 | 16; median of 3 steps after a warm-up step.
  tiny pretraining  the same for configs/pretrain.py:tiny at its batch (8).
Peak memory: `device.memory_stats()['peak_bytes_in_use']` where the backend
has it (GPU), each part in a fresh process (`--isolate`, default unless
--tiny) so that peaks do not carry over between parts; within one attention
choice batch 16 runs after batch 8. Otherwise (CPU) the compiled memory
analysis: arguments + outputs + temporaries - donated (`bench_train._memory`).
The 'memory from' column says which. A step whose compiled memory analysis
exceeds the device's `bytes_limit` is 'n/a' without allocating (and the
larger batch is then skipped). Checks not started within --budget_s are
'n/a (time budget)'. --tiny: 2 x 2 frames at 32x32 for the renderer and the
'micro' model (16x16, 2 frames, 8 Gaussians) compiled at -O0 for the steps.
"""
import argparse
import datetime
import json
import os
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import bench_render
from benchmarks import bench_train
from benchmarks import cli_args
from configs import pretrain
from vgmae_jax import cli
from vgmae_jax.train import sharding
from vgmae_jax.train import train_state
from vgmae_jax.train import trainer
from vgmae_jax.models import vgmae

PARTS = ('render', 'train', 'tiny')
ATTENTIONS = ('blockwise', 'cudnn', 'xla')   # run in this order
REMATS = ('none', 'full', 'save_dots')
_MARK = 'GPU_CHECK_RECORD '
_MICRO = {'variant': 'micro', 'image_size': 16, 'patch_size': 8,
          'num_frames': 2, 'num_gaussians': 8, 'render_tile_size': 16,
          'mask_ratio': 0.5}
SIZES = {
    'full': {'render': {'batch': 128, 'frames': 16, 'size': 224,
                        'gaussians': 256, 'repeats': 3},
             'model': {'config': 'base', 'overrides': {}, 'repeats': 3,
                       'batch_sizes': [8, 16]},
             'tiny': {'config': 'tiny', 'overrides': {}, 'repeats': 20,
                      'batch': None},
             'compiler_options': None},
    'tiny': {'render': {'batch': 2, 'frames': 2, 'size': 32, 'gaussians': 16,
                        'repeats': 2},
             'model': {'config': 'tiny', 'overrides': _MICRO, 'repeats': 2,
                       'batch_sizes': [2, 4]},
             'tiny': {'config': 'tiny', 'overrides': _MICRO, 'repeats': 2,
                      'batch': 2},
             'compiler_options': bench_train.FAST_CPU_COMPILE},
}
_INITIAL = {}   # (config, overrides) -> host TrainState, shared by rows


# ----------------------------------------------------------------- helpers
def _gb(num_bytes) -> str:
  if num_bytes is None:
    return 'n/a'
  if num_bytes < 1e8:
    return f'{num_bytes / 1e6:.1f} MB'
  return f'{num_bytes / 1e9:.2f} GB'


def _reason(error: BaseException) -> str:
  text = cli.one_line(str(error))
  if 'RESOURCE_EXHAUSTED' in text or 'out of memory' in text.lower():
    return f'out of memory: {text}'[:300]
  return f'{type(error).__name__}: {text}'[:300]


def _stats() -> dict:
  return jax.local_devices()[0].memory_stats() or {}


def device_record() -> dict:
  """{'device', 'backend', 'jax', 'bytes_limit'} of the first local device."""
  d = jax.local_devices()[0]
  return {'device': d.device_kind, 'backend': jax.default_backend(),
          'jax': jax.__version__, 'bytes_limit': _stats().get('bytes_limit')}


def _peak(compiled_memory: dict) -> tuple[int | None, str]:
  """(bytes, source): the runtime peak where available, else the analysis."""
  stats = _stats()
  if 'peak_bytes_in_use' in stats:
    return int(stats['peak_bytes_in_use']), 'peak_bytes_in_use'
  return compiled_memory.get('peak_estimate_bytes'), 'compiled memory analysis'


def _too_big(memory: dict) -> str | None:
  """Why a compiled program cannot run here (None if it fits or unknown)."""
  limit, need = _stats().get('bytes_limit'), memory.get('peak_estimate_bytes')
  if limit and need and need > limit:
    return (f'needs {_gb(need)} by the compiled memory analysis, over the '
            f'{_gb(limit)} device limit')
  return None


def _model_config(part: dict, attention: str | None = None,
                  remat: str | None = None, batch_size: int | None = None):
  config = pretrain.get_config(part['config'])
  with config.unlocked():
    for key, value in part['overrides'].items():
      config.model[key] = value
    if attention:
      config.model.attention = attention
    if remat:
      config.model.remat = remat
    if batch_size:
      config.batch_size = batch_size
  return config


def rows(spec: dict) -> list[dict]:
  """The table rows of one part, as 'n/a (not run)' placeholders."""
  size = SIZES[spec['size']]
  def row(check, setting, **extra):
    return {'check': check, 'setting': setting, 'part': spec['part'],
            'na': 'not run', **extra}
  if spec['part'] == 'render':
    r = size['render']
    return [row('renderer fwd+bwd', f"{r['batch']} clips x {r['frames']} "
                f"frames, {r['size']}x{r['size']}, {r['gaussians']} Gaussians")]
  if spec['part'] == 'tiny':
    config = _model_config(size['tiny'])
    m = config.model
    b = size['tiny']['batch'] or config.batch_size
    micro = ' (micro sizes)' if spec['size'] == 'tiny' else ''
    return [row('tiny pretraining', f'configs/pretrain.py:tiny{micro}, batch {b}, '
                f'{m.num_frames}x{m.image_size}x{m.image_size}, '
                f'{m.num_gaussians} Gaussians', batch_size=b)]
  name = size['model']['config'] if spec['size'] == 'full' else 'micro'
  return [row(f'{name} train step', f"attention={spec['attention']}, remat="
              f"{spec['remat']}, batch {b}", attention=spec['attention'],
              remat=spec['remat'], batch_size=b)
          for b in spec['batch_sizes']]


# ------------------------------------------------------------------ checks
def render_check(spec: dict, record: dict) -> dict:
  """Renderer fwd+bwd on one device; fills `record` (see module doc)."""
  size = SIZES[spec['size']]
  r = size['render']
  config = pretrain.get_config('base').model
  with config.unlocked():
    config.image_size = r['size']
  camera = vgmae.make_camera(config)
  background = vgmae.background_color()
  opts = vgmae.render_options(config)
  b, s = r['batch'], r['size']
  gaussians = jax.device_put(bench_render.make_video_gaussians(
      b, r['frames'], r['gaussians'], seed=0))
  ramp = jnp.linspace(0., 1., s * s * 3).reshape(s, s, 3)

  def make(chunk):
    def one_clip(g):   # [T, N, ...] / [N, ...] -> image [T, S, S, 3]
      g = jax.tree.map(lambda x: x[None], g)
      return vgmae.render_video(g, camera, background, **opts)['image'][0]

    def loss(g):
      if chunk >= b:
        image = vgmae.render_video(g, camera, background, **opts)['image']
      else:
        image = jax.lax.map(one_clip, g, batch_size=chunk)
      return jnp.sum(image * ramp)
    return jax.jit(jax.value_and_grad(loss))

  chunk = b
  while True:
    t0 = time.perf_counter()
    compiled = make(chunk).lower(gaussians).compile(size['compiler_options'])
    record['compile_s'] = record.get('compile_s', 0.) + (
        time.perf_counter() - t0)
    memory = bench_train._memory(compiled)  # pylint: disable=protected-access
    if _too_big(memory) is None or chunk == 1:
      break
    chunk = max(1, chunk // 4)
  if chunk < b:
    record['setting'] += f' (lax.map, {chunk} clips at a time)'
  record.update(chunk=chunk, memory=memory)
  jax.block_until_ready(compiled(gaussians))
  times = []
  for _ in range(r['repeats']):
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(gaussians))
    times.append(time.perf_counter() - t0)
  t = float(np.median(times))
  record.update(time_s=t, rate=b * r['frames'] / t, rate_unit='frames/s')
  record['peak_bytes'], record['peak_source'] = _peak(memory)
  record.pop('na')
  return record


def measure_step(config, repeats: int, options, record: dict) -> dict:
  """Compiles and times one train step of `config` (its batch_size, one
  device); fills `record` with compile_s, memory, step_s (median of
  `repeats` after a warm-up), clips_per_s, steps_per_s and the peak."""
  mesh = sharding.make_mesh(jax.local_devices()[:1])
  model, tx, abstract, step_fn = bench_train._step_fn(  # pylint: disable=protected-access
      config, mesh)
  m = config.model
  shape = (config.batch_size, m.num_frames, m.image_size, m.image_size, 3)
  spec = {'video': jax.ShapeDtypeStruct(
      shape, jnp.float32, sharding=sharding.data_sharding(mesh))}
  t0 = time.perf_counter()
  compiled = step_fn.lower(abstract, spec).compile(options)
  record['compile_s'] = time.perf_counter() - t0
  record['memory'] = bench_train._memory(compiled)  # pylint: disable=protected-access
  record['train_flops'] = bench_train._flops(compiled)  # pylint: disable=protected-access
  too_big = _too_big(record['memory'])
  if too_big:
    record['na'] = too_big
    record['peak_bytes'] = record['memory'].get('peak_estimate_bytes')
    record['peak_source'] = 'compiled memory analysis'
    return record
  key = {k: v for k, v in config.model.to_dict().items()
         if k not in ('attention', 'remat')}   # the params do not depend on
  key = json.dumps(key, sort_keys=True, default=str)   # these two
  if key not in _INITIAL:
    _INITIAL[key] = jax.device_get(train_state.create_train_state(
        config, jax.random.PRNGKey(0), mesh, model=model, tx=tx))
  state = jax.device_put(_INITIAL[key].replace(tx=tx),
                         jax.tree.map(lambda x: x.sharding, abstract))
  video = np.random.default_rng(0).random(shape, dtype=np.float32)
  batch = sharding.shard_batch({'video': video}, mesh)
  times = []
  for i in range(repeats + 1):
    t0 = time.perf_counter()
    state, metrics = compiled(state, batch)
    jax.block_until_ready(metrics)
    if i:
      times.append(time.perf_counter() - t0)
  t = float(np.median(times))
  record.update(time_s=t, steps_per_s=1 / t,
                clips_per_s=config.batch_size / t,
                loss=float(metrics['loss']))
  record['rate'], record['rate_unit'] = ((1 / t, 'steps/s')
                                         if record['part'] == 'tiny' else
                                         (config.batch_size / t, 'clips/s'))
  record['peak_bytes'], record['peak_source'] = _peak(record['memory'])
  record.pop('na')
  del state, batch
  return record


def run_part(spec: dict, emit=None) -> list[dict]:
  """Runs one part in this process; every row comes back (n/a on failure).

  spec: {'part': 'render' | 'train' | 'tiny', 'size': 'full' | 'tiny',
  'deadline': unix time, and for 'train' 'attention', 'remat',
  'batch_sizes'}. `emit(record)` is called as each row finishes.
  """
  size = SIZES[spec['size']]
  out, skip = [], None
  for record in rows(spec):
    record.update(device_record())
    if skip or time.time() > spec['deadline']:
      record['na'] = skip or 'not run: time budget'
      out.append(record)
      continue
    try:
      if spec['part'] == 'render':
        render_check(spec, record)
      elif spec['part'] == 'tiny':
        part = size['tiny']
        measure_step(_model_config(part, batch_size=record['batch_size']),
                     part['repeats'], size['compiler_options'], record)
      else:
        part = size['model']
        config = _model_config(part, spec['attention'], spec['remat'],
                               record['batch_size'])
        measure_step(config, part['repeats'], size['compiler_options'],
                     record)
    except Exception as e:  # pylint: disable=broad-except
      record['na'] = _reason(e)
    if spec['part'] == 'train' and record.get('na'):
      skip = f"batch {record['batch_size']}: {record['na']}"[:300]
    out.append(record)
    if emit:
      emit(record)
    print(f"[gpu_check] {record['check']} | {record['setting']} | "
          f"{record.get('na') or format_time(record)}", file=sys.stderr,
          flush=True)
  return out


def _run_isolated(spec: dict) -> list[dict]:
  """`run_part(spec)` in a fresh Python process (clean peak memory)."""
  placeholders = rows(spec)
  timeout = max(1., spec['deadline'] - time.time() + 60.)
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  cmd = [sys.executable, '-m', 'benchmarks.gpu_check',
         '--cell=' + json.dumps(spec)]
  try:
    proc = subprocess.run(cmd, cwd=root, stdout=subprocess.PIPE,
                          stderr=None, text=True, timeout=timeout,
                          check=False)
    stdout, why = proc.stdout, f'check process exited with code {proc.returncode}'
  except subprocess.TimeoutExpired as e:
    stdout, why = e.stdout or '', f'timed out after {timeout:.0f} s'
  if isinstance(stdout, bytes):
    stdout = stdout.decode(errors='replace')
  found = [json.loads(line[len(_MARK):]) for line in stdout.splitlines()
           if line.startswith(_MARK)]   # the rows finished before any failure
  for r in placeholders[len(found):]:
    r['na'] = why
  return found[:len(placeholders)] + placeholders[len(found):]


def plan(parts, attentions, batch_sizes, remat, size, deadline) -> list[dict]:
  """The parts to run, cheapest first."""
  specs = []
  base = {'size': size, 'deadline': deadline}
  if 'render' in parts:
    specs.append({'part': 'render', **base})
  if 'tiny' in parts:
    specs.append({'part': 'tiny', **base})
  if 'train' in parts:
    for attention in attentions:
      specs.append({'part': 'train', 'attention': attention, 'remat': remat,
                    'batch_sizes': list(batch_sizes), **base})
  return specs


# ------------------------------------------------------------------- table
def format_time(r: dict) -> str:
  if r.get('na'):
    return f"n/a ({r['na']})"
  rate = f"{r['rate']:.1f} {r['rate_unit']}"
  if r['rate_unit'] == 'steps/s':
    rate += f" ({r['clips_per_s']:.1f} clips/s)"
  unit = 'per call' if r['part'] == 'render' else 'per step'
  return f"{r['time_s'] * 1e3:.1f} ms {unit}, {rate}"


def format_table(records: list[dict]) -> str:
  """One markdown table of every record, headed by the device."""
  first = records[0] if records else device_record()
  lines = [f"device: {first.get('device')} ({first.get('backend')}), jax "
           f"{first.get('jax')}, device memory limit "
           f"{_gb(first.get('bytes_limit'))}",
           '| check | setting | time, throughput | peak memory | memory from '
           '| compile |', '|---|---|---|---|---|---|']
  for r in records:
    compile_s = f"{r['compile_s']:.1f} s" if 'compile_s' in r else ''
    peak = _gb(r.get('peak_bytes')) if r.get('peak_bytes') else ''
    lines.append(f"| {r['check']} | {r['setting']} | {format_time(r)} | "
                 f"{peak} | {r.get('peak_source', '')} | {compile_s} |")
  return '\n'.join(lines)


def _write_json(path: str, records: list[dict], argv: list[str]) -> None:
  if not path:
    return
  with open(path, 'w') as f:
    json.dump({'command': ' '.join(['python -m benchmarks.gpu_check'] + argv),
               'created': datetime.datetime.now().isoformat(
                   timespec='seconds'),
               'records': records}, f, indent=1, default=str)


def parse_args(argv: list[str]):
  parser = cli_args.Parser(prog='python -m benchmarks.gpu_check',
                           description=__doc__.split('\n')[0])
  parser.add_argument('--tiny', action='store_true',
                      help='tiny sizes, for CPU (tests)')
  parser.add_argument('--parts', type=cli_args.choice_list(PARTS),
                      default=list(PARTS))
  parser.add_argument('--attention', type=cli_args.choice_list(ATTENTIONS),
                      default=list(ATTENTIONS))
  parser.add_argument('--batch_sizes', type=cli_args.int_list(1),
                      default=None, help='default 8,16 (--tiny: 2,4)')
  parser.add_argument('--remat', choices=REMATS, default='none')
  parser.add_argument('--budget_s', type=cli_args.positive_float,
                      default=400.,
                      help='start no check after this many seconds (a part '
                      'already running gets 60 s more)')
  parser.add_argument('--isolate', choices=('auto', 'yes', 'no'),
                      default='auto',
                      help='one process per part (auto: yes unless --tiny)')
  parser.add_argument('--json', default='gpu_check.json',
                      help="records as JSON ('' = none)")
  parser.add_argument('--cell', default='', help=argparse.SUPPRESS)
  return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> list[dict]:
  """Runs the check; prints the table; returns the records."""
  argv = list(sys.argv[1:] if argv is None else argv)
  args = parse_args(argv)
  if args.cell:   # a child of --isolate: one line per row, as it finishes
    run_part(json.loads(args.cell), emit=lambda r: print(
        _MARK + json.dumps(r, default=str), flush=True))
    return []
  if args.json and not os.path.isdir(os.path.dirname(args.json) or '.'):
    cli.fail(f'--json: no such directory: '
             f'{os.path.dirname(args.json)!r}')
  size = 'tiny' if args.tiny else 'full'
  batch_sizes = args.batch_sizes or SIZES[size]['model']['batch_sizes']
  isolate = args.isolate == 'yes' or (args.isolate == 'auto' and not args.tiny)
  specs = plan(args.parts, args.attention, batch_sizes, args.remat, size,
               time.time() + args.budget_s)
  records = []
  for spec in specs:
    records.extend(_run_isolated(spec) if isolate else run_part(spec))
    _write_json(args.json, records, argv)
  print(format_table(records), flush=True)
  if args.json:
    print(f'records: {args.json}')
  return records


if __name__ == '__main__':
  main()
