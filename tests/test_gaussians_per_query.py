"""`model.gaussians_per_query` = k: q = n / k query tokens decode n Gaussians.

Checks the layout (Gaussian j * k + s is output s of query j), the grid
start (one query's k Gaussians tile its cell; for square grids the n points
are exactly the fine grid of n), the priors at query level (colour prior
repeated per query), a gradient through every part, and the bad values.
"""
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vgmae_jax import config_files
from vgmae_jax import models
from vgmae_jax.evals import loading
from vgmae_jax.models import decoder_priors
from vgmae_jax.models import gaussians as gaussians_lib
from vgmae_jax.train import checkpointing
from vgmae_jax.train import sharding
from vgmae_jax.train import train_state

import tiny_configs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _config(arg: str):
  return config_files.load_config(f'configs/pretrain.py:{arg}')


def _world_xy(offset, bound):
  return np.asarray(bound)[:2] * np.tanh(offset[:, :2].astype(np.float64))


def test_subdivided_grid_tiles_each_cell_and_equals_the_fine_grid():
  """Would catch: sub-points outside their cell, a wrong order (Gaussian
  j * k + s not in cell j), or a grid that is not the fine one."""
  bound, half = (10., 10., 1.), 8.
  fine = _world_xy(gaussians_lib.grid_mean_offset(
      256, mean_bound=bound, half_extent=half), bound)
  sub = _world_xy(gaussians_lib.grid_mean_offset(
      256, mean_bound=bound, half_extent=half, per_cell=4), bound)
  coarse = _world_xy(gaussians_lib.grid_mean_offset(
      64, mean_bound=bound, half_extent=half), bound)
  as_set = lambda xy: sorted(map(tuple, np.round(xy, 6)))
  assert as_set(sub) == as_set(fine)
  cell = 2 * half / 8
  per = sub.reshape(64, 4, 2)
  np.testing.assert_allclose(per.mean(1), coarse, atol=1e-6)
  assert np.all(np.abs(per - coarse[:, None]) < cell / 2)
  # Sub-grid order: rows from the top, columns left to right.
  d = per - coarse[:, None]
  assert np.all(d[:, 0] < 0) and d[0, 1, 0] > 0 and d[0, 2, 1] > 0
  one = gaussians_lib.grid_mean_offset(64, mean_bound=bound, half_extent=half,
                                       per_cell=1)
  np.testing.assert_array_equal(one, gaussians_lib.grid_mean_offset(
      64, mean_bound=bound, half_extent=half))


def _init_and_apply(config, video):
  model = models.create_model(config.model_name, config.model)
  rngs = {'params': jax.random.PRNGKey(0), 'masking': jax.random.PRNGKey(1)}
  variables = model.init(rngs, video, train=False)
  return model, variables


def test_model_layout_and_start():
  """tiny at n = 256, k = 4 (q = 64): parameter shapes, head columns of
  sub-output s reach only Gaussians j * k + s, the step-0 means sit on the
  subdivided grid, and the colour prior of a query is its k Gaussians'."""
  config = _config('tiny,gaussians=256,per_query=4')
  m = config.model
  assert decoder_priors.num_queries(m) == 64
  rng = np.random.default_rng(0)
  video = jnp.asarray(rng.uniform(size=(1, m.num_frames, 64, 64, 3)),
                      jnp.float32)
  model, variables = _init_and_apply(config, video)
  params = variables['params']
  assert params['query_embed'].shape == (m.num_frames * 64, 128)
  assert params['gaussian_head']['kernel'].shape == (128, 4 * 14)
  assert params['delta_head']['kernel'].shape == (128, 4 * 6)
  apply = lambda p: model.apply(p, video, train=False, mask_ratio=0.)[1]
  aux = apply(variables)
  means = np.asarray(aux['gaussians']['means'])      # [1, T, n, 3]
  assert means.shape == (1, m.num_frames, 256, 3)
  start = np.asarray(decoder_priors.mean_bounds(m)) * np.tanh(
      decoder_priors.initial_mean_offset(m).astype(np.float64))
  np.testing.assert_allclose(means[0, 0], start, atol=0.05)  # spacing 1
  # Colour prior: a query's k Gaussians start at its colour, that of the
  # same cell in a model of n = q = 64 (head outputs ~1e-3 at step 0).
  colors = np.asarray(aux['gaussians']['colors'])[0, 0].reshape(64, 4, 3)
  np.testing.assert_allclose(colors, colors[:, :1].repeat(4, 1), atol=5e-3)
  keep = jnp.arange(m.num_frames * 64)[None]
  patch_colors = decoder_priors.patch_mean_colors(video, m.patch_size)
  prior = decoder_priors.visible_color_prior(m, patch_colors, keep,
                                             all_frames=True)
  coarse = decoder_priors.visible_color_prior(
      _config('tiny').model, patch_colors, keep, all_frames=True)
  assert prior.shape == (1, m.num_frames, 256, 3)
  np.testing.assert_array_equal(prior, jnp.repeat(coarse, 4, axis=2))
  # Perturb the head columns of sub-output s = 1 only.
  kernel = params['gaussian_head']['kernel']
  bumped = kernel.at[:, 14:28].add(0.1 * jax.random.normal(
      jax.random.PRNGKey(3), (kernel.shape[0], 14)))
  other = jax.tree.map(lambda x: x, variables)
  other['params']['gaussian_head']['kernel'] = bumped
  moved = np.abs(np.asarray(apply(other)['gaussians']['means'])[0, 0]
                 - means[0, 0]).max(-1)
  assert np.all(moved.reshape(64, 4)[:, 1] > 1e-3)
  np.testing.assert_array_equal(moved.reshape(64, 4)[:, [0, 2, 3]], 0.)


def test_gradients_reach_every_parameter():
  """A loss on the render (with the warping loss's inputs, the deltas) has a
  finite, non-zero gradient in every head and the queries at k = 4."""
  config = _config('tiny,gaussians=128,per_query=4')
  m = config.model
  video = jnp.asarray(np.random.default_rng(1).uniform(
      size=(1, m.num_frames, 64, 64, 3)), jnp.float32)
  model, variables = _init_and_apply(config, video)

  def loss(params):
    out, aux = model.apply({'params': params}, video, train=False,
                           rngs={'masking': jax.random.PRNGKey(2)})
    return (jnp.mean((out['render'] - video)**2)
            + jnp.mean(aux['delta_means']**2))

  grads = jax.grad(loss)(variables['params'])
  for name in ('query_embed', 'gaussian_head', 'delta_head'):
    norm = float(jnp.sqrt(sum(jnp.sum(g**2) for g in
                              jax.tree.leaves(grads[name]))))
    assert np.isfinite(norm) and norm > 0, (name, norm)


@pytest.mark.parametrize('arg,match', [
    ('tiny,per_query=3', 'model.gaussians_per_query: expected a divisor >= 1 '
     'of model.num_gaussians=64, got 3'),
    ('tiny,per_query=0', 'model.gaussians_per_query: expected a divisor >= 1 '
     'of model.num_gaussians=64, got 0'),
])
def test_bad_values_get_one_line(arg, match):
  with pytest.raises(ValueError, match=match):
    _config(arg)


def test_init_from_another_budget_names_the_fields_or_grows(tmp_path):
  """A model of n Gaussians, one per query, into one of 2n, two per query:
  without config.init_grow_budget one line naming the params, the budget
  fields and the option (before: only the shapes); with it the heads are
  tiled (each query's two Gaussians start as copies of its one)."""
  mesh = sharding.make_mesh(jax.local_devices()[:1])
  one = tiny_configs.tiny_config(total_steps=2)
  state = train_state.create_train_state(one, jax.random.PRNGKey(0), mesh)
  path = str(tmp_path / 'one.npz')
  checkpointing.export_npz(state.params, path)
  two = tiny_configs.tiny_config(total_steps=2)
  with two.unlocked():
    two.model.num_gaussians *= 2
    two.model.gaussians_per_query = 2
  abstract = train_state.abstract_train_state(two, mesh)
  with pytest.raises(ValueError) as error:
    train_state.load_init_params(path, abstract)
  line = str(error.value)
  assert '\n' not in line and 'does not match the model' in line
  assert line.endswith('(delta_head/kernel, gaussian_head/kernel: set '
                       'model.num_gaussians and model.gaussians_per_query as '
                       'the checkpoint was trained, or '
                       'config.init_grow_budget=True to tile the heads of a '
                       'model of one Gaussian per query)'), line
  # With the option: the heads are tiled, everything else as saved.
  grown = train_state.load_init_params(path, abstract,
                                       grow_budget_per_query=2)
  saved = state.params
  np.testing.assert_array_equal(
      grown['gaussian_head']['kernel'],
      np.tile(saved['gaussian_head']['kernel'], (1, 2)))
  np.testing.assert_array_equal(
      grown['delta_head']['kernel'],
      np.tile(saved['delta_head']['kernel'], (1, 2)))
  np.testing.assert_array_equal(grown['query_embed'], saved['query_embed'])
  with pytest.raises(ValueError, match='config.init_grow_budget needs 1/3'):
    train_state.load_init_params(path, abstract, grow_budget_per_query=3)


@pytest.mark.parametrize('arg,field', [
    ('tiny,camera=pose', 'model.camera_motion'),
    ('tiny,gaussians=128,per_query=2',
     'model.num_gaussians / model.gaussians_per_query'),
])
def test_loading_with_an_option_it_was_not_trained_with(tmp_path, arg, field):
  """A plain tiny model's .npz loaded with a camera or budget option: one
  line naming the field (before: a flax error at the first apply); loaded
  with its own config it loads unchanged."""
  config = _config('tiny')
  model = models.create_model(config.model_name, config.model)
  m = config.model
  video = jnp.zeros((1, m.num_frames, m.image_size, m.image_size, 3))
  params = model.init({'params': jax.random.PRNGKey(0),
                       'masking': jax.random.PRNGKey(1)}, video,
                      train=False)['params']
  path = str(tmp_path / 'plain.npz')
  checkpointing.export_npz(params, path)
  with pytest.raises(ValueError) as error:
    loading.load_model(path, pretrain_config=f'configs/pretrain.py:{arg}')
  line = str(error.value)
  assert '\n' not in line and 'does not fit the model of its config' in line
  assert line.endswith(f': {field} differ from what it was trained with'), (
      line)
  _, _, loaded = loading.load_model(path,
                                    pretrain_config='configs/pretrain.py:tiny')
  np.testing.assert_array_equal(loaded['query_embed'], params['query_embed'])


@pytest.mark.parametrize('arg,changed', [
    ('camera=pose', "model.camera_motion: 'none' -> 'pose'"),
    ('gaussians=256,per_query=4',
     'model.gaussians_per_query: 1 -> 4, model.num_gaussians: 64 -> 256')])
def test_a_release_loaded_with_an_option_names_what_changed(arg, changed):
  """The shipped release (its .json holds the config it was trained with)
  loaded with its recipe plus a camera or budget option: the line names
  exactly the changed fields, trained value -> this config's."""
  with pytest.raises(ValueError) as error:
    loading.load_model(
        os.path.join(ROOT, 'pretrained', 'tiny_photos_flow.npz'),
        pretrain_config=f'configs/pretrain.py:tiny_photos_flow,{arg}')
  line = str(error.value)
  assert '\n' not in line and 'does not fit the model of its config' in line
  assert line.endswith(f'; trained with -> this config: {changed}'), line
