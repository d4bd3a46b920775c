"""What a checkpoint was trained on, and held-out videos that match it.

The user's first contact (`track_video`, the notebooks) loads the shipped
checkpoint and should say what it is and evaluate it on data like its
training data:

* `shipped_checkpoint()`: the path of the shipped `.npz`
  (`configs.common.SHIPPED_CHECKPOINT`, the one place that names it),
  resolved from the repository root, or '' when it is not there (e.g. a
  pip install without the repository).
* `describe_training(config)`: one line, e.g. "synthetic videos (procedural
  shapes, camera pan, texture scale 0.35) at 64x64, 2-frame windows, frame
  stride 3, 25000 steps".
* `held_out_video(config, index, ...)`: video `index` of the held-out split
  of the data the config trained on (synthetic eval seeds, or the photo
  validation split), in the TAP-Vid pickle layout.
"""
import os
from typing import Any

from configs import common
from vgmae_jax import config_files


def shipped_checkpoint() -> str:
  """Absolute path of the shipped checkpoint, or '' if it is absent."""
  path = os.path.join(config_files.REPO_ROOT, common.SHIPPED_CHECKPOINT)
  return path if os.path.isfile(path) else ''


def _data_phrase(data: Any) -> str:
  dataset = data['dataset']
  if dataset == 'synthetic':
    details = ['procedural shapes']
    if data['synthetic_camera_pan']:
      details.append('camera pan')
    scale = float(data.get('synthetic_texture_scale', 1.0))
    if scale != 1.0:
      details.append(f'texture scale {scale:g}')
    return (f"synthetic videos ({', '.join(details)}; "
            f"{data['synthetic_num_train']} train videos)")
  if dataset == 'photos':
    return (f"real-photo videos (photo_scenes; {data['photo_num_train']} "
            f"train videos of {data['photo_resolution']}x"
            f"{data['photo_resolution']})")
  if dataset == 'video_files':
    return f"video files ({data['video_glob']})"
  if dataset == 'clip_shards':
    return f"pre-decoded video shards ({data['clip_shards_dir']})"
  return f'{dataset} videos'


def describe_training(config: Any) -> str:
  """One line: training data, model resolution, window, stride, steps.

  Args:
    config: a pretraining config (ConfigDict or the nested dict of a
      checkpoint's `.json` sidecar).
  """
  model, data = config['model'], config['data']
  size = int(model['image_size'])
  parts = [f'{_data_phrase(data)} at {size}x{size}',
           f"{int(model['num_frames'])}-frame windows"]
  stride = int(data.get('frame_stride', 1))
  if stride != 1:
    parts.append(f'frame stride {stride}')
  parts.append(f"{int(config['total_steps'])} steps")
  return ', '.join(parts)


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
    pan = bool(data.get('synthetic_camera_pan', False))
    scale = float(data.get('synthetic_texture_scale', 1.0))
  return synthetic.generate_video(
      synthetic.split_seed('eval', index), camera_pan=pan,
      texture_scale=scale, **sizes)

