# Copyright 2026 The vgmae_jax Authors.
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

r"""Benchmark: tiled custom-VJP renderer vs dense plain autodiff.

One clip of `--frames` frames (default 16) with N Gaussians at SxS, C = 3,
random scenes resembling the model's (means = 5 tanh(normal), i.e. depth
3..13 under `default_camera`; scales U(0.05, 1); opacities U(0.1, 1); white
background). Both implementations run in this process, frame by frame, with
the same per-frame jitted functions, alternating so that noise on a shared
CPU hits both alike. Reports per-frame forward and forward+backward times,
their ratios, compile times, compiled temporary memory, the fraction of
Gaussian-pixel pairs culled and the agreement of images and gradients.
With `--rss`, each implementation is also run alone in a subprocess under
`/usr/bin/time -v` to report its maximum resident set size.

  .venv/bin/python benchmarks/bench_render.py --frames 4 --rss
"""

import argparse
import json
import os
import re
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(
    os.path.abspath(__file__))))
# pylint: disable=g-import-not-at-top,wrong-import-position
from vgmae_jax import render
from vgmae_jax.render import tiles
# pylint: enable=g-import-not-at-top,wrong-import-position


def draw(rng, field, shape):
  """One field of a random scene (the distributions of the module doc)."""
  if field == 'means':
    return 5.0 * np.tanh(rng.normal(size=shape))
  if field == 'scales':
    return rng.uniform(0.05, 1.0, shape)
  if field == 'quats':
    return rng.normal(size=shape)
  if field == 'opacities':
    return rng.uniform(0.1, 1.0, shape)
  return rng.uniform(0.0, 1.0, shape)  # features / colours


def make_clip(frames, n, channels, seed):
  """Per-frame tuples (means, scales, quats, opacities, features, bg)."""
  rng = np.random.default_rng(seed)
  clip = []
  for _ in range(frames):
    means = draw(rng, 'means', (n, 3))
    scales = draw(rng, 'scales', (n, 3))
    quats = draw(rng, 'quats', (n, 4))
    opacities = draw(rng, 'opacities', n)
    features = draw(rng, 'features', (n, channels))
    background = np.ones(channels)
    clip.append(tuple(jnp.asarray(a, jnp.float32) for a in (
        means, scales, quats, opacities, features, background)))
  return clip


def make_video_gaussians(batch, frames, n, seed):
  """Random Gaussians in the model's layout (`vgmae.render_video`).

  Returns float32 numpy {'means' [B, T, N, 3], 'scales' [B, N, 3],
  'quats' [B, N, 4], 'opacities' [B, N], 'colors' [B, T, N, 3]}: per-clip
  shapes, per-frame positions and colours, drawn as in `make_clip`.
  """
  rng = np.random.default_rng(seed)
  shapes = {'means': (batch, frames, n, 3), 'scales': (batch, n, 3),
            'quats': (batch, n, 4), 'opacities': (batch, n),
            'colors': (batch, frames, n, 3)}
  return {k: draw(rng, k, shape).astype(np.float32)
          for k, shape in shapes.items()}


def make_fns(method, camera, opts):
  """(forward, forward+backward) jitted per-frame functions."""

  def image(means, scales, quats, opacities, features, background):
    return render.render(means, scales, quats, opacities, features, camera,
                         background, method=method, **opts)['image']

  def loss(*args):
    img = image(*args)
    return jnp.sum(img * jnp.linspace(0.0, 1.0, img.size).reshape(img.shape))

  return jax.jit(image), jax.jit(jax.grad(loss, argnums=tuple(range(6))))


def compile_fn(fn, args):
  start = time.perf_counter()
  compiled = fn.lower(*args).compile()
  seconds = time.perf_counter() - start
  memory = compiled.memory_analysis()
  temp = getattr(memory, 'temp_size_in_bytes', float('nan'))
  return compiled, seconds, temp


def time_clip(compiled, clip):
  start = time.perf_counter()
  for frame in clip:
    jax.block_until_ready(compiled(*frame))
  return (time.perf_counter() - start) / len(clip)


def max_rss_mib(argv, method):
  """Runs this script for one method under /usr/bin/time -v."""
  cmd = ['/usr/bin/time', '-v', sys.executable, os.path.abspath(__file__),
         '--only', method] + argv
  proc = subprocess.run(cmd, capture_output=True, text=True, check=True)
  match = re.search(r'Maximum resident set size \(kbytes\): (\d+)',
                    proc.stderr)
  return int(match.group(1)) / 1024 if match else float('nan')


def main():
  parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  parser.add_argument('--frames', type=int, default=16)
  parser.add_argument('--num-gaussians', type=int, default=256)
  parser.add_argument('--size', type=int, default=224)
  parser.add_argument('--channels', type=int, default=3)
  parser.add_argument('--repeats', type=int, default=3)
  parser.add_argument('--tile-size', type=int, default=16)
  parser.add_argument('--chunk-size', type=int, default=8)
  parser.add_argument('--seed', type=int, default=0)
  parser.add_argument('--no-vmap', action='store_true',
                      help='skip the tiled renderer vmapped over the clip')
  parser.add_argument('--rss', action='store_true',
                      help='also measure max RSS per method in subprocesses')
  parser.add_argument('--only', choices=['tiled', 'dense'], default=None,
                      help=argparse.SUPPRESS)
  args = parser.parse_args()
  camera = render.default_camera(args.size, args.size)
  clip = make_clip(args.frames, args.num_gaussians, args.channels, args.seed)
  opts = {'tiled': dict(tile_size=args.tile_size, chunk_size=args.chunk_size),
          'dense': {}}
  methods = [args.only] if args.only else ['tiled', 'dense']
  compiled, results = {}, {m: {} for m in methods}
  for method in methods:
    fwd, fwd_bwd = make_fns(method, camera, opts[method])
    for name, fn in (('fwd', fwd), ('fwd_bwd', fwd_bwd)):
      exe, seconds, temp = compile_fn(fn, clip[0])
      compiled[method, name] = exe
      results[method][f'{name}_compile_s'] = seconds
      results[method][f'{name}_temp_mib'] = temp / 2**20
  for name in ('fwd', 'fwd_bwd'):
    for method in methods:  # Warm-up.
      jax.block_until_ready(compiled[method, name](*clip[0]))
    times = {m: [] for m in methods}
    for _ in range(args.repeats):
      for method in methods:
        times[method].append(time_clip(compiled[method, name], clip))
    for method in methods:
      results[method][f'{name}_ms'] = 1e3 * float(np.min(times[method]))
      results[method][f'{name}_ms_median'] = 1e3 * float(
          np.median(times[method]))
  if args.only:
    print(json.dumps(results))
    return
  image_err, grad_err = 0.0, 0.0
  for frame in clip:
    image_err = max(image_err, float(jnp.max(jnp.abs(
        compiled['tiled', 'fwd'](*frame) - compiled['dense', 'fwd'](*frame)))))
    for g_t, g_d in zip(compiled['tiled', 'fwd_bwd'](*frame),
                        compiled['dense', 'fwd_bwd'](*frame)):
      scale = float(jnp.max(jnp.abs(g_d))) + 1e-12
      grad_err = max(grad_err, float(jnp.max(jnp.abs(g_t - g_d))) / scale)
  stats = [tiles.tile_statistics(*frame[:4], camera, args.tile_size,
                                 args.chunk_size) for frame in clip]
  listed = float(np.mean([s['listed_fraction'] for s in stats]))
  evaluated = float(np.mean([s['evaluated_fraction'] for s in stats]))
  print(f'device: {jax.devices()[0].device_kind}, jax {jax.__version__}, '
        f'{args.frames} frames, N={args.num_gaussians}, '
        f'{args.size}x{args.size}, C={args.channels}, '
        f'tile {args.tile_size}, chunk {args.chunk_size}')
  print(f'{"":26s}{"tiled":>12s}{"dense":>12s}{"dense/tiled":>13s}')
  rows = [('fwd ms/frame (min)', 'fwd_ms'),
          ('fwd ms/frame (median)', 'fwd_ms_median'),
          ('fwd+bwd ms/frame (min)', 'fwd_bwd_ms'),
          ('fwd+bwd ms/frame (median)', 'fwd_bwd_ms_median'),
          ('fwd temp MiB', 'fwd_temp_mib'),
          ('fwd+bwd temp MiB', 'fwd_bwd_temp_mib'),
          ('fwd compile s', 'fwd_compile_s'),
          ('fwd+bwd compile s', 'fwd_bwd_compile_s')]
  for label, key in rows:
    t, d = results['tiled'][key], results['dense'][key]
    print(f'{label:26s}{t:12.2f}{d:12.2f}{d / t:13.2f}')
  mem_pct = 100 * results['tiled']['fwd_bwd_temp_mib'] / results['dense'][
      'fwd_bwd_temp_mib']
  print(f'fwd+bwd temp memory: tiled = {mem_pct:.2f}% of dense')
  if not args.no_vmap:
    stacked = [jnp.stack(x) for x in zip(*clip)]
    fwd, fwd_bwd = make_fns('tiled', camera, opts['tiled'])
    line = []
    for name, fn in (('fwd', fwd), ('fwd+bwd', fwd_bwd)):
      exe, seconds, temp = compile_fn(jax.jit(jax.vmap(fn)), stacked)
      jax.block_until_ready(exe(*stacked))
      best = min(time_clip(exe, [stacked]) for _ in range(args.repeats))
      line.append(f'{name} {1e3 * best / args.frames:.2f} ms/frame, '
                  f'{temp / 2**20:.1f} MiB temp, compile {seconds:.1f} s')
    print(f'tiled, jax.vmap over the {args.frames}-frame clip: ' +
          '; '.join(line))
  if args.rss:
    argv = [f'--frames={args.frames}', f'--size={args.size}',
            f'--num-gaussians={args.num_gaussians}',
            f'--channels={args.channels}', f'--seed={args.seed}',
            f'--tile-size={args.tile_size}', f'--chunk-size={args.chunk_size}',
            '--repeats=1']
    rss = {m: max_rss_mib(argv, m) for m in ('tiled', 'dense')}
    print(f'max RSS MiB (alone, /usr/bin/time -v): tiled {rss["tiled"]:.0f}, '
          f'dense {rss["dense"]:.0f}')
  print(f'pairs culled: {100 * (1 - listed):.1f}% of the N*H*W pairs are '
        f'outside every tile list; {100 * (1 - evaluated):.1f}% are never '
        f'evaluated (incl. padding to the longest list)')
  print(f'max |image tiled - dense| = {image_err:.2e}; '
        f'max relative gradient difference = {grad_err:.2e}')


if __name__ == '__main__':
  main()
