"""Video ops: numpy, eager TF and inside tf.data.map give the same result.

big_vision's pp tests run every op both eagerly and in a tf.data graph,
"because you'd be surprised how much these two differ".
"""
import jax
import numpy as np
import pytest
import tensorflow as tf

from vgmae_jax.data import transforms

VIDEO = np.random.default_rng(0).integers(0, 256, (6, 20, 28, 3),
                                          dtype=np.uint8)


def _in_tf_data(fn, video):
  ds = tf.data.Dataset.from_tensors(video).map(fn)
  return next(iter(ds)).numpy()


def _all_backends(fn, video=VIDEO):
  """(numpy, eager tf, tf.data.map) results of `fn`."""
  return (fn(video), fn(tf.constant(video)).numpy(),
          _in_tf_data(fn, tf.constant(video)))


DETERMINISTIC = {
    'temporal_sample': lambda v: transforms.temporal_sample(v, 3, 1, 2),
    'resize_down': lambda v: transforms.resize(v, (10, 9)),
    'resize_up_float': lambda v: transforms.resize(
        transforms.to_float(v), (33, 41)),
    'resize_short_side': lambda v: transforms.resize_short_side(v, 12),
    'resize_short_side_portrait': lambda v: transforms.resize_short_side(
        transforms.temporal_sample(v, 2, 0)[:, :, :11], 7),
    'center_crop': lambda v: transforms.center_crop(v, (9, 14)),
    'crop': lambda v: transforms.crop(v, 3, 5, 10, 12),
    'to_float': transforms.to_float,
    'chain': lambda v: transforms.to_float(transforms.center_crop(
        transforms.resize_short_side(transforms.temporal_sample(v, 4, 2), 16),
        16)),
}


@pytest.mark.parametrize('name', sorted(DETERMINISTIC))
def test_op_same_in_numpy_eager_and_tf_data(name):
  fn = DETERMINISTIC[name]
  np_out, eager, graph = _all_backends(fn)
  assert np_out.shape == eager.shape == graph.shape
  assert np_out.dtype == eager.dtype == graph.dtype
  np.testing.assert_array_equal(eager, graph)
  if np_out.dtype == np.uint8:  # rounding of float sums may differ by one
    assert np.abs(np_out.astype(int) - eager).max() <= 1
    assert (np_out != eager).mean() < 0.01
  elif name == 'chain':  # uint8 resize, then to_float: off by 1/255 at most
    np.testing.assert_allclose(np_out, eager, atol=1.01 / 255)
    assert (np_out != eager).mean() < 0.01
  else:
    np.testing.assert_allclose(np_out, eager, atol=1e-4 if 'resize' not in
                               name else 2e-5 * 255)


def test_op_values():
  np.testing.assert_array_equal(transforms.temporal_sample(VIDEO, 3, 1, 2),
                                VIDEO[[1, 3, 5]])
  assert transforms.resize_short_side(VIDEO, 10).shape == (6, 10, 14, 3)
  np.testing.assert_array_equal(transforms.center_crop(VIDEO, 10),
                                VIDEO[:, 5:15, 9:19])
  out = transforms.to_float(VIDEO)
  assert out.dtype == np.float32 and out.max() <= 1 and out.min() >= 0
  # Resizing keeps constant frames constant and linear ramps linear.
  flat = np.full((2, 12, 9, 3), 77, np.uint8)
  np.testing.assert_array_equal(transforms.resize(flat, (5, 31)), 77)
  ramp = np.broadcast_to(np.arange(40, dtype=np.float32)[None, None, :, None],
                         (1, 4, 40, 1))
  np.testing.assert_allclose(transforms.resize(ramp, (4, 10))[0, 0, 1:-1, 0],
                             np.arange(1, 9) * 4 + 1.5, atol=1e-4)
  assert transforms.resize(VIDEO, (20, 28)) is VIDEO


@pytest.mark.parametrize('size', [(10, 9), (37, 7), (5, 40), (1, 1),
                                  (36, 24), (80, 51), (74, 46)])
def test_numpy_resize_equals_jax_image_resize(size):
  """The host-side numpy resize is `jax.image.resize(antialias=True)`.

  Tolerance: 1e-5 absolute on float frames in [0, 1] (float32 sums), for
  downscales, upscales and mixed ones.
  """
  video = np.random.default_rng(1).random((2, 37, 23, 3)).astype(np.float32)
  want = jax.image.resize(video, (2, *size, 3), 'linear', antialias=True)
  np.testing.assert_allclose(transforms.resize(video, size), np.asarray(want),
                             atol=1e-5, rtol=0)


RANDOM = {
    'random_crop': lambda v, s: transforms.random_crop(v, (8, 9), s),
    'random_temporal_sample': lambda v, s: transforms.random_temporal_sample(
        v, 3, 2, s),
}


@pytest.mark.parametrize('name', sorted(RANDOM))
def test_random_op_eager_equals_tf_data_and_is_seeded(name):
  fn = RANDOM[name]
  outs = []
  for seed in range(6):
    eager = fn(tf.constant(VIDEO), tf.constant([seed, 1])).numpy()
    graph = _in_tf_data(lambda v, s=seed: fn(v, tf.constant([s, 1])),
                        tf.constant(VIDEO))
    np.testing.assert_array_equal(eager, graph)
    np.testing.assert_array_equal(fn(VIDEO, (seed, 1)), fn(VIDEO, (seed, 1)))
    assert fn(VIDEO, (seed, 1)).shape == eager.shape
    outs.append(eager)
  assert len({o.tobytes() for o in outs}) > 1  # the seed matters


def test_bad_arguments_raise():
  with pytest.raises(ValueError, match='does not fit'):
    transforms.temporal_sample(VIDEO, 4, 0, 2)
  with pytest.raises(ValueError, match='does not fit'):
    transforms.center_crop(VIDEO, 21)
  with pytest.raises(ValueError, match=r'\[T, H, W, C\]'):
    transforms.crop(VIDEO[0], 0, 0, 2, 2)
  with pytest.raises(ValueError, match='size'):
    transforms.resize(VIDEO, (0, 3))


def _triangle(in_size, out_size):
  """Dense [out, in] antialiased bilinear weights (float64 reference)."""
  scale = in_size / out_size
  centre = (np.arange(out_size) + 0.5) * scale
  w = np.maximum(0, 1 - np.abs(np.arange(in_size)[None] + 0.5 -
                               centre[:, None]) / max(scale, 1))
  return w / w.sum(axis=1, keepdims=True)


@pytest.mark.parametrize('shape, size', [
    ((3, 24, 32, 3), 22),    # landscape, both axes resized (320x240 -> 224)
    ((2, 30, 17, 3), 9),     # portrait
    ((2, 16, 40, 3), 16),    # short side already the size: a plain crop
    ((2, 10, 12, 3), 30),    # upscale
    ((2, 20, 20, 3), 20),    # nothing to do
])
def test_resize_short_side_center_crop_is_the_composition(shape, size):
  """The fused op resizes only the kept square: bit for bit the composition
  for uint8, and within 1e-5 of a dense float64 reference for float."""
  rng = np.random.default_rng(1)
  video = rng.integers(0, 256, shape, dtype=np.uint8)
  fused = transforms.resize_short_side_center_crop(video, size)
  np.testing.assert_array_equal(fused, transforms.center_crop(
      transforms.resize_short_side(video, size), size))
  assert fused.dtype == np.uint8 and fused.flags.c_contiguous
  frames = rng.random(shape, dtype=np.float32)
  fused = transforms.resize_short_side_center_crop(frames, size)
  np.testing.assert_array_equal(fused, transforms.center_crop(
      transforms.resize_short_side(frames, size), size))
  new_h, new_w = transforms.resize_short_side(frames[:1], size).shape[1:3]
  dense = np.einsum('ih,jw,thwc->tijc', _triangle(shape[1], new_h),
                    _triangle(shape[2], new_w), frames.astype(np.float64))
  top, left = (new_h - size) // 2, (new_w - size) // 2
  np.testing.assert_allclose(fused, dense[:, top:top + size,
                                          left:left + size], atol=1e-5)


def test_resize_short_side_center_crop_bad_size():
  with pytest.raises(ValueError, match=r'^size must be >= 1, got 0$'):
    transforms.resize_short_side_center_crop(
        np.zeros((1, 4, 6, 3), np.uint8), 0)
