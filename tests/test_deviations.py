"""No silent deviations from the paper: colour-delta form, config claims."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import pretrain
from vgmae_jax import models
from vgmae_jax.models import gaussians

import tiny_configs


def _first(b=1, n=2):
  return {'means': jnp.zeros((b, n, 3)), 'scales': jnp.ones((b, n, 3)),
          'quats': jnp.ones((b, n, 4)), 'opacities': jnp.ones((b, n)),
          'color_logits': jnp.full((b, n, 3), 0.5)}


@pytest.mark.parametrize('form', ['authors', 'paper'])
def test_color_delta_forms(form):
  """authors: l_t = l_0 + d_t; paper: l_t = l_{t-1} + d_t (cumulative)."""
  deltas = np.zeros((1, 3, 2, 6), np.float32)   # frames 1..3
  deltas[..., 3:6] = np.asarray([0.1, 0.2, 0.3])[None, :, None, None]
  g, _ = gaussians.integrate(_first(), jnp.asarray(deltas),
                             delta_mean_bound=0.5, color_delta_form=form)
  logits = np.log(g['colors'] / (1 - g['colors']))[0, :, 0, 0]
  steps = np.asarray([0.0, 0.1, 0.2, 0.3])
  expected = 0.5 + (np.cumsum(steps) if form == 'paper' else steps)
  np.testing.assert_allclose(logits, expected, atol=1e-5)
  # Means are cumulative in both forms.
  np.testing.assert_allclose(g['means'][0, :, 0, 0], 0.0, atol=1e-6)


def test_color_delta_form_is_validated():
  with pytest.raises(ValueError, match='color_delta_form'):
    gaussians.integrate(_first(), jnp.zeros((1, 1, 2, 6)),
                        delta_mean_bound=0.5, color_delta_form='cumulative')


def test_model_passes_color_delta_form(monkeypatch):
  """The config field reaches integrate (traced, not compiled)."""
  seen = []
  real = gaussians.integrate

  def spy(*args, **kwargs):
    seen.append(kwargs.get('color_delta_form'))
    return real(*args, **kwargs)

  monkeypatch.setattr(gaussians, 'integrate', spy)
  config = tiny_configs.tiny_config()
  assert config.model.color_delta_form == 'authors'
  with config.unlocked():
    config.model.color_delta_form = 'paper'
  model = models.create_model(config.model_name, config.model)
  video = jax.ShapeDtypeStruct((1, 2, 16, 16, 3), jnp.float32)
  jax.eval_shape(lambda v: model.init(
      {'params': jax.random.PRNGKey(0), 'masking': jax.random.PRNGKey(1)},
      v, train=False), video)
  assert seen and set(seen) == {'paper'}


def test_pretrain_docstring_claims_nothing_the_code_does_not_do():
  doc = pretrain.__doc__
  assert 'steps per epoch' not in doc
  assert 'nothing converts epochs to steps' in doc
  assert 'num_epochs' not in pretrain.get_config('tiny')
