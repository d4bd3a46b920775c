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

r"""Diagnostic: how many steps does it take to learn a clip's motion *with labels*?

The zero-shot tracker needs a network that computes clip-specific motion.
This measures how hard that is at the `tiny` scale, with the strongest
signal there is: direct supervision. Two regressors are trained side by side
on the same batches to predict a clip's ground-truth displacement (median
over the visible tracks, `gaussian_motion_probe.clip_motion`, pixels) from its first
and last frame:

  encoder   the `tiny` Video-GMAE encoder (trained from scratch) -> per patch
            [first-frame token ; last-frame token] -> MLP -> mean over
            patches -> MLP -> (dx, dy);
  pixels    the same head on the raw 8x8 patch pixels (no encoder).

Printed every `--every` steps: training MSE and the held-out slope (1 = the
motion is predicted, 0 = not) and R^2 on eval-split clips.

  .venv/bin/python benchmarks/motion_supervised.py --steps 1500
  .venv/bin/python benchmarks/motion_supervised.py --steps 30000 --models pixels
"""

import argparse
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from configs import pretrain
from vgmae_jax.data import synthetic
from vgmae_jax.models import pixel_mae
from vgmae_jax.models import vgmae
from vgmae_jax.tools import gaussian_motion_probe


class Regressor(nn.Module):
  """[B, T, S, S, 3] clip -> [B, 2] displacement (pixels)."""
  model_config: object
  use_encoder: bool

  @nn.compact
  def __call__(self, video):
    if self.use_encoder:
      tokens = vgmae.Model(self.model_config, name='model').encode(video)
    else:  # raw patches [B, T, L, p*p*3]
      b, t = video.shape[:2]
      tokens = pixel_mae.patchify(video, self.model_config.patch_size
                                  ).reshape(b, t, -1, video.shape[-1] *
                                            self.model_config.patch_size**2)
    x = jnp.concatenate([tokens[:, 0], tokens[:, -1]], -1)
    x = nn.gelu(nn.Dense(256)(x)).mean(1)
    return nn.Dense(2)(nn.gelu(nn.Dense(256)(x)))


def make_clips(split, num, args):
  """(videos float32 [num, 24, S, S, 3], tracks [num, N, 24, 2], occluded)."""
  out = [synthetic.generate_video(
      synthetic.split_seed(split, i), num_frames=24,
      resolution=args.resolution, camera_pan=True,
      texture_scale=args.texture_scale, pan_speed=args.pan_speed)
         for i in range(num)]
  return (np.stack([o['video'] for o in out]).astype(np.float32) / 255.,
          np.stack([o['points'] for o in out]) * args.resolution,
          np.stack([o['occluded'] for o in out]))


def sample(data, index, start, span):
  """Clips [B, 2, S, S, 3] (frames start, start + span) and targets [B, 2]."""
  videos, points, occluded = data
  frames = np.stack([start, start + span], 1)
  clips = videos[index[:, None], frames]
  targets = np.stack([gaussian_motion_probe.clip_motion(points[i][:, f],
                                               occluded[i][:, f])
                      for i, f in zip(index, frames)])
  return clips, np.nan_to_num(targets).astype(np.float32)


def main():
  parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  parser.add_argument('--steps', type=int, default=1500)
  parser.add_argument('--every', type=int, default=250)
  parser.add_argument('--batch', type=int, default=8)
  parser.add_argument('--lr', type=float, default=1e-3)
  parser.add_argument('--stride', type=int, default=1,
                      help='frames between the two frames of a clip')
  parser.add_argument('--pan_speed', type=float, default=0.1,
                      help='synthetic camera pan, width units per frame')
  parser.add_argument('--texture_scale', type=float, default=0.35)
  parser.add_argument('--resolution', type=int, default=64)
  parser.add_argument('--num_train', type=int, default=256)
  parser.add_argument('--num_eval', type=int, default=32)
  parser.add_argument('--models', default='encoder,pixels')
  args = parser.parse_args()

  mc = pretrain.get_config('tiny').model.copy_and_resolve_references()
  with mc.unlocked():
    mc.num_frames, mc.image_size = 2, args.resolution
  train = make_clips('train', args.num_train, args)
  ev_clips, ev_targets = sample(make_clips('eval', args.num_eval, args),
                                np.arange(args.num_eval),
                                np.zeros(args.num_eval, int), args.stride)
  print(f'held-out |displacement| {np.abs(ev_targets).mean():.2f} px per axis'
        f' ({args.num_eval} clips, stride {args.stride}, pan '
        f'{args.pan_speed}); train {args.num_train} videos', flush=True)
  tx = optax.adamw(optax.warmup_cosine_decay_schedule(
      0., args.lr, min(50, args.steps // 2), args.steps, args.lr * 0.01),
                   b2=0.95, weight_decay=0.05)
  runs = {}
  for name in args.models.split(','):
    net = Regressor(mc, use_encoder=(name == 'encoder'))
    params = net.init(jax.random.PRNGKey(0), jnp.asarray(ev_clips[:1]))

    def loss_fn(p, v, t, net=net):
      return jnp.mean((net.apply(p, v) - t)**2)

    @jax.jit
    def step(p, o, v, t, loss_fn=loss_fn):
      loss, g = jax.value_and_grad(loss_fn)(p, v, t)
      u, o = tx.update(g, o, p)
      return optax.apply_updates(p, u), o, loss
    runs[name] = dict(params=params, opt=tx.init(params), step=step,
                      predict=jax.jit(net.apply), losses=[])
  rng = np.random.default_rng(0)
  t0 = time.time()
  for i in range(1, args.steps + 1):
    index = rng.choice(args.num_train, args.batch, replace=False)
    clips, targets = sample(train, index, rng.integers(
        0, 24 - args.stride, args.batch), args.stride)
    for r in runs.values():
      r['params'], r['opt'], loss = r['step'](r['params'], r['opt'], clips,
                                              targets)
      r['losses'].append(float(loss))
    if i % args.every == 0 or i == args.steps:
      line = f'step {i:6d}'
      for name, r in runs.items():
        d = np.asarray(r['predict'](r['params'], ev_clips))
        slope = np.sum(d * ev_targets) / np.sum(ev_targets**2)
        r2 = 1 - np.sum((d - ev_targets)**2) / np.sum(
            (ev_targets - ev_targets.mean(0))**2)
        mse = np.mean(r['losses'][-args.every:])
        line += (f' | {name}: train mse {mse:.2f}, held-out slope '
                 f'{slope:.2f} R2 {r2:.2f}')
      print(line + f' | {time.time() - t0:.0f}s', flush=True)


if __name__ == '__main__':
  main()
