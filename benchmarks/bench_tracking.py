r"""Zero-shot tracking throughput and where the time goes.

  python -m benchmarks.bench_tracking            # paper sizes (below)
  python -m benchmarks.bench_tracking --quick    # 64x64, 8 frames, smoke run

Default sizes: 256 queries, one 16-frame window
at 224 x 224, 256 Gaussians with model-like statistics (means in the
5 tanh box, scales 0.1-0.6, opacities 0.2-0.9, random 0.1-unit steps).

Reports the best of `--repeats` timed runs after one compile run, for
queries all on frame 0 ('first') and on frames 0, 5, 10, 15 ('strided'):
  render flow   `track_zero_shot(flow_source='render')` (the paper), split
                into the [T, H, W, 4] flow render (`rendered_flow.flow_fields`),
                the `contribution_weights` calls at [Q, 2] points (frames a
                scan has no active query on are skipped) and the rest
                (projection, top-k, bilinear sampling, update)
  weights flow  `track_zero_shot(flow_source='weights')`: F(p) from the same
                weights, no dense render
and XLA's temporary-buffer size of the compiled tracker.
"""
import argparse
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from vgmae_jax import render
from vgmae_jax.render import rendered_flow
from vgmae_jax.tracking import zero_shot


def make_scene(num_frames, num_gaussians, seed=0):
  rng = np.random.default_rng(seed)
  start = 5 * np.tanh(rng.normal(0, 0.6, (num_gaussians, 3)))
  steps = rng.normal(0, 0.1, (num_frames - 1, num_gaussians, 3))
  means = np.concatenate([start[None], start[None] + np.cumsum(steps, 0)])
  quats = rng.normal(size=(num_gaussians, 4))
  quats /= np.linalg.norm(quats, axis=-1, keepdims=True)
  return (jnp.asarray(means, jnp.float32),
          jnp.asarray(rng.uniform(0.1, 0.6, (num_gaussians, 3)), jnp.float32),
          jnp.asarray(quats, jnp.float32),
          jnp.asarray(rng.uniform(0.2, 0.9, num_gaussians), jnp.float32))


def best_times(fns, repeats):
  """Best wall time of each callable; rounds interleave them (shared CPU)."""
  for fn in fns.values():
    jax.block_until_ready(fn())  # compile + warm up
  best = {name: float('inf') for name in fns}
  for _ in range(repeats):
    for name, fn in fns.items():
      start = time.perf_counter()
      jax.block_until_ready(fn())
      best[name] = min(best[name], time.perf_counter() - start)
  return best


def main():
  parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  parser.add_argument('--quick', action='store_true')
  parser.add_argument('--queries', type=int, default=256)
  parser.add_argument('--frames', type=int, default=16)
  parser.add_argument('--size', type=int, default=224)
  parser.add_argument('--gaussians', type=int, default=256)
  parser.add_argument('--repeats', type=int, default=5)
  args = parser.parse_args()
  if args.quick:
    args.frames, args.size, args.repeats = 8, 64, 2
  num_frames, size, num_queries = args.frames, args.size, args.queries
  camera = render.default_camera(size, size)
  means, scales, quats, opac = make_scene(num_frames, args.gaussians)
  rng = np.random.default_rng(1)
  xy = rng.uniform(0, size, (num_queries, 2))
  strided_t = rng.choice(np.arange(0, num_frames, 5), num_queries)
  scenarios = {
      # frame-0 queries: forward scan T frames, backward scan 1 frame
      'first': (np.zeros(num_queries), num_frames + 1),
      # queries on frames 0, 5, 10, ...: both scans (nearly) everywhere
      'strided': (strided_t, 2 * num_frames - min(strided_t) -
                  (num_frames - 1 - max(strided_t))),
  }

  flow = jax.jit(rendered_flow.flow_fields)

  @jax.jit
  def weights_only(means, points):
    def frame(carry, means_t):
      w = render.contribution_weights(means_t, scales, quats, opac, camera,
                                      points + carry)
      return carry + 1e-9 * jnp.sum(w), None
    total, _ = jax.lax.scan(frame, jnp.zeros(()), means)
    return total

  points = jnp.asarray(xy, jnp.float32)
  fns = {'flow': lambda: flow(means, scales, quats, opac, camera),
         'weights': lambda: weights_only(means, points)}
  for name, (query_t, _) in scenarios.items():
    queries = jnp.asarray(np.stack([query_t, xy[:, 1], xy[:, 0]], -1),
                          jnp.float32)
    for source in ('render', 'weights'):
      fns[f'{name}/{source}'] = functools.partial(
          zero_shot.track_zero_shot, means, scales, quats, opac, camera,
          queries, flow_source=source)
  best = best_times(fns, args.repeats)
  t_flow, t_call = best['flow'], best['weights'] / num_frames
  print(f'device: {jax.devices()[0].device_kind} x {jax.device_count()}, '
        f'jax {jax.__version__}')
  print(f'{num_queries} queries, {num_frames} frames, {size}x{size}, '
        f'{args.gaussians} Gaussians (best of {args.repeats})')
  print(f'flow render ({num_frames} x [H, W, 4])  {t_flow:7.3f} s; '
        f'contribution_weights [Q, N]: {1e3 * t_call:6.2f} ms / frame')
  for name, (_, calls) in scenarios.items():
    t_total, t_wflow = best[f'{name}/render'], best[f'{name}/weights']
    t_weights = calls * t_call
    rest = t_total - t_flow - t_weights
    print(f'[{name}] render flow (paper): {t_total:7.3f} s = '
          f'{num_frames / t_total:6.1f} frames/s | flow '
          f'{100 * t_flow / t_total:3.0f}%, weights ({calls} frames) '
          f'{100 * t_weights / t_total:3.0f}%, rest '
          f'{100 * rest / t_total:3.0f}%')
    print(f'[{name}] weights flow:        {t_wflow:7.3f} s = '
          f'{num_frames / t_wflow:6.1f} frames/s')
  compiled = zero_shot.lower_track_zero_shot(
      means, scales, quats, opac, camera, queries,
      flow_source='render').compile()
  memory = compiled.memory_analysis()
  temp_mib = (memory.temp_size_in_bytes / 2**20) if memory else float('nan')
  print(f'tracker XLA temporaries (render flow): {temp_mib:.1f} MiB '
        f'(an [H, W, N] float32 weight map alone would be '
        f'{size * size * args.gaussians * 4 / 2**20:.0f} MiB per frame)')


if __name__ == '__main__':
  main()
