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
import inspect
import json
import os
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import ml_collections

from vgmae_jax import config_files
from vgmae_jax import models
from vgmae_jax.data import photo_scenes
from vgmae_jax.train import checkpoint_digests
from vgmae_jax.train import checkpointing
from vgmae_jax.train import sharding


def load_pretrain_config(spec: str) -> ml_collections.ConfigDict:
  """'configs/pretrain.py:tiny' -> that file's get_config('tiny').

  Raises:
    FileNotFoundError: no such file (`config_files.resolve`).
  """
  return config_files.load_config(spec)


# Readout fields added after readout configs were stored (the authors'
# layout switches, models/readout.py), with the value those were trained
# with.
NEW_READOUT_FIELDS = {'fourier_form': 'gaussian', 'query_time': 'normalized',
                      'query_hidden': 0, 'token_embed': 'frame',
                      'norm_eps': 1e-6, 'mlp_residual': True}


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


def read_stored_readout_config(stored: Mapping[str, Any]
                               ) -> ml_collections.ConfigDict:
  """A stored readout config (configs/readout.py), in today's fields."""
  config = ml_collections.ConfigDict(stored)
  _add_new_model_fields(config)
  for name, value in NEW_READOUT_FIELDS.items():
    if name not in config.readout:
      config.readout[name] = value
  return config


def read_stored_config(stored: Mapping[str, Any]
                       ) -> ml_collections.ConfigDict:
  """A checkpoint's stored pretraining config, in today's fields.

  Configs written before the photo videos had one route chose them with
  data.synthetic_scene = 'photos' (sizes in data.synthetic_*, the
  generator's default ranges); they are read as the same videos under
  data.dataset = 'photos' (data.photo_*). data.synthetic_scene = 'shapes'
  was the synthetic set: the field is dropped.

  Raises:
    ValueError: a data.synthetic_scene other than 'shapes' / 'photos'.
  """
  config = ml_collections.ConfigDict(stored)
  _add_new_model_fields(config)
  data = config.get('data')
  if data is None or 'synthetic_scene' not in data:
    return config
  scene = data.synthetic_scene
  if scene not in ('shapes', 'photos'):
    raise ValueError(f'stored config: data.synthetic_scene={scene!r} is not '
                     "a generator this code has ('shapes' | 'photos')")
  fields = data.to_dict()
  del fields['synthetic_scene']
  if scene == 'photos' and fields['dataset'] == 'synthetic':
    defaults = inspect.signature(photo_scenes.generate_video).parameters
    fields.update({f'photo_{name}': defaults[name].default
                   for name in photo_scenes.GENERATOR_FIELDS})
    fields.update(
        dataset='photos', photo_resolution=fields['synthetic_resolution'],
        photo_num_frames=fields['synthetic_num_frames'],
        photo_num_points=fields.get('synthetic_num_points', 256),
        photo_num_train=fields['synthetic_num_train'],
        photo_num_eval=fields['synthetic_num_eval'])
  config.data = ml_collections.ConfigDict(fields)
  return config


# Model fields added after checkpoints were released, with the value that
# reproduces what those checkpoints were trained with (the paper's choice).
NEW_MODEL_FIELDS = {'camera_motion': 'none', 'gaussian_motion_weight': 0.0,
                    'flow_photometric': 'charbonnier',
                    'flow_occlusion_mask': False, 'flow_normalize': False,
                    # The authors' layout switches (docs/authors_weights.md).
                    'encoder_positions': 'sincos', 'token_shuffle_seed': -1,
                    'rotation_head': 'normalize'}


def _add_new_model_fields(config: ml_collections.ConfigDict) -> None:
  """Fills `NEW_MODEL_FIELDS` a stored config predates (in place)."""
  model = config.get('model')
  if model is None:
    return
  for name, value in NEW_MODEL_FIELDS.items():
    if name not in model:
      model[name] = value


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
    if config is None and os.path.isfile(sidecar):
      with open(sidecar) as f:  # the config, and the .npz digest beside it
        stored, _ = checkpoint_digests.split_release_json(json.load(f))
      config = read_stored_config(stored)
    if config is None:
      raise ValueError(f'checkpoint {checkpoint!r} is an .npz without a '
                       f'config: pass pretrain_config (e.g. '
                       f"'configs/pretrain.py:tiny') or write {sidecar!r}")
    params = jax.tree.map(jnp.asarray, checkpointing.load_npz(checkpoint))
  else:
    with checkpointing.Checkpointer(
        checkpointing.checkpoint_directory(checkpoint), read_only=True) as ckpt:
      # The step that passes its integrity check (the newest that does for
      # step -1), then its config and params.
      wanted = ckpt.usable_step(None if step < 0 else step)
      if config is None:
        config = read_stored_config(ckpt.restore_meta(wanted)['config'])
      model = models.create_model(config.model_name, config.model)
      params = ckpt.restore_params(_abstract_params(model, config.model),
                                   wanted)
    return config, model, params
  model = models.create_model(config.model_name, config.model)
  return config, model, params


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
