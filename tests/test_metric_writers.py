"""`metric_writers.json_safe` / `write_json`: the one JSON cleaner."""
import json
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
