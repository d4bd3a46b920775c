"""Shared config helpers.

The config argument follows big_vision: `--config=configs/pretrain.py:tiny` or
`--config=configs/pretrain.py:variant=base,runlocal`. A bare word without `=`
is taken as the value of the first key (the variant).
"""
import ast
import dataclasses
from typing import Any, Mapping

import ml_collections

# The shipped checkpoint (+ its .json config), relative to the repository
# root: the one place that names it (the notebooks and track_video read it).
# The model that tracks real imagery best (docs/checkpoints.md): the
# synthetic checkpoint below fine-tuned on real-photo videos with the warping
# loss (PHOTOS_64_CHECKPOINT), continued at 128 x 128 with 256 Gaussians for
# 6000 steps (PHOTOS_128_6K_CHECKPOINT), 6000 more (PHOTOS_128_12K_CHECKPOINT)
# and 12000 more on harder videos (PHOTOS_128_18K_CHECKPOINT, 6000 more).
SHIPPED_CHECKPOINT = 'pretrained/tiny_photos_flow_128_24k.npz'
# That fine-tune at 64 x 64 with 64 Gaussians (configs/pretrain.py:
# tiny_photos_flow), the start of the shipped one.
PHOTOS_64_CHECKPOINT = 'pretrained/tiny_photos_flow.npz'
# Its 128 x 128 continuation as one 6000-step run (configs/pretrain.py:
# tiny_photos_flow_128_6k), the start of tiny_photos_flow_128_12k.
PHOTOS_128_6K_CHECKPOINT = 'pretrained/tiny_photos_flow_128_6k.npz'
# That run continued 6000 steps (configs/pretrain.py:
# tiny_photos_flow_128_12k), the start of tiny_photos_flow_128_18k.
PHOTOS_128_12K_CHECKPOINT = 'pretrained/tiny_photos_flow_128_12k.npz'
# That run continued 6000 steps on harder videos (configs/pretrain.py:
# tiny_photos_flow_128_18k), the start of tiny_photos_flow_128_24k.
PHOTOS_128_18K_CHECKPOINT = 'pretrained/tiny_photos_flow_128_18k.npz'
# The model of the demo's synthetic scenes (configs/pretrain.py:tiny): 2-frame
# windows, 25k steps. The demo scores it beside every run
# (track_eval.pretrained_checkpoint) and configs/paper_tables.py:shipped reads
# out its encoder (the Tables 1-2 figures of docs/readout.md).
SYNTHETIC_CHECKPOINT = 'pretrained/tiny_2frame.npz'


def parse_arg(arg, lazy=False, **spec):
  """Parses `"a,b=1,c=x"` into a ConfigDict with defaults from `spec`.

  Args:
    arg: the string after the colon of `--config=path.py:arg` (or None).
    lazy: if True, unknown keys are kept; otherwise they raise ValueError.
    **spec: the known keys and their default values (the type is kept).

  Returns:
    A ConfigDict with one entry per key of `spec`.
  """
  result = ml_collections.ConfigDict(dict(spec))
  if not arg:
    return result
  first_key = next(iter(spec)) if spec else None
  for token in arg.split(','):
    token = token.strip()
    if not token:
      continue
    if '=' in token:
      key, value = token.split('=', 1)
    elif first_key is not None and isinstance(spec[first_key], str) and (
        token not in spec or not isinstance(spec[token], bool)):
      key, value = first_key, token
    else:
      key, value = token, 'True'
    if key not in spec and not lazy:
      raise ValueError(
          f'config argument: unknown key {key!r} in {arg!r}; known keys are '
          f'{sorted(spec)}')
    default = spec.get(key)
    if isinstance(default, bool):
      value = value.lower() in ('1', 'true', 'yes')
    elif isinstance(default, (int, float)) and not isinstance(default, bool):
      value = type(default)(ast.literal_eval(value))
    result[key] = value
  return result


@dataclasses.dataclass(frozen=True)
class Recipe:
  """A named config: a variant (and scene) plus the fields it changes.

  `get_config('<name>')` of the config file holding it builds the variant
  with `scene`, then sets `changes` ({'dotted.field': value}); other options
  of the argument (e.g. runlocal) apply as usual.
  """
  variant: str
  scene: str = 'shapes'
  changes: Mapping[str, Any] = dataclasses.field(default_factory=dict)


def recipe_for(arg: ml_collections.ConfigDict,
               recipes: Mapping[str, Recipe]) -> Recipe | None:
  """The recipe `arg.variant` names (then `arg` is set to its variant and
  scene), or None for a plain variant.

  Raises:
    ValueError: a recipe together with a scene of the argument.
  """
  if arg.variant not in recipes:
    return None
  recipe = recipes[arg.variant]
  if arg.scene not in ('shapes', recipe.scene):
    raise ValueError(f'config argument: recipe {arg.variant!r} sets scene='
                     f'{recipe.scene!r}; got scene={arg.scene!r}')
  arg.variant, arg.scene = recipe.variant, recipe.scene
  return recipe


def apply_changes(config: ml_collections.ConfigDict,
                  changes: Mapping[str, Any]) -> None:
  """Sets each 'dotted.field' of `changes` in `config` (in place).

  Raises:
    KeyError: a field the config does not have (naming it).
  """
  for path, value in changes.items():
    *parents, name = path.split('.')
    section = config
    for parent in parents:
      section = section[parent]
    if name not in section:
      raise KeyError(f'recipe change {path!r}: no such config field')
    section[name] = value


def add_photo_fields(data, *, split_sizes=True, **overrides):
  """Adds the real-photo video fields (`vgmae_jax.data.photo_sets`) to `data`.

  One definition for every config that can read dataset 'photos'. The
  videos are those of family `photo_family` (`photo_sets.FAMILIES`:
  'rigid' (default: the original generator, unchanged), 'fast',
  'occluders', 'lighting', 'nonrigid', 'blur_noise', 'hard' = fast +
  occluders + lighting + nonrigid; docs/photo_data.md); every generator
  field below defaults to None, the family's value (for 'rigid' the
  generator's default, given in brackets), and a value replaces it. Pass
  overrides as `resolution=128`.

  Args:
    data: the config section to extend (a ConfigDict, unlocked).
    split_sizes: also add photo_num_train / photo_num_eval (training
      configs); evaluators pick their videos by num_videos and a split.
    **overrides: field values by name without the 'photo_' prefix.
  """
  sizes = dict(
      num_train=256,          # train-split videos
      num_eval=16)            # validation-split videos (held-out clips)
  fields = dict(
      resolution=64,          # videos are generated at this size (square)
      num_frames=24,          # frames per video
      num_points=256,         # tracks per video
      **(sizes if split_sizes else {}),
      family='rigid')         # photo_sets.FAMILIES key
  unset = ml_collections.config_dict.placeholder
  generator = dict(
      max_pan=unset(float),      # camera, view widths / frame (0.03)
      min_pan=unset(float),      # its minimum (0)
      max_zoom=unset(float),     # |d log zoom / d frame| (0.01)
      max_rotation=unset(float),  # camera rad / frame, sprites 3x (0.01)
      max_sprite_speed=unset(float),  # width units / frame (0.04)
      min_sprite_speed=unset(float),  # its minimum (0)
      num_sprites=unset(tuple),  # (min, max) sprites ((1, 3))
      enter_leave=unset(float),  # P(a sprite crosses a frame edge) (0)
      lighting=unset(float),     # log gain amplitude over time (0)
      local_light=unset(float),  # moving light / shadow amplitude (0)
      nonrigid=unset(float),     # sprite deformation, sprite radii (0)
      brightness=unset(float),   # smooth global log-gain amplitude (0)
      blur=unset(float),         # Gaussian blur sigma, width units (0)
      noise=unset(float),        # pixel noise std (0)
      pool=unset(str),           # photos 'original' | 'all' ('original')
      min_view=unset(float),     # view / photo size, uniform: the photo's
      max_view=unset(float))     # per-video scale ((0.3, 0.6))
  fields.update(generator)
  unknown = set(overrides) - set(fields)
  if unknown:
    raise ValueError(f'add_photo_fields: unknown fields {sorted(unknown)}; '
                     f'known: {sorted(fields)}')
  fields.update(overrides)
  for name, value in fields.items():
    data[f'photo_{name}'] = value
