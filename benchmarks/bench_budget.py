r"""Gaussian-budget benchmark: renderer, tiny step and base memory against n.

  .venv/bin/python -m benchmarks.bench_budget --json=out.json     # all parts
  .venv/bin/python -m benchmarks.bench_budget --parts=render --repeats=3
  .venv/bin/python -m benchmarks.bench_budget --parts=render \
      --sizings=coverage --tile_sizes=8
  .venv/bin/python -m benchmarks.bench_budget --parts=tiny \
      --tiny_cases=64:64,128:1024,128:1024:4
  .venv/bin/python -m benchmarks.bench_budget --parts=base

Every part runs its cases in this one process and prints one table with
each case's ratio to n = 256 at the same image size (shared CPUs are noisy:
compare within a run).

Parts:
  render  `render.render` alone (default options but --tile_sizes; one
          frame, C = 3) at S x S for S in --sizes and n in --num_gaussians,
          for two laws (--sizings) of
          Gaussian size (world units; the default camera sees +-8 units at
          depth 8, so one unit is S / 16 pixels):
            coverage  scales U(0.25, 0.8) x 16 / sqrt(n): each axis 0.25 to
                      0.8 of the spacing of n Gaussians spread over the
                      view, so coverage stays constant, as a trained model's
                      would. At n = 64 this is U(0.5, 1.6): the 10-90 %
                      range of the shipped tiny checkpoints' scales.
            fixed     scales U(0.5, 1.6) at every n (coverage grows with n;
                      also about the tiny model's initial scale, 1.25).
          Centres x, y U(-8, 8), z U(-0.5, 0.5) (depth 7.5 to 8.5);
          opacities U(0.6, 1) (the checkpoints: 0.67 to 0.99); random
          rotations and colours. Forward and forward+backward (gradient of
          sum(image * ramp) w.r.t. all inputs) are the minimum over
          --repeats rounds, each round timing every case once (wall clock
          and this process's CPU time); memory is the compiled forward +
          backward's temporaries; 'pairs/tile' the mean tile-list length.
  tiny    configs/pretrain.py:tiny with model.num_frames = 2 (2-frame
          windows), model.image_size = S, model.num_gaussians = n and
          model.gaussians_per_query = k (--tiny_cases S:n or S:n:k; by
          default n = 64, 256, 1024 at S = 64, 128, and n = 1024 at k = 4:
          the decoder of 256 queries), at
          its batch (8 clips) on one device, step 0 (initial Gaussians):
          the trainer's step (`gpu_check.measure_step`: median of --steps
          after a warm-up; whole-step memory from the compiled memory
          analysis, arguments + outputs + temporaries - donated), and the
          renderer's share: `vgmae.render_video` forward+backward on the
          model's own Gaussians for the batch, over the step time. Also
          the step's FLOPs from XLA's cost analysis (exact for the
          network; the renderer's while loops count once).
  base    configs/pretrain.py:base (16 x 224 x 224) at n (or n:k) in
          --base_num_gaussians: the compiled train step's memory per clip
          (`bench_train.bench_size`: batch 1, blockwise attention, remat
          full, decoder scan, FAST_CPU_COMPILE; nothing is allocated).
"""
import argparse
import itertools
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import bench_render
from benchmarks import bench_train
from benchmarks import cli_args
from benchmarks import gpu_check
from configs import pretrain
from vgmae_jax import models
from vgmae_jax import render
from vgmae_jax.render import tiles
from vgmae_jax.train import sharding
from vgmae_jax.train import train_state

PARTS = ('render', 'tiny', 'base')
SIZINGS = ('coverage', 'fixed')
REFERENCE_N = 256  # Ratios are to this budget.
# n = 4096 is left out by default: one step takes minutes on 2 CPU cores
# (decoder attention over 2 x 4096 query tokens).
TINY_CASES = [(64, 64, 1), (64, 256, 1), (64, 1024, 1), (64, 1024, 4),
              (128, 64, 1), (128, 256, 1), (128, 1024, 1), (128, 1024, 4)]
VIEW_HALF_WIDTH = 8.0  # World units seen at depth 8 by default_camera.


def make_scene(n: int, sizing: str, seed: int = 0) -> list:
  """One frame's render inputs (see the module doc), float32 jnp arrays."""
  rng = np.random.default_rng(seed)
  w = VIEW_HALF_WIDTH
  means = np.stack([rng.uniform(-w, w, n), rng.uniform(-w, w, n),
                    rng.uniform(-0.5, 0.5, n)], -1)
  if sizing == 'coverage':
    scales = rng.uniform(0.25, 0.8, (n, 3)) * 2 * w / np.sqrt(n)
  elif sizing == 'fixed':
    scales = rng.uniform(0.5, 1.6, (n, 3))
  else:
    raise ValueError(f'sizing must be one of {SIZINGS}, got {sizing!r}')
  arrays = (means, scales, rng.normal(size=(n, 4)), rng.uniform(0.6, 1.0, n),
            rng.uniform(0, 1, (n, 3)), np.ones(3))
  return [jnp.asarray(a, jnp.float32) for a in arrays]


def _timed(compiled, args) -> tuple[float, float]:
  """(wall s, process CPU s) of one call."""
  t0, c0 = time.perf_counter(), time.process_time()
  jax.block_until_ready(compiled(*args))
  return time.perf_counter() - t0, time.process_time() - c0


def bench_render_cases(sizings, sizes, tile_sizes, budgets,
                       repeats: int) -> list[dict]:
  """The 'render' part: one record per (sizing, S, tile size, n)."""
  cases = []
  for sizing, size, tile_size in itertools.product(sizings, sizes,
                                                   tile_sizes):
    camera = render.default_camera(size, size)
    for n in budgets:
      args = make_scene(n, sizing, seed=n)
      fwd, fwd_bwd = bench_render.make_fns('tiled', camera,
                                           {'tile_size': tile_size})
      case = {'sizing': sizing, 'size': size, 'tile_size': tile_size,
              'n': n, 'args': args}
      for name, fn in (('fwd', fwd), ('fwd_bwd', fwd_bwd)):
        exe, seconds, temp = bench_render.compile_fn(fn, args)
        jax.block_until_ready(exe(*args))  # Warm-up.
        case[name] = exe
        case[f'{name}_compile_s'] = seconds
        case[f'{name}_temp_mib'] = temp / 2**20
      stats = tiles.tile_statistics(*args[:4], camera, tile_size)
      num_tiles = tiles.make_config(size, size, n, tile_size).num_tiles
      case['pairs_per_tile'] = float(jnp.mean(stats['counts'][:num_tiles]))
      case['windows'] = int(stats['num_windows'])
      cases.append(case)
  for _ in range(repeats):  # Rounds: every case once per round.
    for case in cases:
      for name in ('fwd', 'fwd_bwd'):
        wall, cpu = _timed(case[name], case['args'])
        case[f'{name}_ms'] = min(case.get(f'{name}_ms', np.inf), 1e3 * wall)
        case[f'{name}_cpu_ms'] = min(case.get(f'{name}_cpu_ms', np.inf),
                                     1e3 * cpu)
  return [{k: v for k, v in case.items()
           if k not in ('args', 'fwd', 'fwd_bwd')} for case in cases]


def tiny_config(size: int, n: int, per_query: int = 1):
  """configs/pretrain.py:tiny with 2-frame windows, S x S and n Gaussians,
  k = per_query per query token."""
  config = pretrain.get_config('tiny')
  with config.unlocked():
    config.model.num_frames = 2
    config.model.image_size = size
    config.model.num_gaussians = n
    config.model.gaussians_per_query = per_query
  return config


def bench_tiny_case(size: int, n: int, steps: int, per_query: int = 1
                    ) -> dict:
  """The 'tiny' part for one (S, n, k)."""
  config = tiny_config(size, n, per_query)
  record = gpu_check.measure_step(config, steps, None,
                                  {'part': 'tiny', 'na': ''})
  m = config.model
  model = models.create_model(config.model_name, m)
  tx, _ = train_state.create_optimizer(config)
  params = train_state.create_train_state(
      config, jax.random.PRNGKey(0), sharding.make_mesh(jax.local_devices()[:1]),
      model=model, tx=tx).params  # The step's initial params.
  video = np.random.default_rng(0).random(
      (config.batch_size, m.num_frames, size, size, 3), dtype=np.float32)
  forward = jax.jit(lambda p, v: model.apply(
      {'params': p}, v, train=False, rngs={'masking': jax.random.PRNGKey(1)}))
  # Only its values are used: compiled at -O0 (quicker to compile).
  _, aux = forward.lower(params, video).compile(
      bench_train.FAST_CPU_COMPILE)(params, video)
  gaussians = jax.device_get(aux['gaussians'])
  render_fwd_bwd = bench_train.render_video_fwd_bwd(m)
  jax.block_until_ready(render_fwd_bwd(gaussians))
  times = [_timed(render_fwd_bwd, (gaussians,))[0] for _ in range(steps)]
  record = {k: v for k, v in record.items() if k in (
      'compile_s', 'time_s', 'steps_per_s', 'clips_per_s', 'memory',
      'train_flops', 'loss')}
  record.update(size=size, n=n, per_query=per_query, num_frames=m.num_frames,
                batch_size=config.batch_size,
                render_s=float(np.median(times)))
  record['renderer_share'] = record['render_s'] / record['time_s']
  return record


def bench_base_case(n: int, per_query: int = 1) -> dict:
  """The 'base' part for one (n, k) (compiled memory only)."""
  record = bench_train.bench_size(
      'base', attention='blockwise', remat='full', batch_size=1, stub=False,
      scan_layers='decoder', fast_compile=True,
      model_overrides={'num_gaussians': n, 'gaussians_per_query': per_query})
  return {'n': n, 'per_query': per_query, 'compile_s': record['compile_s'],
          'temp_bytes_per_clip': record['temp_bytes_per_clip'],
          'peak_estimate_bytes': record['memory']['peak_estimate_bytes'],
          'state_bytes': record['state_bytes']}


def _ratio(records, record, key):
  """record[key] over the n = REFERENCE_N, k = 1 record of the same group."""
  same = [r for r in records if r['n'] == REFERENCE_N and r.get(
      'per_query', 1) == 1 and all(
      r.get(k) == record.get(k) for k in ('sizing', 'size', 'tile_size'))]
  return record[key] / same[0][key] if same and same[0][key] else np.nan


def format_render(records) -> str:
  lines = ['| sizing | S | tile | n | fwd ms | x | fwd+bwd ms | x | fwd+bwd '
           'CPU ms | x | fwd+bwd temp MiB | pairs/tile | windows |',
           '|---|---|---|---|---|---|---|---|---|---|---|---|---|']
  for r in records:
    lines.append(
        f"| {r['sizing']} | {r['size']} | {r['tile_size']} | {r['n']} | "
        f"{r['fwd_ms']:.1f} | "
        f"{_ratio(records, r, 'fwd_ms'):.2f} | {r['fwd_bwd_ms']:.1f} | "
        f"{_ratio(records, r, 'fwd_bwd_ms'):.2f} | "
        f"{r['fwd_bwd_cpu_ms']:.1f} | "
        f"{_ratio(records, r, 'fwd_bwd_cpu_ms'):.2f} | "
        f"{r['fwd_bwd_temp_mib']:.2f} | {r['pairs_per_tile']:.1f} | "
        f"{r['windows']} |")
  return '\n'.join(lines)


def format_tiny(records) -> str:
  lines = ['| S | n | k | step s | x | steps/s | renderer fwd+bwd s | '
           'renderer share | step memory GiB | x | step GFLOP (XLA) |',
           '|---|---|---|---|---|---|---|---|---|---|---|']
  for r in records:
    r['memory_gib'] = r['memory']['peak_estimate_bytes'] / 2**30
  for r in records:
    lines.append(
        f"| {r['size']} | {r['n']} | {r['per_query']} | {r['time_s']:.2f} | "
        f"{_ratio(records, r, 'time_s'):.2f} | {r['steps_per_s']:.2f} | "
        f"{r['render_s']:.2f} | {100 * r['renderer_share']:.0f} % | "
        f"{r['memory_gib']:.3f} | {_ratio(records, r, 'memory_gib'):.2f} | "
        f"{r['train_flops'] / 1e9:.0f} |")
  return '\n'.join(lines)


def format_base(records) -> str:
  lines = ['| n | k | temporaries / clip GiB | x | whole step GiB | '
           'compile s |', '|---|---|---|---|---|---|']
  for r in records:
    lines.append(
        f"| {r['n']} | {r['per_query']} | "
        f"{r['temp_bytes_per_clip'] / 2**30:.3f} | "
        f"{_ratio(records, r, 'temp_bytes_per_clip'):.3f} | "
        f"{r['peak_estimate_bytes'] / 2**30:.2f} | {r['compile_s']:.0f} |")
  return '\n'.join(lines)


def case_list(text: str, width: int = 2) -> list[tuple[int, ...]]:
  """Type for '64:64,128:1024,128:1024:4': (image size, Gaussians[,
  Gaussians per query]) cases, k = 1 where left out (width 1: 'n[:k]')."""
  try:
    cases = [tuple(int(v) for v in c.split(':')) for c in text.split(',')]
  except ValueError:
    cases = []
  if not cases or any(len(c) not in (width, width + 1) or min(c) < 1
                      for c in cases):
    what = 'S:n or S:n:k' if width == 2 else 'n or n:k'
    raise argparse.ArgumentTypeError(
        f'expected comma-separated {what} cases of ints >= 1, got {text!r}')
  return [c if len(c) == width + 1 else c + (1,) for c in cases]


def budget_list(text: str) -> list[tuple[int, int]]:
  """Type for '256,1024,1024:4': (Gaussians, Gaussians per query) cases."""
  return case_list(text, width=1)


def main(argv=None):
  parser = cli_args.Parser(description=__doc__.split('\n')[0])
  parser.add_argument('--parts', type=cli_args.choice_list(PARTS),
                      default=list(PARTS))
  parser.add_argument('--sizes', type=cli_args.int_list(), default=[64, 128])
  parser.add_argument('--sizings', type=cli_args.choice_list(SIZINGS),
                      default=list(SIZINGS), help='render: size laws')
  parser.add_argument('--tile_sizes', type=cli_args.int_list(), default=[16],
                      help='render: tile sizes')
  parser.add_argument('--num_gaussians', type=cli_args.int_list(),
                      default=[64, 256, 1024, 4096])
  parser.add_argument('--base_num_gaussians', type=budget_list,
                      default=[(256, 1), (1024, 1), (1024, 4)],
                      help="base: 'n[:k],...'")
  parser.add_argument('--repeats', type=cli_args.positive_int, default=5,
                      help='render: timing rounds')
  parser.add_argument('--steps', type=cli_args.positive_int, default=2,
                      help='tiny: timed steps (and renderer calls)')
  parser.add_argument('--tiny_cases', type=case_list,
                      default=TINY_CASES, help="tiny: 'S:n[:k],...'")
  parser.add_argument('--json', default='')
  args = parser.parse_args(argv)
  print(f'devices: {jax.device_count()} x {jax.devices()[0].device_kind}, '
        f'jax {jax.__version__}, {os.cpu_count()} CPUs, load average '
        f'{os.getloadavg()[0]:.1f}', flush=True)
  results = {}
  if 'render' in args.parts:
    results['render'] = bench_render_cases(
        args.sizings, args.sizes, args.tile_sizes, args.num_gaussians,
        args.repeats)
    print(format_render(results['render']), flush=True)
  if 'tiny' in args.parts:
    results['tiny'] = []
    for size, n, per_query in args.tiny_cases:
      results['tiny'].append(bench_tiny_case(size, n, args.steps, per_query))
      print(json.dumps(results['tiny'][-1]), flush=True)
    print(format_tiny(results['tiny']), flush=True)
  if 'base' in args.parts:
    results['base'] = [bench_base_case(n, k)
                       for n, k in args.base_num_gaussians]
    print(format_base(results['base']), flush=True)
  print(f'load average at the end: {os.getloadavg()[0]:.1f}')
  if args.json:
    with open(args.json, 'w') as f:
      json.dump(results, f, indent=1)


if __name__ == '__main__':
  main()
