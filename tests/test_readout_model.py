"""Tests for vgmae_jax.models.readout (tracking readout + TrackingModel).

Tiny shapes: 32x32 frames, 8x8 patches, 4 frames, 'tiny' encoder (D = 128).
"""
import functools

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from configs import pretrain
from vgmae_jax import models
from vgmae_jax.models import readout

B, T, S, P, Q = 2, 4, 32, 8, 5
L = (S // P)**2
D = 128


def tiny_config():
  cfg = ml_collections.ConfigDict(pretrain.get_config('tiny').model.to_dict())
  cfg.update(image_size=S, patch_size=P, num_frames=T)
  return ml_collections.FrozenConfigDict(cfg)


def test_readout_shapes_and_ranges():
  head = readout.Readout(num_frames=T)
  tokens = jax.random.normal(jax.random.key(0), (B, T, L, D))
  queries = jax.random.uniform(jax.random.key(1), (B, Q, 3))
  params = jax.jit(head.init)(jax.random.key(2), tokens, queries)
  out = jax.jit(head.apply)(params, tokens, queries)
  assert out['tracks'].shape == (B, Q, T, 2)
  assert out['occlusion_logit'].shape == (B, Q, T)
  assert out['occlusion'].shape == (B, Q, T)
  assert 0. <= float(out['tracks'].min()) and float(out['tracks'].max()) <= 1.
  np.testing.assert_allclose(out['occlusion'],
                             jax.nn.sigmoid(out['occlusion_logit']), rtol=1e-6)
  p = params['params']
  assert p['token_time_embed'].shape == (T, D)
  assert p['query_time_embed'].shape == (T, D)
  assert p['query_proj']['kernel'].shape == (64, D)
  assert p['cross_attention']['query']['kernel'].shape == (D, 16, D // 16)
  assert p['mlp']['fc1']['kernel'].shape == (D, 4 * D)
  assert p['head']['kernel'].shape == (D, 3)
  # Different queries give different predictions (by 0.40 of the frame at
  # init; float32 rounding is ~1e-7).
  assert float(jnp.abs(out['tracks'][:, 0] - out['tracks'][:, 1]).max()) > (
      0.01)


def test_query_normalisation():
  q = readout.normalize_queries(jnp.asarray([[3., 16., 8.]]), T, S, S)
  np.testing.assert_allclose(q, [[1., 0.5, 0.25]])
  px = readout.tracks_to_pixels(jnp.asarray([[0.25, 0.5]]), S, 2 * S)
  np.testing.assert_allclose(px, [[16., 16.]])


def test_readout_bad_inputs():
  head = readout.Readout(num_frames=T)
  tokens = jnp.zeros((B, T, L, D))
  with pytest.raises(ValueError, match='queries'):
    head.init(jax.random.key(0), tokens, jnp.zeros((B, Q, 2)))
  with pytest.raises(ValueError, match='tokens'):
    head.init(jax.random.key(0), tokens[:, :2], jnp.zeros((B, Q, 3)))
  with pytest.raises(ValueError, match='num_heads'):
    head.init(jax.random.key(0), jnp.zeros((B, T, L, 40)),
              jnp.zeros((B, Q, 3)))


@pytest.mark.slow
def test_tracking_model_frozen_gradients():
  cfg = tiny_config()
  video = jnp.asarray(np.random.default_rng(0).random((B, T, S, S, 3)),
                      jnp.float32)
  queries = jax.random.uniform(jax.random.key(1), (B, Q, 3))
  target = jax.random.uniform(jax.random.key(2), (B, Q, T, 2))
  frozen = readout.TrackingModel(cfg, frozen=True)
  params = jax.jit(frozen.init)(jax.random.key(0), video, queries)
  # The encoder subtree matches the pretraining model's.
  pre = models.create_model('vgmae', cfg)
  pre_enc = jax.eval_shape(
      functools.partial(pre.init, method=pre.encode), jax.random.key(0),
      video)['params']['encoder']
  assert (jax.tree.map(lambda x: x.shape, pre_enc)
          == jax.tree.map(lambda x: x.shape, params['params']['encoder']))
  tokens = frozen.apply(params, video, method=frozen.encode)
  assert tokens.shape == (B, T, L, D)

  def grads(model):
    def loss(p):
      out = model.apply(p, video, queries)
      return jnp.mean((out['tracks'] - target)**2) + jnp.mean(
          out['occlusion'])
    return jax.jit(jax.grad(loss))(params)['params']

  def norm(tree):
    return sum(float(jnp.abs(x).sum()) for x in jax.tree.leaves(tree))

  g_frozen = grads(frozen)
  assert norm(g_frozen['encoder']) == 0.
  assert norm(g_frozen['readout']) > 1.  # measured 638 (sum of |grad|)
  g_finetune = grads(readout.TrackingModel(cfg, frozen=False))
  assert norm(g_finetune['encoder']) > 1.  # measured 1675


def test_offset_position_head_starts_at_the_query():
  """An initialised 'offset' head predicts zero motion exactly.

  Would catch: a randomly initialised offset head (its first steps then go
  to undoing displacements of order the frame, measured Huber 0.52 at step
  20 on photos, and the readout settles at zero motion's loss without
  learning the motion), or offsets added to the wrong coordinates.
  """
  tokens = jax.random.normal(jax.random.key(0), (B, T, L, D))
  queries = jax.random.uniform(jax.random.key(1), (B, Q, 3))
  expected = np.broadcast_to(np.asarray(queries)[:, :, None, [2, 1]],
                             (B, Q, T, 2))
  head = readout.Readout(num_frames=T, position_head='offset')
  params = head.init(jax.random.key(2), tokens, queries)
  out = head.apply(params, tokens, queries)
  np.testing.assert_array_equal(np.asarray(out['tracks']), expected)
  np.testing.assert_array_equal(np.asarray(out['occlusion']), 0.5)
  # The zero start still learns: the head's kernel gets a gradient.
  target = jnp.asarray(expected) + 0.01
  grads = jax.grad(lambda p: jnp.sum(
      (head.apply(p, tokens, queries)['tracks'] - target)**2))(params)
  assert float(jnp.abs(grads['params']['head']['kernel']).max()) > 0
  # 'absolute' (the authors' sigmoid head) keeps its random start; with a
  # zeroed head it predicts the image centre.
  absolute = readout.Readout(num_frames=T, position_head='absolute')
  params = absolute.init(jax.random.key(2), tokens, queries)
  assert float(jnp.abs(params['params']['head']['kernel']).max()) > 0
  params = jax.tree_util.tree_map_with_path(
      lambda path, x: jnp.zeros_like(x) if 'head' in str(path) else x,
      params)
  np.testing.assert_allclose(absolute.apply(params, tokens, queries)['tracks'],
                             0.5, atol=1e-6)
  with pytest.raises(ValueError, match='position_head'):
    readout.Readout(num_frames=T, position_head='polar').init(
        jax.random.key(2), tokens, queries)


def test_readout_config_selects_the_position_head():
  from configs import readout as readout_configs  # pylint: disable=g-import-not-at-top
  from vgmae_jax.readout import predict as readout_predict  # pylint: disable=g-import-not-at-top
  config = readout_configs.get_config('tiny,runlocal')
  assert config.readout.position_head == 'absolute'
  with config.unlocked():
    config.readout.position_head = 'offset'
  assert readout_predict.create_model(config).position_head == 'offset'


def test_sample_query_tokens_reads_the_token_grid_bilinearly():
  g = S // P
  rng = np.random.default_rng(0)
  tokens = rng.normal(size=(B, T, L, D)).astype(np.float32)
  grid = tokens.reshape(B, T, g, g, D)
  # On a patch centre: exactly that token, of the query's own frame.
  t, i, j = 2, 1, 2
  centre = np.asarray([[[t / (T - 1), (i + 0.5) / g, (j + 0.5) / g]]] * B,
                      np.float32)
  got = np.asarray(readout.sample_query_tokens(jnp.asarray(tokens),
                                               jnp.asarray(centre)))
  np.testing.assert_allclose(got[:, 0], grid[:, t, i, j], rtol=1e-6)
  # A quarter of the way to the next patch in x and half-way in y.
  q = np.asarray([[[t / (T - 1), (i + 1.0) / g, (j + 0.75) / g]]] * B,
                 np.float32)
  want = 0.5 * (0.75 * grid[:, t, i, j] + 0.25 * grid[:, t, i, j + 1]) + 0.5 * (
      0.75 * grid[:, t, i + 1, j] + 0.25 * grid[:, t, i + 1, j + 1])
  got = np.asarray(readout.sample_query_tokens(jnp.asarray(tokens),
                                               jnp.asarray(q)))
  np.testing.assert_allclose(got[:, 0], want, rtol=1e-5, atol=1e-6)
  # Outside the centres (image corner): the edge patch.
  corner = np.zeros((B, 1, 3), np.float32)
  got = np.asarray(readout.sample_query_tokens(jnp.asarray(tokens),
                                               jnp.asarray(corner)))
  np.testing.assert_allclose(got[:, 0], grid[:, 0, 0, 0], rtol=1e-6)


def test_more_blocks_and_query_tokens_keep_the_one_block_names():
  """Extra blocks add names without renaming block 0; query_token adds one
  path from the token under the query.

  Would catch: renamed block-0 parameters (one-block checkpoints stop
  loading); a query-token projection that is not added, reads the wrong
  frame or patch, or changes anything else in the head.
  """
  tokens = jax.random.normal(jax.random.key(0), (B, T, L, D))
  queries = jax.random.uniform(jax.random.key(1), (B, Q, 3))
  base = readout.Readout(num_frames=T).init(jax.random.key(2), tokens, queries)
  wide = readout.Readout(num_frames=T, num_blocks=3, query_token=True).init(
      jax.random.key(2), tokens, queries)
  names = set(base['params'])
  assert names < set(wide['params'])  # one-block checkpoints load unchanged
  assert set(wide['params']) - names == {
      'query_token_proj', 'query_norm_1', 'cross_attention_1', 'mlp_1',
      'mlp_norm_1', 'query_norm_2', 'cross_attention_2', 'mlp_2',
      'mlp_norm_2'}
  out = readout.Readout(num_frames=T, num_blocks=3, query_token=True).apply(
      wide, tokens, queries)
  assert out['tracks'].shape == (B, Q, T, 2)
  # With query_token the output depends on the token under the query. The
  # bump is a random direction (a constant added to every channel of a token
  # is removed by its LayerNorm, which left only float32 rounding to see).
  q = jnp.asarray([[[0.0, 0.5 / (S // P), 0.5 / (S // P)]]] * B)
  head = readout.Readout(num_frames=T, query_token=True)
  params = head.init(jax.random.key(3), tokens, q)
  bump = 3.0 * jax.random.normal(jax.random.key(9), (D,))
  bumped = tokens.at[:, 0, 0].add(bump)
  plain = readout.Readout(num_frames=T)
  p_plain = {'params': {k: v for k, v in params['params'].items()
                        if k != 'query_token_proj'}}

  def tracks(model, variables, x):
    return np.asarray(model.apply(variables, x, q)['tracks'])

  # Structure: with the query-token projection zeroed, the head IS the plain
  # head (bit for bit), so the projection is its only extra path.
  zeroed = jax.tree.map(jnp.zeros_like, params['params']['query_token_proj'])
  p_zeroed = {'params': {**params['params'], 'query_token_proj': zeroed}}
  for x in (tokens, bumped):
    np.testing.assert_array_equal(tracks(head, p_zeroed, x),
                                  tracks(plain, p_plain, x))
  # Effect: the bump under the query moves the prediction by far more than
  # float32 rounding (measured 0.32 of the frame), and by far more than the
  # same bump moves the plain head, which sees it only as one of T * L keys
  # (measured 0.0025).
  d_token = np.abs(tracks(head, params, bumped)
                   - tracks(head, params, tokens)).max()
  d_plain = np.abs(tracks(plain, p_plain, bumped)
                   - tracks(plain, p_plain, tokens)).max()
  assert d_token > 0.05 and d_token > 10 * d_plain, (d_token, d_plain)
  with pytest.raises(ValueError, match='num_blocks: expected >= 1, got 0'):
    readout.Readout(num_frames=T, num_blocks=0).init(
        jax.random.key(2), tokens, queries)


def test_frame_tokens_feed_each_frame_its_own_token_at_the_query():
  """frame_tokens: output frame t reads frame t's token at the query's (x, y).

  Would catch: the frame tokens sampled from the query's frame for every
  output frame (a bump on frame 2 would then move no frame, or every frame
  alike), sampled at the wrong patch, or an extra path besides
  'frame_token_proj'.
  """
  tokens = jax.random.normal(jax.random.key(0), (B, T, L, D))
  g = S // P
  # Query on frame 0 at patch (row 1, col 2)'s centre.
  q = jnp.asarray([[[0.0, 1.5 / g, 2.5 / g]]] * B)
  head = readout.Readout(num_frames=T, frame_tokens=True)
  params = head.init(jax.random.key(3), tokens, q)
  assert set(params['params']) - set(readout.Readout(num_frames=T).init(
      jax.random.key(3), tokens, q)['params']) == {'frame_token_proj'}
  bump = 3.0 * jax.random.normal(jax.random.key(9), (D,))

  def tracks(variables, x):
    return np.asarray(head.apply(variables, x, q)['tracks'])

  base = tracks(params, tokens)
  # A bump on frame 2's token under the query moves frame 2's output far
  # more than the other frames' (they see it only as one of T * L keys).
  moved = np.abs(tracks(params, tokens.at[:, 2, 1 * g + 2].add(bump))
                 - base).max(axis=(0, 1, 3))            # [T]
  others = np.delete(moved, 2)
  assert moved[2] > 0.05 and moved[2] > 10 * others.max(), moved
  # The same bump on a patch away from the query barely moves frame 2.
  far = np.abs(tracks(params, tokens.at[:, 2, 3 * g + 0].add(bump))
               - base).max(axis=(0, 1, 3))
  assert far[2] < moved[2] / 10, (far, moved)
  # With the projection zeroed the head is the plain head, bit for bit.
  zeroed = jax.tree.map(jnp.zeros_like, params['params']['frame_token_proj'])
  p_zeroed = {'params': {**params['params'], 'frame_token_proj': zeroed}}
  p_plain = {'params': {k: v for k, v in params['params'].items()
                        if k != 'frame_token_proj'}}
  np.testing.assert_array_equal(
      tracks(p_zeroed, tokens),
      np.asarray(readout.Readout(num_frames=T).apply(p_plain, tokens,
                                                     q)['tracks']))


def test_readout_config_passes_blocks_and_query_token():
  from configs import readout as readout_configs  # pylint: disable=g-import-not-at-top
  from vgmae_jax.readout import predict as readout_predict  # pylint: disable=g-import-not-at-top
  config = readout_configs.get_config('tiny,runlocal')
  model = readout_predict.create_model(config)
  assert model.num_blocks == 1 and not model.query_token and not model.frame_tokens  # the paper's
  with config.unlocked():
    config.readout.num_blocks = 2
    config.readout.query_token = True
    config.readout.frame_tokens = True
  model = readout_predict.create_model(config)
  assert model.num_blocks == 2 and model.query_token and model.frame_tokens
