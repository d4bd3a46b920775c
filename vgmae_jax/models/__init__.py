"""Models: Video-GMAE, the pixel-MAE baseline and the tracking readout.

`create_model(config.model_name, config.model)` looks the class up in the
explicit `MODELS` dict; each model takes the `config.model` ConfigDict.
"""
from typing import Any

import flax.linen as nn
import ml_collections

from vgmae_jax.models import pixel_mae
from vgmae_jax.models import readout
from vgmae_jax.models import vgmae
from vgmae_jax.models import vit

MODELS = {
    'vgmae': vgmae.Model,
    'pixel_mae': pixel_mae.Model,
}


def create_model(model_name: str, model_config: Any) -> nn.Module:
  """Returns `MODELS[model_name](config=model_config)` (config frozen).

  Raises:
    ValueError: unknown model_name.
  """
  if model_name not in MODELS:
    raise ValueError(
        f'model_name: expected one of {sorted(MODELS)}, got {model_name!r}')
  if not isinstance(model_config, ml_collections.FrozenConfigDict):
    model_config = ml_collections.FrozenConfigDict(model_config)
  return MODELS[model_name](config=model_config)
