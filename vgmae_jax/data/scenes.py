"""The built-in video generators with exact tracks, selected by name.

  'shapes'  flat-colour / procedural-texture shapes (`data.synthetic`); the
            camera_pan and texture_scale options apply.
  'photos'  real photographs under a moving camera with moving sprites
            (`data.photo_scenes`); split 'eval' is its validation split and
            'test' its test split, each with its own photos.

Both return the same TAP-Vid layout, {'video': uint8 [T, H, W, 3], 'points':
float32 [N, T, 2] (x / W, y / H), 'occluded': bool [N, T]}, so every consumer
(tfds builder, in-memory training split, evaluator, readout track pipeline,
the trainer's tracking hook) takes either by `scene`. Imports no TensorFlow.
"""
from typing import Any, Iterator

SCENES = ('shapes', 'photos')


def check_scene(scene: str) -> str:
  if scene not in SCENES:
    raise ValueError(f'synthetic_scene: expected one of {SCENES}, got '
                     f'{scene!r}')
  return scene


def generate_split(scene: str, split: str, num_videos: int, *,
                   start: int = 0, num_frames: int = 24,
                   resolution: int = 64, num_points: int = 256,
                   camera_pan: bool = False, texture_scale: float = 1.0
                   ) -> Iterator[dict[str, Any]]:
  """Videos start .. start + num_videos - 1 of `split` of generator `scene`.

  Args:
    scene: 'shapes' | 'photos'.
    split: 'train' | 'eval' | 'test' ('shapes': 'test' = 'eval').
    num_videos, start: which videos.
    num_frames, resolution, num_points: sampling of each video.
    camera_pan, texture_scale: 'shapes' options (ignored by 'photos', whose
      camera always moves).
  """
  check_scene(scene)
  if scene == 'photos':
    # pylint: disable-next=g-import-not-at-top
    from vgmae_jax.data import photo_scenes
    return photo_scenes.generate_split(
        split, num_videos, start=start, num_frames=num_frames,
        resolution=resolution, num_points=num_points)
  # pylint: disable-next=g-import-not-at-top
  from vgmae_jax.data import synthetic
  return synthetic.generate_split(
      split, num_videos, start=start, num_frames=num_frames,
      resolution=resolution, num_points=num_points, camera_pan=camera_pan,
      texture_scale=texture_scale)
