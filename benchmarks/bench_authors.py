r"""Zero-shot tracking cost of the authors' base model (forward only).

  python -m benchmarks.bench_authors --checkpoint=DIR/authors_zeroshot.npz
  python -m benchmarks.bench_authors              # random authors_base init

One 16-frame window of a 256 x 256 real-photo test video (`photo_sets`,
split 'test'), resized to the model's 224 x 224 as the evaluator does
(`windows.resize_video`), through `protocols.make_gaussian_predictor` (the
encoder sees every token; the render is dead code and dropped by XLA), then
the zero-shot tracker on that window's Gaussians (`zero_shot.track_zero_shot`,
the paper's settings, `--queries` queries on frame 0, flows rendered at
224 x 224). Reports compile time and the best of `--repeats` runs of each,
per window and per frame (window / 16; chained windows advance by 15
frames, so a long video costs window / 15 per frame).
"""
import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from vgmae_jax import config_files
from vgmae_jax import models
from vgmae_jax.data import photo_sets
from vgmae_jax.evals import loading
from vgmae_jax.evals import protocols
from vgmae_jax.models import vgmae
from vgmae_jax.tracking import windows
from vgmae_jax.tracking import zero_shot


def _timed(fn, repeats):
  """(output, first-call wall s, best wall s, CPU s of that best run).

  CPU seconds (this process, all threads) are what holds on a shared
  machine; the wall time depends on what else runs.
  """
  start = time.perf_counter()
  out = jax.block_until_ready(fn())
  first = time.perf_counter() - start
  best, cpu = float('inf'), float('inf')
  for _ in range(repeats):
    start, start_cpu = time.perf_counter(), time.process_time()
    jax.block_until_ready(fn())
    wall = time.perf_counter() - start
    if wall < best:
      best, cpu = wall, time.process_time() - start_cpu
  return out, first, best, cpu


def main():
  parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  parser.add_argument('--checkpoint', default='',
                      help='converted .npz (default: random authors_base)')
  parser.add_argument('--repeats', type=int, default=2)
  parser.add_argument('--queries', type=int, default=64)
  args = parser.parse_args()
  if args.checkpoint:
    config, model, params = loading.load_model(args.checkpoint)
  else:
    config = config_files.load_config('configs/pretrain.py:authors_base')
    model = models.create_model(config.model_name, config.model)
    m = config.model
    params = jax.jit(lambda v: model.init(
        {'params': jax.random.key(0)}, v, train=False)['params'])(
            jnp.zeros((1, m.num_frames, m.image_size, m.image_size, 3)))
  m = config.model
  k, size = int(m.num_frames), int(m.image_size)
  eval_config = config_files.load_config(
      'configs/eval_tapvid.py:dataset=photos')
  video = next(iter(photo_sets.photo_eval_videos(
      eval_config, 'test', num_videos=1)))['video'][:k]
  clip = windows.resize_video(jnp.asarray(video, jnp.float32) / 255.0,
                              height=size, width=size)
  predict = protocols.make_gaussian_predictor(model, params)
  g, first, best, cpu = _timed(lambda: predict(clip), args.repeats)
  print(f'{video.shape[1]}x{video.shape[2]} video -> {size}x{size}, {k} '
        f'frames: model forward {best:.2f} s wall ({cpu:.1f} CPU-s) per '
        f'window, {best / k:.3f} s wall ({cpu / k:.2f} CPU-s) per frame '
        f'({first:.1f} s incl. compile)')
  rng = np.random.default_rng(0)
  queries = np.concatenate([np.zeros((args.queries, 1)), rng.uniform(
      0, size, (args.queries, 2))], 1).astype(np.float32)
  camera = vgmae.make_camera(m)
  track = jax.jit(lambda g, q: zero_shot.track_zero_shot(
      g['means'], g['scales'], g['quats'], g['opacities'], camera, q,
      top_k=zero_shot.TOP_K, tau_vis=zero_shot.TAU_VIS, beta=zero_shot.BETA))
  _, first_t, best_t, cpu_t = _timed(lambda: track(g, queries),
                                     args.repeats)
  print(f'zero-shot tracker, {args.queries} queries: {best_t:.2f} s wall '
        f'({cpu_t:.1f} CPU-s) per window ({first_t:.1f} s incl. compile); '
        f'together {(best + best_t) / k:.3f} s wall '
        f'({(cpu + cpu_t) / k:.2f} CPU-s) per frame, '
        f'{(best + best_t) / (k - 1):.3f} s wall per frame of chained '
        'windows')


if __name__ == '__main__':
  main()
