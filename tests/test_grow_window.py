"""Tests for `train_state.grow_window` (config.init_grow_window): a model of
a short window continued as a model of a longer one."""
import jax
import numpy as np
import pytest

from vgmae_jax.train import checkpointing
from vgmae_jax.train import sharding
from vgmae_jax.train import train_state

import tiny_configs


def _flat(tree):
  return {'/'.join(str(getattr(k, 'key', k)) for k in path): np.asarray(v)
          for path, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def test_grow_window_repeats_the_last_frame_rows():
  """Catches: rows repeated from the wrong frame (the first instead of the
  last), the wrong block size for the queries (1 row instead of n), or a
  param outside FRAME_PARAMS touched."""
  n, d = 3, 4
  rng = np.random.default_rng(0)
  flat = {'query_embed': rng.normal(size=(2 * n, d)),       # T0 = 2
          'encoder/time_embed/time_embed': rng.normal(size=(1, d)),
          'decoder/kernel': rng.normal(size=(d, d))}
  target = {'query_embed': np.zeros((4 * n, d)),            # T = 4
            'encoder/time_embed/time_embed': np.zeros((3, d)),
            'decoder/kernel': np.zeros((d, d))}
  out, grown = train_state.grow_window(flat, target, n, 'x.npz')
  assert sorted(grown) == ['encoder/time_embed/time_embed', 'query_embed']
  q = out['query_embed']
  assert q.shape == (4 * n, d)
  np.testing.assert_array_equal(q[:2 * n], flat['query_embed'])
  for frame in (2, 3):
    np.testing.assert_array_equal(q[frame * n:(frame + 1) * n],
                                  flat['query_embed'][n:])
  t = out['encoder/time_embed/time_embed']
  np.testing.assert_array_equal(t, np.repeat(flat[
      'encoder/time_embed/time_embed'], 3, 0))
  assert out['decoder/kernel'] is flat['decoder/kernel']
  # Not a whole number of frames more, or fewer: one line naming the field.
  with pytest.raises(ValueError, match=r"config.init_from='x.npz': "
                     r'query_embed has shape \(6, 4\); '
                     'config.init_grow_window needs fewer whole frames'):
    train_state.grow_window(flat, dict(target, query_embed=np.zeros(
        (4 * n + 1, d))), n, 'x.npz')
  with pytest.raises(ValueError, match='fewer whole frames'):
    train_state.grow_window(flat, dict(target, query_embed=np.zeros(
        (n, d))), n, 'x.npz')


def test_init_from_a_two_frame_release_into_four_frames(tmp_path):
  """A 2-frame model's .npz initialises a 4-frame model: every param of the
  2-frame model is kept, the new frames' rows are the last frame's; without
  the option the shapes are refused (the model would otherwise be another
  model's arrays).

  Catches: the option not reaching load_init_params, or the grown rows not
  placed in the model's params."""
  mesh = sharding.make_mesh(jax.local_devices()[:1])
  short = tiny_configs.tiny_config(total_steps=2)
  with short.unlocked():
    short.model.num_frames = 2
  state = train_state.create_train_state(short, jax.random.PRNGKey(0), mesh)
  path = str(tmp_path / 'two.npz')
  checkpointing.export_npz(state.params, path)
  long = tiny_configs.tiny_config(total_steps=2)
  with long.unlocked():
    long.model.num_frames = 4
  abstract = train_state.abstract_train_state(long, mesh)
  with pytest.raises(ValueError, match='init_from'):
    train_state.load_init_params(path, abstract)
  n = int(long.model.num_gaussians)
  params = _flat(train_state.load_init_params(path, abstract,
                                              grow_window_gaussians=n))
  before = _flat(state.params)
  for name, value in before.items():
    if name in train_state.FRAME_PARAMS:
      continue
    np.testing.assert_array_equal(params[name], value, err_msg=name)
  q = params['query_embed']
  np.testing.assert_array_equal(q[:2 * n], before['query_embed'])
  np.testing.assert_array_equal(q[3 * n:], before['query_embed'][n:])
  with pytest.raises(ValueError, match='needs config.init_from to be a '
                     'release .npz'):
    train_state.load_init_params(str(tmp_path), abstract,
                                 grow_window_gaussians=n)
