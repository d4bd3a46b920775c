r"""AJ against seconds per frame of the test-time motion fit's settings.

  python -m benchmarks.bench_fit                       # every preset below
  python -m benchmarks.bench_fit --num_videos=4 --settings=adam80,gn10_w5_g32
  python -m benchmarks.bench_fit --quick               # 1 short video

Runs every setting on the SAME photo videos (`--split`, 24 frames at
256 x 256, 'first' queries by default, beta = 0, the shipped
`configs.common.SHIPPED_CHECKPOINT`): each video's windows are resized and
predicted once (without a fit), then each setting fits all of them
(`flow_fit.fit_window_motion` per window, or `fit_windows.
fit_windows_motion` in the groups `windows.group_sizes` makes, as
`protocols.make_gaussian_predictor` does), and the fitted Gaussians are
tracked (`windows.track_long_video`) and scored (TAP-Vid AJ / OA).

Timing: fit seconds per video frame, counted around the fit calls only
(prediction and tracking are printed apart; tracking without video 0,
which compiles the tracker). Compile time is apart too: before video 0 is
timed, its first fit call (one window, or the first group) is made twice,
and the compile time is the first minus the second. Settings are interleaved per video, so a shared machine's load
hits them alike; "x" is the speed-up over the first setting measured in the
same run (the baseline, today's fit). "dAJ" is the paired AJ difference to
the baseline (mean +- s.e. over videos).

Presets (`PRESETS`): adam80 is the plain fit (80 Adam steps, lr 0.1, the
flow re-rendered by the tiled renderer every step, one window at a time);
the names say what changes: _wR dense weights recomputed every R steps,
_gG windows in groups of G, _cos cosine rate, _cC C coarse steps first,
_warm warm starts, gnS S Gauss-Newton steps, _gain the per-pair gain,
_sS frames blurred by sigma = S pixels (`smooth`).
"""
import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from configs import common
from configs import eval_tapvid
from vgmae_jax.evals import evaluator
from vgmae_jax.evals import loading
from vgmae_jax.evals import protocols
from vgmae_jax.models import vgmae
from vgmae_jax.tracking import fit_windows
from vgmae_jax.tracking import flow_fit
from vgmae_jax.tracking import windows

CHECKPOINT = common.SHIPPED_CHECKPOINT
# name -> (fit kwargs, window group, warm start)
PRESETS = {
    'adam80': (dict(steps=80), 1, False),
    'adam80_w10': (dict(steps=80, weights_every=10), 1, False),
    'adam80_w10_g32': (dict(steps=80, weights_every=10), 32, False),
    'adam40_w10_g32': (dict(steps=40, weights_every=10), 32, False),
    'adam40_cos_lr0.2_w10_g32': (dict(steps=40, lr=0.2, schedule='cosine',
                                      weights_every=10), 32, False),
    'adam40_c40_w10_g32': (dict(steps=40, coarse_steps=40, weights_every=10),
                           32, False),
    'adam40_w10_warm_g32': (dict(steps=40, weights_every=10), 32, True),
    'gn10_w5': (dict(steps=10, solver='gauss_newton', weights_every=5), 1,
                False),
    'gn10_w5_g32': (dict(steps=10, solver='gauss_newton', weights_every=5),
                    32, False),
    'gn10_w1_g32': (dict(steps=10, solver='gauss_newton', weights_every=1),
                    32, False),
    'gn6_w3_g32': (dict(steps=6, solver='gauss_newton', weights_every=3), 32,
                   False),
    'gn8_c2_w5_g32': (dict(steps=8, coarse_steps=2, solver='gauss_newton',
                           weights_every=5), 32, False),
    'gn5_w5_warm_g32': (dict(steps=5, solver='gauss_newton', weights_every=5),
                        32, True),
    'gn3_w3_warm_g32': (dict(steps=3, solver='gauss_newton', weights_every=3),
                        32, True),
    'gn10_w5_warm_g32': (dict(steps=10, solver='gauss_newton',
                              weights_every=5), 32, True),
    'gn5_w5_gain_warm_g32': (dict(steps=5, solver='gauss_newton',
                                  weights_every=5, gain=True), 32, True),
    'gn5_w5_gain_s1_warm_g32': (dict(steps=5, solver='gauss_newton',
                                     weights_every=5, gain=True, smooth=1.0),
                                32, True),
    # FAST_FIT with other step counts: gnS_cC_wR_gain_s1_warm_g32
    **{f"gn{s}{f'_c{c}' if c else ''}_w{r}_gain_s1_warm_g32": (
        dict(steps=s, coarse_steps=c, solver='gauss_newton', weights_every=r,
             gain=True, smooth=1.0), 32, True)
       for s, c, r in ((3, 0, 3), (4, 0, 4), (8, 0, 8), (10, 0, 5),
                       (0, 5, 5), (2, 3, 5))},
    'gn6_w3_warm_g32': (dict(steps=6, solver='gauss_newton',
                             weights_every=3), 32, True),
    'gn6_w3_gain_warm_g32': (dict(steps=6, solver='gauss_newton',
                                  weights_every=3, gain=True), 32, True),
    'gn0_c5_w5_warm_g32': (dict(steps=0, coarse_steps=5,
                                solver='gauss_newton', weights_every=5), 32,
                           True),
    'gn2_c5_w5_warm_g32': (dict(steps=2, coarse_steps=5,
                                solver='gauss_newton', weights_every=5), 32,
                           True),
    'gn0_c10_w5_warm_g32': (dict(steps=0, coarse_steps=10,
                                 solver='gauss_newton', weights_every=5), 32,
                            True),
}


def fit_video(clips, gaussians, camera, fit, group, warm, tile_size,
              first_call_only=False):
  """Fitted means [W, k, N, 3] of one video's windows under one setting
  (only the first window or group with `first_call_only`)."""
  if group == 1 and not warm:
    out = []
    for w in range(1 if first_call_only else clips.shape[0]):
      g = {k: v[w] for k, v in gaussians.items()}
      out.append(flow_fit.fit_window_motion(clips[w], g, camera,
                                            tile_size=tile_size,
                                            **fit)['means'])
    return jax.block_until_ready(jnp.stack(out))
  out, carry, first = [], None, 0
  for count, padded in windows.group_sizes(clips.shape[0], group):
    ids = np.minimum(np.arange(first, first + padded), first + count - 1)
    g = {k: v[ids] for k, v in gaussians.items()}
    fitted, carry = fit_windows.fit_windows_motion(
        clips[ids], g, camera, warm_start=warm, carry=carry,
        tile_size=tile_size, **fit)
    out.append(fitted['means'][:count])
    first += count
    if first_call_only:
      break
  return jax.block_until_ready(jnp.concatenate(out))


def prepare(config, model, params, camera):
  """[(example, clips [W, k, S, S, 3], gaussians with a W axis)], and the
  prediction's seconds per frame (steady, after one compile)."""
  predict = protocols.make_gaussian_predictor(model, params)
  window = int(model.config.num_frames)
  out, seconds, frames = [], 0., 0
  for index, example in enumerate(evaluator.create_examples(config)):
    video = protocols.unbatch(example)[0]
    starts = windows.window_starts(video.shape[0], window)
    clips = jnp.stack([windows.resize_video(
        jnp.asarray(video[s:s + window]), height=camera.height,
        width=camera.width) for s in starts])
    if index == 0:
      jax.block_until_ready(predict(clips[0]))
    start = time.perf_counter()
    preds = [predict(c) for c in clips]
    jax.block_until_ready(preds)
    seconds += time.perf_counter() - start
    frames += video.shape[0]
    gaussians = {k: jnp.stack([p[k] for p in preds])
                 for k in flow_fit.GAUSSIAN_KEYS}
    out.append((example, clips, gaussians))
  return out, seconds / max(frames, 1)


def track_and_score(example, gaussians, means, camera, beta, query_mode,
                    flow_source='render'):
  """TAP-Vid metrics of the fitted windows, chained as the tracker does."""
  fitted = dict(gaussians, means=means)
  group = windows.WindowGroupPredictor(
      lambda clips, shared, carry: (fitted, carry), means.shape[0])
  track = lambda video, q: windows.track_long_video(
      video, q, group, camera, window=means.shape[1], beta=beta,
      flow_source=flow_source)
  return protocols.score(protocols.run_tapvid_protocol(example, track,
                                                       query_mode))


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  parser.add_argument('--checkpoint', default=CHECKPOINT)
  parser.add_argument('--num_videos', type=int, default=8)
  parser.add_argument('--split', default='validation')
  parser.add_argument('--family', default='rigid',
                      help='photo video family (data/photo_sets.py)')
  parser.add_argument('--query_mode', default='first')
  parser.add_argument('--beta', type=float, default=0.0)
  parser.add_argument('--flow_source', default='render',
                      choices=('render', 'weights'),
                      help="the tracker's flow (zero_shot.track_zero_shot)")
  parser.add_argument('--settings', default=','.join(PRESETS),
                      help='comma list of PRESETS names (the first is the '
                      'baseline)')
  parser.add_argument('--quick', action='store_true',
                      help='1 video of 6 frames, 2 cheap settings (smoke)')
  args = parser.parse_args(argv)
  names = [n.strip() for n in args.settings.split(',') if n.strip()]
  unknown = [n for n in names if n not in PRESETS]
  if unknown or not names:
    parser.error(f'--settings: unknown {unknown}; known: {list(PRESETS)}')
  config = eval_tapvid.get_config(f'dataset=photos,query_mode='
                                  f'{args.query_mode}')
  with config.unlocked():
    config.num_videos = args.num_videos
    config.photo_split = args.split
    config.photo_family = args.family
    if args.quick:
      config.num_videos, config.photo_num_frames = 1, 6
      config.photo_num_points = 32
  if args.quick:
    names = names[:2]
  _, model, params = loading.load_model(args.checkpoint)
  camera = vgmae.make_camera(model.config)
  tile_size = int(model.config.render_tile_size)
  videos, predict_spf = prepare(config, model, params, camera)
  frames = sum(int(e['video'].shape[1]) for e, _, _ in videos)
  track_frames = frames - (int(videos[0][0]['video'].shape[1])
                           if len(videos) > 1 else 0)
  rows = {n: {'seconds': 0., 'track': 0., 'aj': [], 'oa': []}
          for n in names}
  for index, (example, clips, gaussians) in enumerate(videos):
    for name in names:
      fit, group, warm = PRESETS[name]
      run = lambda first=False: fit_video(clips, gaussians, camera, fit,
                                          group, warm, tile_size, first)
      if index == 0:  # compile: the first call minus the same call again
        times = []
        for _ in range(2):
          start = time.perf_counter()
          run(first=True)
          times.append(time.perf_counter() - start)
        rows[name]['compile'] = times[0] - times[1]
      start = time.perf_counter()
      means = run()
      rows[name]['seconds'] += time.perf_counter() - start
      start = time.perf_counter()
      metrics = track_and_score(example, gaussians, means, camera, args.beta,
                                args.query_mode, args.flow_source)
      if index or len(videos) == 1:  # video 0 compiles the tracker
        rows[name]['track'] += time.perf_counter() - start
      rows[name]['aj'].append(100 * metrics['average_jaccard'])
      rows[name]['oa'].append(100 * metrics['occlusion_accuracy'])
  print(f'device: {jax.devices()[0].device_kind} x {jax.device_count()}; '
        f'{len(videos)} {args.split} photo videos ({args.family}), '
        f'{frames} frames, '
        f"query_mode '{args.query_mode}', beta {args.beta:g}, "
        f'flow {args.flow_source}, '
        f'{args.checkpoint}')
  print(f'prediction alone: {predict_spf:.4f} s/frame')
  base = rows[names[0]]
  base_spf = base['seconds'] / frames
  print(f"{'setting':28s} {'AJ':>6s} {'OA':>5s} {'dAJ':>13s} "
        f"{'fit s/frame':>11s} {'x':>6s} {'compile s':>9s} "
        f"{'track s/frame':>13s}")
  for name in names:
    row = rows[name]
    diff = np.asarray(row['aj']) - np.asarray(base['aj'])
    se = diff.std(ddof=1) / np.sqrt(len(diff)) if len(diff) > 1 else 0.
    spf = row['seconds'] / frames
    print(f"{name:28s} {np.mean(row['aj']):6.2f} {np.mean(row['oa']):5.1f} "
          f'{diff.mean():+6.2f} +-{se:4.2f} {spf:11.4f} '
          f'{base_spf / max(spf, 1e-12):6.1f} {row["compile"]:9.1f} '
          f"{row['track'] / track_frames:13.4f}", flush=True)
  return rows


if __name__ == '__main__':
  main()
