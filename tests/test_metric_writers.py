"""`metric_writers.json_safe` / `write_json`: the one JSON cleaner."""
import json
import os
import math

import jax.numpy as jnp
import numpy as np

from vgmae_jax.train import metric_writers


def test_json_safe_cleans_numpy_jax_and_non_finite_values():
  value = {'a': np.float32(0.5), 'b': (np.int64(3), float('nan')),
           'c': np.array([1.0, np.inf]), 'd': jnp.asarray(2.0),
           'e': {'f': -math.inf, 'g': np.bool_(True)}, 'h': 'text',
           'i': None}
  out = metric_writers.json_safe(value)
  assert out == {'a': 0.5, 'b': [3, 'nan'], 'c': [1.0, 'inf'], 'd': 2.0,
                 'e': {'f': '-inf', 'g': True}, 'h': 'text', 'i': None}
  json.dumps(out, allow_nan=False)  # strict JSON


def test_write_json_round_trips(tmp_path):
  path = str(tmp_path / 'x.json')
  metric_writers.write_json(path, {'loss': np.float64(1.5),
                                   'psnr': [np.float32(np.nan)]})
  assert json.load(open(path)) == {'loss': 1.5, 'psnr': ['nan']}


def _scalar_events(log_dir):
  """[(tag, step, float32 value, plugin name)] of the event files in log_dir."""
  import tensorflow as tf  # pylint: disable=g-import-not-at-top
  out = []
  for name in sorted(os.listdir(log_dir)):
    for event in tf.compat.v1.train.summary_iterator(
        os.path.join(log_dir, name)):
      for v in event.summary.value:
        value = tf.make_ndarray(v.tensor)
        assert value.shape == () and value.dtype == np.float32, v
        out.append((v.tag, event.step, float(value),
                    v.metadata.plugin_data.plugin_name))
  return out


def test_tensorboard_scalars_round_trip(tmp_path):
  """Rows come back from the event files as float32 'scalars' summaries
  (what TensorBoard's scalar dashboard reads), tagged `prefix/key` unless the
  key has a '/', non-scalars skipped; the JSONL row keeps every value."""
  writer = metric_writers.MetricWriter(str(tmp_path))
  writer.write(1, {'loss': 0.25, 'lr': np.float32(1e-3),
                   'eval/psnr': jnp.asarray(21.5), 'hist': np.ones(3)})
  writer.write(2, {'loss': 1 / 3}, prefix='eval')
  writer.close()
  got = _scalar_events(str(tmp_path / 'tensorboard'))
  assert got == [('train/loss', 1, 0.25, 'scalars'),
                 ('train/lr', 1, float(np.float32(1e-3)), 'scalars'),
                 ('eval/psnr', 1, 21.5, 'scalars'),
                 ('eval/loss', 2, float(np.float32(1 / 3)), 'scalars')]
  rows = metric_writers.read_jsonl(str(tmp_path / 'metrics.jsonl'))
  assert rows[0]['step'] == 1 and rows[0]['hist'] == [1.0, 1.0, 1.0]
  assert rows[1] == {'step': 2, 'loss': 1 / 3}
