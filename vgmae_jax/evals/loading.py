"""Loading a pretrained model for evaluation, without the trainer.

`load_model(checkpoint)` -> (pretraining config, model, params) from a
checkpoint directory, a training workdir or a released `.npz` (+ its `.json`
config): params are restored into an abstract target built from the model
alone (no optimiser state, no `train.trainer` import). Stored configs are
read in today's fields (`read_stored_config`, `read_stored_readout_config`):
this is the one place where a config written before a field existed gets
the value it was trained with (`NEW_MODEL_FIELDS`, `NEW_READOUT_FIELDS`).
Imports no TensorFlow.
"""
import json
import os
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import ml_collections

from vgmae_jax import config_files
from vgmae_jax import models
from vgmae_jax.data import photo_scenes
from vgmae_jax.data import photo_sets
from vgmae_jax.train import checkpoint_digests
from vgmae_jax.train import checkpointing
from vgmae_jax.train import sharding


def load_pretrain_config(spec: str) -> ml_collections.ConfigDict:
  """'configs/pretrain.py:tiny' -> that file's get_config('tiny').

  Raises:
    FileNotFoundError: no such file (`config_files.resolve`).
  """
  return config_files.load_config(spec)


def read_sidecar(npz_path: str) -> dict[str, Any]:
  """The `.json` config next to a release `.npz` (as stored, without the
  `.npz`'s digest kept beside it: `checkpoint_digests.split_release_json`).

  Raises:
    FileNotFoundError: no such .npz or no sidecar.
  """
  if not os.path.isfile(npz_path):
    raise FileNotFoundError(f'checkpoint .npz not found: {npz_path!r}')
  sidecar = npz_path[:-4] + '.json'
  if not os.path.isfile(sidecar):
    raise FileNotFoundError(f'checkpoint {npz_path!r}: its config {sidecar!r} '
                            'is missing')
  with open(sidecar) as f:
    return checkpoint_digests.split_release_json(json.load(f))[0]


# ------------------------------------------------ stored configs, upgraded
# The files holding every field's default (`defaults()`), loaded by path.
PRETRAIN_CONFIG_FILE = 'configs/pretrain.py'
READOUT_CONFIG_FILE = 'configs/readout.py'
# Fields regrouped since checkpoints were stored: the decoder priors, once
# flat under `model`, are `model.priors.*` (configs/pretrain.py).
PRIOR_FIELDS = ('mean_init', 'zero_init_delta', 'head_init_scale',
                'decoder_pos_embed', 'decoder_locality', 'query_from_patches',
                'color_init', 'color_init_sigma')
MOVED_FIELDS = {f'model.{name}': f'model.priors.{name}'
                for name in PRIOR_FIELDS}
# Fields deleted since (options no recipe used), with the one value this
# code reproduces; a stored config holding another value is refused. None:
# a training-only field, dropped whatever it holds.
DELETED_FIELDS = {
    'model.head_centering': False, 'model.query_init': 'uniform',
    'model.mean_init_extent': 1.0, 'model.scale_min': 0.0,
    'model.background': 'white', 'data.random_flip': None,
    'end_lr_ratio': None}


def read_stored_config(stored: Mapping[str, Any]
                       ) -> ml_collections.ConfigDict:
  """A checkpoint's stored pretraining config, in today's fields.

  The one place where a config written by older code is read: fields
  moved since (`MOVED_FIELDS`) are moved, deleted ones (`DELETED_FIELDS`)
  checked and dropped, the photo fields read as today's
  (`_upgrade_photo_fields`), and every field the config predates takes its
  default (`configs/pretrain.py:defaults`; each option's default is the
  behaviour from before it existed).

  Raises:
    ValueError: a deleted field with a value this code cannot reproduce, a
      field this code does not know, or a data.synthetic_scene other than
      'shapes' / 'photos'.
  """
  defaults = config_files.load_module(PRETRAIN_CONFIG_FILE).defaults()
  return _upgrade(stored, defaults, 'stored config')


def read_stored_readout_config(stored: Mapping[str, Any]
                               ) -> ml_collections.ConfigDict:
  """A stored readout config (configs/readout.py), in today's fields (as
  `read_stored_config`; defaults from `configs/readout.py:defaults`)."""
  defaults = config_files.load_module(READOUT_CONFIG_FILE).defaults()
  return _upgrade(stored, defaults, 'stored readout config')


def _upgrade(stored: Mapping[str, Any], config: ml_collections.ConfigDict,
             what: str) -> ml_collections.ConfigDict:
  """`stored` (a nested dict) written over `config` (the defaults); a
  release sidecar's `.npz` digest is not a config field and is left out."""
  fields = _flatten(checkpoint_digests.split_release_json(stored)[0])
  for old, new in MOVED_FIELDS.items():
    if old in fields:
      fields[new] = fields.pop(old)
  for name, value in DELETED_FIELDS.items():
    if name in fields and value is not None and fields[name] != value:
      raise ValueError(f'{what}: {name}={fields[name]!r}; this code only '
                       f'reproduces {name}={value!r} (the option is gone)')
    fields.pop(name, None)
  for section in ('data', 'eval'):
    if section in config:
      _upgrade_photo_fields(fields, section + '.')
  defaults = _flatten(config.to_dict())
  unknown = sorted(set(fields) - set(defaults))
  if unknown:
    raise ValueError(f'{what}: fields this code does not know: {unknown}')
  with config.unlocked():
    for name, value in fields.items():
      if isinstance(value, list):  # JSON has no tuples
        value = tuple(value)
      *parents, leaf = name.split('.')
      section = config
      for parent in parents:
        section = section[parent]
      section[leaf] = value
  return config


def _flatten(tree: Mapping[str, Any], prefix: str = '') -> dict[str, Any]:
  """{'a': {'b': 1}} -> {'a.b': 1}."""
  out = {}
  for key, value in tree.items():
    if isinstance(value, Mapping):
      out.update(_flatten(value, f'{prefix}{key}.'))
    else:
      out[f'{prefix}{key}'] = value
  return out


def _upgrade_photo_fields(fields: dict[str, Any], prefix: str) -> None:
  """The photo videos of older configs, in today's fields (in place).

  Configs written before the photo videos had one route chose them with
  data.synthetic_scene = 'photos' (sizes in data.synthetic_*, the
  generator's default ranges); they are read as the same videos under
  data.dataset = 'photos'. data.synthetic_scene = 'shapes' was the
  synthetic set: the field is dropped. Configs written before the video
  families (no photo_family) showed the original videos, family 'rigid':
  a range equal to that family's value is read as None (the family's).
  """
  scene = fields.pop(f'{prefix}synthetic_scene', 'shapes')
  if scene not in ('shapes', 'photos'):
    raise ValueError(f'stored config: data.synthetic_scene={scene!r} is not '
                     "a generator this code has ('shapes' | 'photos')")
  if scene == 'photos' and fields.get(f'{prefix}dataset') == 'synthetic':
    for name in photo_scenes.GENERATOR_FIELDS:
      fields.pop(f'{prefix}photo_{name}', None)
    fields[f'{prefix}dataset'] = 'photos'
    for name in ('resolution', 'num_frames', 'num_points', 'num_train',
                 'num_eval'):
      if f'{prefix}synthetic_{name}' in fields:
        fields[f'{prefix}photo_{name}'] = fields[f'{prefix}synthetic_{name}']
  if f'{prefix}photo_family' in fields:
    return
  rigid = photo_sets.family_kwargs('rigid')
  for name, value in rigid.items():
    key = f'{prefix}photo_{name}'
    stored = fields.get(key)
    if stored is not None and _same(stored, value):
      fields[key] = None


def _same(stored: Any, value: Any) -> bool:
  if isinstance(value, tuple):
    return tuple(stored) == value
  return stored == value


def load_model(checkpoint: str, *, step: int = -1,
               pretrain_config: str = '') -> tuple[Any, Any, Any]:
  """Restores (pretrain config, model, params) from a checkpoint.

  Args:
    checkpoint: a checkpoint directory (`checkpointing.Checkpointer`), a
      training workdir holding `checkpoints/`, or a flat `.npz` of params
      (`checkpointing.export_npz`).
    step: checkpoint step, -1 = the newest that passes its integrity check
      (directories only; `checkpointing.Checkpointer`). A release `.npz`
      is checked against the digest in its `.json`.
    pretrain_config: 'path.py[:arg]' building the pretraining config; needed
      for `.npz` files (unless `<file>.json` holds the config), otherwise it
      overrides the config stored in the checkpoint.

  Returns:
    (config, model, params): the pretraining ConfigDict, the flax module and
    its 'params' collection (host-placed jax arrays).

  Raises:
    FileNotFoundError / ValueError: missing checkpoint or config.
    checkpoint_digests.IntegrityError: the file(s) differ from their digests.
  """
  config = load_pretrain_config(pretrain_config) if pretrain_config else None
  if checkpoint.endswith('.npz'):
    if not os.path.isfile(checkpoint):
      raise FileNotFoundError(f'checkpoint .npz not found: {checkpoint!r}')
    sidecar = checkpoint[:-4] + '.json'
    trained = None  # the config it was trained with, where it says
    if os.path.isfile(sidecar):
      with open(sidecar) as f:  # the config, and the .npz digest beside it
        stored, _ = checkpoint_digests.split_release_json(json.load(f))
      trained = _trained_config(stored, config)
      config = config or trained
    if config is None:
      raise ValueError(f'checkpoint {checkpoint!r} is an .npz without a '
                       f'config: pass pretrain_config (e.g. '
                       f"'configs/pretrain.py:tiny') or write {sidecar!r}")
    params = jax.tree.map(jnp.asarray, checkpointing.load_npz(checkpoint))
    model = models.create_model(config.model_name, config.model)
    check_params_fit(jax.tree.map(jnp.shape, params),
                     _abstract_params(model, config.model), checkpoint,
                     trained=trained, config=config)
    return config, model, params
  with checkpointing.Checkpointer(
      checkpointing.checkpoint_directory(checkpoint), read_only=True) as ckpt:
    # The step that passes its integrity check (the newest that does for
    # step -1), then its config and params.
    wanted = ckpt.usable_step(None if step < 0 else step)
    trained = _trained_config(ckpt.restore_meta(wanted)['config'], config)
    config = config or trained
    model = models.create_model(config.model_name, config.model)
    abstract = _abstract_params(model, config.model)
    check_params_fit(ckpt.saved_params_shapes(wanted), abstract, checkpoint,
                     trained=trained, config=config)
    params = ckpt.restore_params(abstract, wanted)
  return config, model, params


def _trained_config(stored: Mapping[str, Any],
                    config: ml_collections.ConfigDict | None
                    ) -> ml_collections.ConfigDict | None:
  """The stored config a checkpoint was trained with. Where `config`
  overrides it, it only names fields in `check_params_fit`'s message, so
  one that no longer reads is None there instead of an error."""
  if config is None:
    return read_stored_config(stored)
  try:
    return read_stored_config(stored)
  except (ValueError, KeyError, TypeError):
    return None


# The top-level params that one model option adds or reshapes: named when a
# checkpoint that holds no config does not fit the config it is loaded with.
OPTION_PARAMS = {
    'camera_embed': 'model.camera_motion',
    'camera_head': 'model.camera_motion',
    'query_embed': ('model.num_gaussians / model.gaussians_per_query / '
                    'model.num_frames'),
    'gaussian_head': 'model.num_gaussians / model.gaussians_per_query',
    'delta_head': 'model.num_gaussians / model.gaussians_per_query'}


def _flat_shapes(tree: Any) -> dict[str, tuple[int, ...]]:
  """{'a/b/c': shape} of a nested dict of shapes (tuples) or arrays."""
  leaves = jax.tree_util.tree_flatten_with_path(
      tree, is_leaf=lambda x: isinstance(x, tuple))[0]
  return {'/'.join(str(getattr(k, 'key', k)) for k in path):
          tuple(v) if isinstance(v, tuple) else tuple(v.shape)
          for path, v in leaves}


def check_params_fit(saved: Any, abstract: Any, checkpoint: str, *,
                     trained: ml_collections.ConfigDict | None = None,
                     config: ml_collections.ConfigDict | None = None
                     ) -> None:
  """ValueError in one line unless the saved params have the names and
  shapes of the model's.

  Args:
    saved: the checkpoint's params as a nested dict of shapes (or arrays).
    abstract: the model's params (ShapeDtypeStructs) under `config`.
    checkpoint: its path, for the message.
    trained, config: the config the checkpoint was trained with (None where
      it holds none) and the one it is loaded with: the message names the
      model fields whose values differ; without `trained` it names the
      fields behind the differing params (`OPTION_PARAMS`).
  """
  flat_saved, flat_model = _flat_shapes(saved), _flat_shapes(abstract)
  missing = sorted(set(flat_model) - set(flat_saved))
  unexpected = sorted(set(flat_saved) - set(flat_model))
  wrong = sorted(k for k in set(flat_model) & set(flat_saved)
                 if flat_model[k] != flat_saved[k])
  if not (missing or unexpected or wrong):
    return
  shapes = [(k, flat_saved[k], flat_model[k]) for k in wrong[:3]]
  if trained is not None and config is not None:
    was, now = _flatten(trained.model.to_dict()), _flatten(
        config.model.to_dict())
    changed = [f'model.{k}: {was.get(k)!r} -> {now.get(k)!r}'
               for k in sorted(set(was) | set(now)) if was.get(k) != now.get(k)]
    hint = (f'; trained with -> this config: {", ".join(changed)}'
            if changed else '')
  else:
    fields = sorted({OPTION_PARAMS[k.split('/')[0]]
                     for k in missing + unexpected + wrong
                     if k.split('/')[0] in OPTION_PARAMS})
    hint = (f': {", ".join(fields)} differ from what it was trained with'
            if fields else '')
  raise ValueError(
      f'checkpoint {checkpoint!r} does not fit the model of its config '
      f'(missing {missing[:3]}, unexpected {unexpected[:3]}, wrong shapes '
      f'(saved, model) {shapes}){hint}')


def abstract_params(init: Callable[[jax.Array], Any]) -> Any:
  """`init(rng)`'s params as ShapeDtypeStructs, replicated on one device.

  The restore target of `Checkpointer.restore_params`: built from the model
  alone (no optimiser state), so loading needs no trainer.

  Args:
    init: rng uint32 [2] -> the model's 'params' (traced, never run).
  """
  abstract = jax.eval_shape(init, jax.ShapeDtypeStruct((2,), jnp.uint32))
  replicated = sharding.replicated_sharding(
      sharding.make_mesh(jax.devices()[:1]))
  return checkpointing.abstract_with_shardings(
      abstract, jax.tree.map(lambda _: replicated, abstract))


def _abstract_params(model: Any, model_config: ml_collections.ConfigDict
                     ) -> Any:
  """The pretraining model's `abstract_params`."""
  m = model_config
  video = jnp.zeros((1, m.num_frames, m.image_size, m.image_size, 3),
                    jnp.float32)

  def init(rng):
    keys = jax.random.split(rng, 3)  # the 'params' and the model's streams
    rngs = {'params': keys[0], 'masking': keys[1], 'dropout': keys[2]}
    return model.init(rngs, video, train=False)['params']

  return abstract_params(init)
