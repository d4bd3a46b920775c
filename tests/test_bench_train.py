"""benchmarks/bench_train.py with no flags measures what the configs train."""
from benchmarks import bench_train
from configs import pretrain


def test_no_flags_measure_each_configs_own_settings():
  """Catches a benchmark whose defaults override the config: it used to
  compile base with remat='none', no scan and XLA attention (31 GB of
  temporaries per clip) where configs/pretrain.py:base trains with full
  remat and a scanned decoder (about 1 GB)."""
  for variant in ('tiny', 'base', 'large'):
    want = pretrain.get_config(variant).model
    got = bench_train.size_config(variant).model
    assert (got.attention, got.remat, got.scan_layers) == (
        want.attention, want.remat, want.scan_layers), variant
  base = bench_train.size_config('base')
  assert (base.model.remat, base.model.scan_layers) == ('full', 'decoder')
  assert base.batch_size == 1


def test_flags_override_one_field_each():
  """Catches an override that leaks into the other fields or is ignored."""
  config = bench_train.size_config('base', remat='none', attention='xla',
                                   batch_size=2)
  assert (config.model.attention, config.model.remat) == ('xla', 'none')
  assert config.model.scan_layers == 'decoder'  # not named: the config's
  assert config.batch_size == 2
