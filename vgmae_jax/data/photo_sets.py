"""The real-photo video sets every consumer reads (no TensorFlow here).

One place maps a config to `photo_scenes.generate_video` arguments, so the
pretraining pipeline, its held-out clips, the readout's track batches, the
trainer's tracking hook and the evaluator all see the same videos:

* `FAMILIES`: named families of videos, each a small dict of generator
  arguments ('rigid' = the generator's defaults); `family_kwargs(family,
  **overrides)` resolves one into every generator argument.
* `generator_kwargs(data)`: a config's `photo_family` and `photo_*` fields
  -> generator keyword arguments (resolution, frames, points, and the
  family's motion, occluder, lighting, deformation and photometric
  arguments, each replaced by its `photo_*` field where that is not None).
* `load_photo_arrays(split, num_videos, ...)`: a whole split in memory
  (cached, read-only), generated directly or read from the tfds builder
  (`photo_builder`, only when a data_dir is given).
* `photo_eval_videos(data, split, num_videos=...)`: held-out videos in the
  TAP-Vid pickle layout with a 'video_name', for the evaluators.
* `video_background(video_name)`: the background photo of one of those
  videos, from its 'video_name' (to split a comparison by photo).
* `check_held_out(split, trained_data, what)`: refuses split 'extra' for a
  model trained on pool 'all'.

Splits: 'train', 'validation' (model selection; the pretraining
pipeline's held-out clips), 'test' (reporting) and, for models trained on
pool 'original', 'extra' (a second selection split on two more photos,
`photo_scenes.EXTRA_SPLIT`). The photo pools of the splits are disjoint
(`photo_scenes.PHOTO_SPLITS`) and so are their seeds; video i of a split is
`photo_scenes.generate_video(photo_scenes.split_seed(split, i), ...)`.

Config fields (`configs/common.add_photo_fields`: under `data` in
`configs/pretrain.py` and `configs/readout.py`, in `configs/eval_tapvid.py`
and the readout's `eval` without the split sizes):
  photo_resolution, photo_num_frames, photo_num_points   video sizes
  photo_num_train, photo_num_eval                          split sizes
  photo_family                                             FAMILIES key
  photo_<name> for the other names of
  `photo_scenes.GENERATOR_FIELDS` (max_pan, ..., max_view) generator
                                  arguments; None = the family's value
"""
from __future__ import annotations

import functools
import inspect
import re
from typing import Any, Iterator

import numpy as np

from vgmae_jax.data import photo_scenes

SPLITS = ('train', 'validation', 'test')
# How many photo eval videos a config's `num_videos = -1` ("all") means.
PHOTO_EVAL_ALL = 16

# Named families of videos: generator arguments that differ from the
# defaults ('rigid' = the defaults). At 256 x 256 one width unit per frame
# is 256 px per frame; camera speeds are view widths per frame.
_FAST = dict(min_pan=0.02, max_pan=0.032, min_sprite_speed=0.02,
             max_sprite_speed=0.035)
_OCCLUDERS = dict(num_sprites=(3, 6), enter_leave=0.75,
                  min_sprite_speed=0.015)
_LIGHTING = dict(lighting=0.4, local_light=0.3)
_NONRIGID = dict(nonrigid=0.12)
FAMILIES: dict[str, dict[str, Any]] = {
    'rigid': {},
    'fast': _FAST,
    'occluders': _OCCLUDERS,
    'lighting': _LIGHTING,
    'nonrigid': _NONRIGID,
    'blur_noise': dict(blur=0.008, noise=0.03),
    # fast's sprite speeds replace occluders' minimum.
    'hard': {**_OCCLUDERS, **_FAST, **_LIGHTING, **_NONRIGID},
}


def family_kwargs(family: str, **overrides: Any) -> dict[str, Any]:
  """Every `generate_video` argument in GENERATOR_FIELDS but the sizes.

  Args:
    family: a key of FAMILIES.
    **overrides: values that replace the family's (None: the family's).

  Returns:
    {name: value}: the generator's defaults, then the family's values, then
    the overrides, each cast to the default's type.

  Raises:
    ValueError: unknown family or argument name.
  """
  if family not in FAMILIES:
    raise ValueError(f'photo family: expected one of {sorted(FAMILIES)}, '
                     f'got {family!r}')
  names = [n for n in photo_scenes.GENERATOR_FIELDS
           if n not in photo_scenes.SIZE_FIELDS]
  unknown = sorted(set(overrides) - set(names))
  if unknown:
    raise ValueError(f'photo generator arguments: expected names in {names}'
                     f', got {unknown}')
  defaults = inspect.signature(photo_scenes.generate_video).parameters
  out = {}
  for name in names:
    value = overrides.get(name)
    if value is None:
      value = FAMILIES[family].get(name, defaults[name].default)
    default = defaults[name].default
    if isinstance(default, tuple):
      out[name] = tuple(int(v) for v in value)
    else:
      out[name] = type(default)(value)
  return out


def generator_kwargs(data: Any) -> dict[str, Any]:
  """A config section's `photo_*` fields -> `generate_video` kwargs.

  Args:
    data: a ConfigDict (or mapping) holding photo_family and photo_<name>
      for every name in `photo_scenes.GENERATOR_FIELDS` (None: the
      family's value; older configs are read in these fields by
      `evals.loading.read_stored_config`).

  Returns:
    {'resolution': int, 'num_frames': int, 'num_points': int, 'max_pan':
     float, ..., 'pool': str, ...}: every name of GENERATOR_FIELDS.
  """
  sizes = {name: int(data[f'photo_{name}'])
           for name in photo_scenes.SIZE_FIELDS}
  overrides = {name: data[f'photo_{name}']
               for name in photo_scenes.GENERATOR_FIELDS
               if name not in photo_scenes.SIZE_FIELDS}
  return {**sizes,
          **family_kwargs(data['photo_family'], **overrides)}


def split_size(data: Any, split: str) -> int:
  """photo_num_train for 'train', photo_num_eval for 'validation'."""
  split = photo_scenes.check_split(split)
  if split in ('test', photo_scenes.EXTRA_SPLIT):
    raise ValueError(f'split: training configs hold no {split!r} size; its '
                     'videos are held out (photo_eval_videos)')
  return int(data['photo_num_train'] if split == 'train' else
             data['photo_num_eval'])


@functools.lru_cache(maxsize=4)
def _cached_arrays(split, num_videos, data_dir, with_tracks, process_index,
                   counts, items):
  kwargs = dict(items)
  keys = ('video', 'points', 'occluded') if with_tracks else ('video',)
  if data_dir:
    from vgmae_jax.data import photo_builder  # pylint: disable=g-import-not-at-top
    examples = photo_builder.read_split(
        data_dir, split, num_videos, counts=counts or (
            (num_videos, 0, 0) if split == 'train' else
            (1, num_videos, 0) if split == 'validation' else
            (1, 0, num_videos)), process_index=process_index, **kwargs)
  else:
    examples = list(photo_scenes.generate_split(split, num_videos, **kwargs))
  out = {k: np.stack([ex[k] for ex in examples]) for k in keys}
  for v in out.values():
    v.setflags(write=False)  # shared through the cache
  return out


def load_photo_arrays(split: str, num_videos: int, *,
                      data_dir: str | None = None, with_tracks: bool = False,
                      process_index: int | None = None,
                      counts: tuple[int, int, int] | None = None,
                      **kwargs: Any) -> dict[str, np.ndarray]:
  """Videos 0..num_videos-1 of a split in memory (cached, read-only).

  Args:
    split: 'train', 'validation' or 'test'.
    num_videos: >= 1.
    data_dir: a tfds data_dir to build / read the split from
      (`photo_builder`); None or '' generates in memory (identical arrays).
    with_tracks: also return 'points' and 'occluded'.
    process_index: see `photo_builder.prepare_photos` (data_dir only).
    counts: (num_train, num_validation, num_test) of the tfds build
      (data_dir only; default: just this split's num_videos).
    **kwargs: `generate_video` keyword arguments (`generator_kwargs`).

  Returns:
    {'video': uint8 [V, T, R, R, 3]} (+ 'points' float32 [V, N, T, 2] (x, y)
    in [0, 1], 'occluded' bool [V, N, T] with `with_tracks`).
  """
  split = photo_scenes.check_split(split)
  if int(num_videos) < 1:
    raise ValueError(f'num_videos: expected >= 1, got {num_videos}')
  return _cached_arrays(split, int(num_videos), data_dir or '',
                        bool(with_tracks), process_index,
                        tuple(counts) if counts else None,
                        tuple(sorted(kwargs.items())))


def load_config_arrays(data: Any, split: str, *, data_dir: str | None = None,
                       with_tracks: bool = False,
                       process_index: int | None = None
                       ) -> dict[str, np.ndarray]:
  """`load_photo_arrays` for a config section (sizes from its fields)."""
  return load_photo_arrays(
      split, split_size(data, split), data_dir=data_dir,
      with_tracks=with_tracks, process_index=process_index,
      counts=(split_size(data, 'train'), split_size(data, 'validation'), 0),
      **generator_kwargs(data))


@functools.lru_cache(maxsize=4)
def _resized(split, image_size, data_dir, process_index, fields):
  from vgmae_jax.data import transforms  # pylint: disable=g-import-not-at-top
  videos = load_config_arrays(dict(fields), split, data_dir=data_dir,
                              process_index=process_index)['video']
  if videos.shape[2:4] != (image_size, image_size):
    videos = np.stack([transforms.resize(v, image_size) for v in videos])
    videos.setflags(write=False)
  return videos


def training_videos(data: Any, split: str, image_size: int, *,
                    data_dir: str | None = None,
                    process_index: int | None = None) -> np.ndarray:
  """uint8 [V, T, S, S, 3]: a config's split resized to S once (cached).

  Args:
    data: the config section with the photo_* fields (`config.data`).
    split: 'train' or 'validation' (held-out clips).
    image_size: S, the model's input size.
    data_dir, process_index: as `load_photo_arrays`.
  """
  fields = tuple(sorted(  # hashable: a list (from a .json) as a tuple
      (k, tuple(v) if isinstance(v, list) else v)
      for k, v in dict(data).items() if k.startswith('photo_')))
  return _resized(photo_scenes.check_split(split), int(image_size),
                  data_dir or '', process_index, fields)


def photo_eval_videos(data: Any, split: str = 'validation', *,
                      num_videos: int = -1, first_video: int = 0,
                      **overrides: Any) -> Iterator[dict[str, Any]]:
  """Held-out photo videos first_video .. first_video + num_videos - 1.

  The one definition of "the photo eval set" for every evaluation path (the
  trainer's tracking hook, `vgmae_jax.evals.evaluator`, the readout scoring,
  `checkpoint_info.held_out_video`).

  Args:
    data: a config section holding the photo_* generator fields
      (`configs/common.add_photo_fields`; `config.data` of a training
      config, the evaluator config itself).
    split: 'validation' (model selection), 'extra' (more selection
      photos, pool 'original' only) or 'test' (reporting); 'train' is
      accepted for diagnostics.
    num_videos: how many (-1 = `PHOTO_EVAL_ALL`).
    first_video: index of the first video in the split.
    **overrides: `generate_video` keyword arguments that replace the
      config's (e.g. resolution=256, the scoring resolution).

  Yields:
    {'video': uint8 [T, R, R, 3], 'points': float32 [N, T, 2] (x, y) in
     [0, 1], 'occluded': bool [N, T], 'video_name': 'photos_<split>/<i>'
     (family 'rigid'), 'photos_<split>_<family>/<i>' otherwise};
    feed them to `tapvid_datasets.create_synthetic_dataset`.
  """
  split = photo_scenes.check_split(split)
  if int(first_video) < 0:
    raise ValueError(f'first_video: expected >= 0, got {first_video}')
  num = PHOTO_EVAL_ALL if num_videos < 0 else int(num_videos)
  kwargs = {**generator_kwargs(data), **overrides}
  videos = photo_scenes.generate_split(split, num, start=int(first_video),
                                       **kwargs)
  family = data['photo_family']
  prefix = f'photos_{split}' + ('' if family == 'rigid' else f'_{family}')
  for i, video in enumerate(videos, start=int(first_video)):
    yield dict(video, video_name=f'{prefix}/{i}')


def check_held_out(split: str, trained_data: Any, what: str) -> None:
  """Refuses to score a model on photos it was trained on.

  Only split 'extra' can be: its photos are training photos of pool 'all'.

  Args:
    split: the evaluation split.
    trained_data: the model's training `config.data` (None = unknown).
    what: names the model in the error (e.g. '--config.checkpoint').

  Raises:
    ValueError: split 'extra' for a model trained on photo pool 'all'.
  """
  if split != photo_scenes.EXTRA_SPLIT or trained_data is None:
    return
  data = dict(trained_data)
  if data.get('dataset') == 'photos' and data.get('photo_pool') == 'all':
    raise ValueError(
        f"split {split!r}: {what} was trained on photo pool 'all', whose "
        f'training photos include {photo_scenes.EXTRA_SPLIT_PHOTOS}; expected '
        "a model trained on pool 'original' (or score it on 'validation')")


_EVAL_NAME = re.compile(
    r'photos_(validation|test|extra)(?:_([a-z_]+))?/(\d+)')


@functools.lru_cache(maxsize=None)
def video_background(video_name: str) -> str | None:
  """The background photo of a held-out video named by `photo_eval_videos`.

  Args:
    video_name: 'photos_<split>/<i>' or 'photos_<split>_<family>/<i>',
      split 'validation', 'test' or 'extra'.

  Returns:
    The photo's name (one of `photo_scenes.pool_photos(split)`'s), or None
    for any other name (another dataset; a 'train' video, whose background
    depends on the photo pool). The background is the scene's first draw:
    no generator argument but the seed and the split changes it, and these
    splits' backgrounds are the same in every pool that has them.
  """
  match = _EVAL_NAME.fullmatch(str(video_name))
  if not match or (match.group(2) or 'rigid') not in FAMILIES:
    return None
  split, index = match.group(1), int(match.group(3))
  video = photo_scenes.generate_video(
      photo_scenes.split_seed(split, index), split=split, num_frames=2,
      resolution=8, num_points=1, return_aux=True)
  return video['aux']['scene']['background']
