"""What a checkpoint was trained on, and held-out videos that match it.

The user's first contact (`track_video`, the notebooks) loads the shipped
checkpoint and should say what it is and evaluate it on data like its
training data:

* `shipped_checkpoint()`: the path of the shipped `.npz`
  (`configs.common.SHIPPED_CHECKPOINT`, the one place that names it),
  resolved from the repository root, or '' when it is not there (e.g. a
  pip install without the repository).
* `describe_training(config)`: one line, e.g. "real-photo videos
  (photo_scenes; 768 train videos of 64x64) at 64x64, 2-frame windows, 3000
  steps, continued from tiny_2frame.npz, warping loss x 0.5"; a family
  other than 'rigid' and generator arguments set in place of the family's
  are named, e.g. "...of 128x128, enter_leave=0.5 lighting=0.2)" (for weights
  converted by `tools.convert_authors`: which file and weights).
* `default_beta(config)`: the zero-shot tracker's anchor blend that matches
  the checkpoint's training data (0 for real-photo models, chosen on
  validation photos, docs/log/2026-12-24_real_photos.md; the paper's 0.3
  otherwise).
* `held_out_video(config, index, ...)`: video `index` of the held-out split
  of the data the config trained on (synthetic eval seeds, or the photo
  validation split), in the TAP-Vid pickle layout.
"""
import os
from typing import Any

from configs import common
from vgmae_jax import config_files
from vgmae_jax.data import photo_scenes
from vgmae_jax.tracking import zero_shot


def shipped_checkpoint() -> str:
  """Absolute path of the shipped checkpoint, or '' if it is absent."""
  path = os.path.join(config_files.REPO_ROOT, common.SHIPPED_CHECKPOINT)
  return path if os.path.isfile(path) else ''


def _value(value: Any) -> str:
  if isinstance(value, (list, tuple)):  # a .json stores a tuple as a list
    return '-'.join(str(v) for v in value)
  return f'{value:g}' if isinstance(value, float) else str(value)


def _data_phrase(data: Any) -> str:
  dataset = data['dataset']
  if dataset == 'synthetic':
    details = ['procedural shapes']
    if data['synthetic_camera_pan']:
      details.append('camera pan')
    scale = float(data['synthetic_texture_scale'])
    if scale != 1.0:
      details.append(f'texture scale {scale:g}')
    return (f"synthetic videos ({', '.join(details)}; "
            f"{data['synthetic_num_train']} train videos)")
  if dataset == 'photos':
    details = [f"{data['photo_num_train']} train videos of "
               f"{data['photo_resolution']}x{data['photo_resolution']}"]
    family = data.get('photo_family', 'rigid')  # older configs: 'rigid'
    if family != 'rigid':
      details.append(f'family {family}')
    # Generator arguments set in place of the family's (None = the family's).
    changed = [f'{name}={_value(data[f"photo_{name}"])}'
               for name in photo_scenes.GENERATOR_FIELDS
               if name not in photo_scenes.SIZE_FIELDS
               and data.get(f'photo_{name}') is not None]
    if changed:
      details.append(' '.join(changed))
    return f"real-photo videos (photo_scenes; {', '.join(details)})"
  if dataset == 'video_files':
    return f"video files ({data['video_glob']})"
  if dataset == 'clip_shards':
    return f"pre-decoded video shards ({data['clip_shards_dir']})"
  return f'{dataset} videos'


def describe_training(config: Any) -> str:
  """One line: training data, model resolution, window, stride, steps.

  Args:
    config: a pretraining config (a checkpoint's, as
      `loading.read_stored_config` reads it).
  """
  model, data = config['model'], config['data']
  size = int(model['image_size'])
  source = config['source_weights']  # converted weights (tools.convert_authors)
  if source:
    return ("the Video-GMAE authors' pretraining data (unlabeled Kinetics, "
            'Kubric and DAVIS videos, paper section 3; their released '
            f"weights: {source}) at {size}x{size}, "
            f"{int(model['num_frames'])}-frame windows")
  parts = [f'{_data_phrase(data)} at {size}x{size}',
           f"{int(model['num_frames'])}-frame windows"]
  stride = int(data['frame_stride'])
  if stride != 1:
    parts.append(f'frame stride {stride}')
  parts.append(f"{int(config['total_steps'])} steps")
  if config['init_from']:
    parts.append(f"continued from {os.path.basename(config['init_from'])}")
  flow_weight = float(model['flow_loss_weight'])
  if flow_weight:
    parts.append(f'warping loss x {flow_weight:g}')
  return ', '.join(parts)


def default_beta(config: Any) -> float:
  """The anchor blend for tracking with a model trained on `config`'s data.

  On real-photo videos the paper's beta = 0.3 pulls every point towards its
  anchors' surface and costs accuracy at this model size; beta = 0 (flow
  advection only) was chosen on the photo validation split
  (docs/log/2026-12-24_real_photos.md, "Where the tracking error comes
  from"). Other training data keep the paper's value (`zero_shot.BETA`).

  Args:
    config: a pretraining config (as `loading.read_stored_config` reads it).
  """
  return 0.0 if config['data']['dataset'] == 'photos' else zero_shot.BETA


def held_out_video(config: Any, index: int = 0, *, num_frames: int = 24,
                   resolution: int = 64,
                   num_points: int = 256) -> dict[str, Any]:
  """Held-out video `index` like the config's training data.

  'synthetic': eval-split seed `index` with the config's camera pan and
  texture scale; 'photos': photo validation video `index` with the config's
  generator ranges; other datasets fall back to the default synthetic scenes.

  Returns:
    {'video': uint8 [T, R, R, 3], 'points': float32 [N, T, 2] (x, y) in
     [0, 1], 'occluded': bool [N, T]} with T = num_frames, R = resolution.
  """
  data = config['data']
  sizes = dict(num_frames=int(num_frames), resolution=int(resolution),
               num_points=int(num_points))
  if data['dataset'] == 'photos':
    from vgmae_jax.data import photo_sets  # pylint: disable=g-import-not-at-top
    return next(photo_sets.photo_eval_videos(
        data, 'validation', num_videos=1, first_video=index, **sizes))
  from vgmae_jax.data import synthetic  # pylint: disable=g-import-not-at-top
  pan, scale = False, 1.0
  if data['dataset'] == 'synthetic':
    pan = bool(data['synthetic_camera_pan'])
    scale = float(data['synthetic_texture_scale'])
  return synthetic.generate_video(
      synthetic.split_seed('eval', index), camera_pan=pan,
      texture_scale=scale, **sizes)

