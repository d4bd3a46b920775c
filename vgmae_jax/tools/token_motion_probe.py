r"""Is the local motion linearly readable from a frozen encoder's tokens?

A frozen readout can only follow the content if the encoder's tokens carry
the motion where the query sits. This probe asks that with ridge
regression: for every window of k = `model.num_frames` frames (starts 0,
k - 1, 2 (k - 1), ..., as the tracker chains them) of real-photo videos,
each point visible at the window's first and last frames gives

  feature: the encoder tokens of every frame of the window at the point's
           first-frame (x, y) (`models.readout.sample_query_tokens`,
           bilinear on the token grid), concatenated: [k * D];
  target:  its true first -> last displacement, pixels of the S x S input.

The regression (features standardised, an unpenalised intercept) is fitted
on `--train_videos` videos of the photo 'train' split (the photos a readout
trains on) and scored on `--num_videos` held-out videos (`--split`) for
several ridge strengths: RMS error against zero motion's (predicting no
displacement) and the slope of predicted on true displacement
(`gaussian_motion_probe.motion_fit`: 1 = follows the content, 0 = static).
A probe below zero motion's error reads motion from the tokens; one at or
above it does not.

  python -m vgmae_jax.tools.token_motion_probe \
      --encoder=pretrained/tiny_photos_flow_128_6k.npz \
      [--train_videos=32] [--num_videos=16] [--split=validation] \
      [--family=rigid] [--points=64]
  # a random encoder of the same architecture (the control):
  python -m vgmae_jax.tools.token_motion_probe --encoder= \
      --pretrain_config=configs/pretrain.py:tiny_photos_flow_128_6k

Conventions: (x, y) raster pixels of the model's S x S input
(docs/conventions.md). Works for Video-GMAE and pixel-MAE checkpoints
(anything with params['encoder']).
"""
from typing import Any, Callable, Iterable

from absl import flags
import jax
import jax.numpy as jnp
import numpy as np

from vgmae_jax import cli
from vgmae_jax import config_files
from vgmae_jax.data import photo_sets
from vgmae_jax.evals import loading
from vgmae_jax.models import readout as readout_model
from vgmae_jax.readout import predict as readout_predict
from vgmae_jax.tools import gaussian_motion_probe
from vgmae_jax.tools import readout_motion_probe

RIDGE_STRENGTHS = (1e1, 1e2, 1e3, 1e4, 1e5)
EVAL_CONFIG = 'configs/eval_tapvid.py:dataset=photos'

Encode = Callable[[np.ndarray], np.ndarray]


def window_samples(encode: Encode, examples: Iterable[dict[str, Any]], *,
                   num_frames: int, size: int, max_points: int = 64
                   ) -> tuple[np.ndarray, np.ndarray]:
  """Token features and true displacements of every window's points.

  Args:
    encode: float clips [W, k, S, S, 3] in [0, 1] -> tokens [W, k, L, D].
    examples: videos in the TAP-Vid pickle layout at S x S ('video' uint8
      [T, S, S, 3], 'points' [N, T, 2] in [0, 1], 'occluded' [N, T]).
    num_frames: k, the window length.
    size: S.
    max_points: points per window (the first visible at both ends).

  Returns:
    (features float32 [M, k * D], displacements float32 [M, 2] px).
  """
  features, targets = [], []
  for video, points, kept in readout_motion_probe.visible_windows(
      examples, num_frames=num_frames, size=size, max_points=max_points):
    if not kept:
      continue
    clips = np.stack([video[s:s + num_frames] for s, _ in kept])
    tokens = jnp.asarray(encode(clips.astype(np.float32) / 255.0))
    for w, (start, keep) in enumerate(kept):
      last = start + num_frames - 1
      xy = points[keep, start]
      per_frame = []
      for frame in range(num_frames):  # (t, y, x) normalised, t = frame
        queries = np.stack([np.full(len(keep), frame / max(num_frames - 1, 1)),
                            xy[:, 1] / size, xy[:, 0] / size], -1)
        per_frame.append(np.asarray(readout_model.sample_query_tokens(
            tokens[w:w + 1], jnp.asarray(queries[None], jnp.float32))[0]))
      features.append(np.concatenate(per_frame, -1))
      targets.append(points[keep, last] - xy)
  if not features:
    raise ValueError('examples: no window has a point visible at both ends')
  return (np.concatenate(features).astype(np.float32),
          np.concatenate(targets).astype(np.float32))


def ridge_probe(train: tuple[np.ndarray, np.ndarray],
                test: tuple[np.ndarray, np.ndarray], *,
                strengths: Iterable[float] = RIDGE_STRENGTHS
                ) -> dict[str, Any]:
  """Ridge regression fitted on `train`, scored on `test`.

  Args:
    train, test: (features [M, F], displacements [M, 2]).
    strengths: ridge penalties (on the standardised features; the
      intercept is not penalised).

  Returns:
    {'zero_motion_rms_px': float, 'num_train', 'num_test': int,
     'fits': [{'strength', 'slope', 'rms_error_px', 'mean_gt_motion_px'}]}.
  """
  x_train, y_train = (np.asarray(a, np.float64) for a in train)
  x_test, y_test = (np.asarray(a, np.float64) for a in test)
  mean, std = x_train.mean(0), x_train.std(0) + 1e-6
  design = lambda x: np.concatenate(
      [(x - mean) / std, np.ones((len(x), 1))], 1)
  a_train, a_test = design(x_train), design(x_test)
  gram, rhs = a_train.T @ a_train, a_train.T @ y_train
  penalty = np.eye(len(gram))
  penalty[-1, -1] = 0.0  # the intercept
  fits = []
  for strength in strengths:
    weights = np.linalg.solve(gram + float(strength) * penalty, rhs)
    fit = gaussian_motion_probe.motion_fit(a_test @ weights, y_test)
    fits.append({'strength': float(strength), **fit})
  return {'zero_motion_rms_px': float(np.sqrt(np.mean(np.sum(y_test**2, -1)))),
          'num_train': len(y_train), 'num_test': len(y_test), 'fits': fits}


def make_encoder(encoder: str, pretrain_config: str = ''
                 ) -> tuple[Any, Encode]:
  """(pretraining config, jitted encode) of a checkpoint's encoder, or of a
  random encoder of `pretrain_config`'s architecture when `encoder` is ''."""
  if encoder:
    config, _, params = loading.load_model(encoder,
                                           pretrain_config=pretrain_config)
    enc_params = params['encoder']
  else:
    config, enc_params = loading.load_pretrain_config(pretrain_config), None
  m = config.model
  model = readout_model.TrackingModel(readout_predict.encoder_config(m))
  if enc_params is None:
    video = jnp.zeros((1, m.num_frames, m.image_size, m.image_size, 3))
    enc_params = jax.jit(lambda r: model.init(
        r, video, jnp.zeros((1, 1, 3)))['params']['encoder'])(
            jax.random.key(0))
  encode = jax.jit(lambda v: model.apply({'params': {'encoder': enc_params}},
                                         v, method='encode'))
  return config, lambda clips: np.asarray(encode(jnp.asarray(clips)))


def photo_data(size: int, family: str) -> Any:
  """The photo generator fields of the evaluator config at S x S."""
  data = config_files.load_config(EVAL_CONFIG)
  with data.unlocked():
    data.photo_resolution = size
    data.photo_family = family
  return data


FLAGS = flags.FLAGS


def main(argv):
  del argv  # cli.run rejects extra arguments
  if not FLAGS.encoder and not FLAGS.pretrain_config:
    raise cli.UsageError('--encoder: a checkpoint, or empty with '
                         '--pretrain_config for a random encoder')
  if FLAGS.encoder:
    cli.require_path('encoder', FLAGS.encoder,
                     'training workdir, checkpoint directory or .npz')
  for name in ('train_videos', 'num_videos', 'points'):
    if getattr(FLAGS, name) < 1:
      raise cli.UsageError(f'--{name}: expected >= 1, got '
                           f'{getattr(FLAGS, name)}')
  config, encode = make_encoder(FLAGS.encoder, FLAGS.pretrain_config)
  k, size = int(config.model.num_frames), int(config.model.image_size)
  data = photo_data(size, FLAGS.family)
  samples = {
      split: window_samples(
          encode, photo_sets.photo_eval_videos(data, split, num_videos=n),
          num_frames=k, size=size, max_points=FLAGS.points)
      for split, n in (('train', FLAGS.train_videos),
                       (FLAGS.split, FLAGS.num_videos))}
  result = ridge_probe(samples['train'], samples[FLAGS.split])
  print(f"encoder {FLAGS.encoder or 'random'}: {k}-frame windows at "
        f"{size}x{size}, {result['num_train']} train points "
        f"({FLAGS.train_videos} videos), {result['num_test']} "
        f"{FLAGS.split} points ({FLAGS.num_videos} videos, family "
        f"{FLAGS.family}); zero motion rms {result['zero_motion_rms_px']:.3f} "
        f'px')
  for fit in result['fits']:
    print(f"  ridge {fit['strength']:g}: rms error {fit['rms_error_px']:.3f} "
          f"px, slope {fit['slope']:.3f}")


if __name__ == '__main__':
  flags.DEFINE_string('encoder', None, 'pretraining workdir, checkpoint '
                      "directory or .npz; '' = a random encoder")
  flags.DEFINE_string('pretrain_config', '', "'path.py[:arg]' (an .npz "
                      'without a .json sidecar, or a random encoder)')
  flags.DEFINE_integer('train_videos', 32, "photo 'train' videos to fit on")
  flags.DEFINE_integer('num_videos', 16, 'held-out videos to score on')
  flags.DEFINE_enum('split', 'validation', ['validation', 'extra', 'test'],
                    'held-out photo split')
  flags.DEFINE_enum('family', 'rigid', list(photo_sets.FAMILIES),
                    'photo video family')
  flags.DEFINE_integer('points', 64, 'points per window')
  flags.mark_flag_as_required('encoder')
  cli.run(main)
