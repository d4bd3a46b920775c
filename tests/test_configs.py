"""Every configs/*.py builds and locks for each variant; overrides are checked.

Config files are discovered dynamically. The config-argument keys and their
defaults are recorded by wrapping the file's `common.parse_arg`; every boolean
key (e.g. `runlocal`) is also built switched on, and the string values listed
in KNOWN_VALUES are built for the files that have those keys.
"""
import glob
import os

from absl import flags
import ml_collections
from ml_collections import config_flags
import pytest

from vgmae_jax import config_files

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIG_FILES = sorted(
    p for p in glob.glob(os.path.join(ROOT, 'configs', '*.py'))
    if os.path.basename(p) not in ('__init__.py', 'common.py'))
# Values of config-argument keys, tried where a file declares the key.
KNOWN_VALUES = {
    'variant': ('tiny', 'base', 'large'),
    'model_name': ('vgmae', 'pixel_mae'),
}


def _module(path):
  return config_files.load_module(path)


def _arg_spec(module, monkeypatch):
  """The parse_arg spec (key -> default) that `module.get_config` uses."""
  seen = {}
  common = module.common  # the file's sibling configs/common.py
  real = common.parse_arg

  def recording(arg, lazy=False, **spec):
    if not seen:  # the file's own call (it may build other configs inside)
      seen.update(spec)
    return real(arg, lazy=lazy, **spec)

  monkeypatch.setattr(common, 'parse_arg', recording)
  module.get_config()
  monkeypatch.setattr(common, 'parse_arg', real)
  return seen


def _args_to_try(spec):
  args = [None]
  for key, default in spec.items():
    if isinstance(default, bool):
      args.append(f'{key}={not default}')
    for value in KNOWN_VALUES.get(key, ()):
      args.append(f'{key}={value}')
  return args


def test_config_files_found():
  names = [os.path.basename(p) for p in CONFIG_FILES]
  assert 'pretrain.py' in names, names


@pytest.mark.parametrize('path', CONFIG_FILES, ids=os.path.basename)
def test_config_builds_and_locks(path, monkeypatch):
  module = _module(path)
  assert module.__doc__, f'{path}: needs a module docstring with the command'
  spec = _arg_spec(module, monkeypatch)
  for arg in _args_to_try(spec):
    config = module.get_config(arg)
    assert isinstance(config, ml_collections.ConfigDict), arg
    assert config.is_locked, f'{path}:{arg} must end with config.lock()'
    with pytest.raises(AttributeError):
      config.surely_not_a_field = 1
    config.to_json_best_effort()  # stored in checkpoints as JSON
  with pytest.raises(ValueError):
    module.get_config('surely_not_a_key=1')


def test_pretrain_variants_differ_and_bad_variant_fails():
  from configs import pretrain  # pylint: disable=g-import-not-at-top
  tiny, base = pretrain.get_config('tiny'), pretrain.get_config('base')
  large = pretrain.get_config('variant=large,runlocal')
  assert tiny.model.variant == 'tiny' and base.model.variant == 'base'
  assert large.model.variant == 'large' and large.total_steps == 10
  assert base.lr == 1e-3 and base.weight_decay == 5e-2 and base.grad_clip == 2.0
  assert base.warmup_steps == 2000 and base.batch_size == 128
  with pytest.raises(ValueError, match='variant'):
    pretrain.get_config('huge')


def _parse(argv):
  flag_values = flags.FlagValues()
  config_flags.DEFINE_config_file('config', None, 'config file',
                                  flag_values=flag_values, lock_config=True,
                                  sys_argv=['prog'] + argv)
  flag_values(['prog'] + argv)
  return flag_values.config


def test_config_flag_overrides(monkeypatch):
  monkeypatch.chdir(ROOT)
  config = _parse(['--config=configs/pretrain.py:tiny',
                   '--config.total_steps=200', '--config.model.mask_ratio=0.9'])
  assert config.total_steps == 200 and config.model.mask_ratio == 0.9
  assert config.is_locked
  with pytest.raises(Exception, match='surely_not_a_field'):
    _parse(['--config=configs/pretrain.py:tiny',
            '--config.surely_not_a_field=1'])


def test_multihost_detection():
  # (vgmae_jax.main itself is not imported: its absl flags would clash with
  # other entry points imported by other tests in the same process.)
  from vgmae_jax.train import sharding  # pylint: disable=g-import-not-at-top
  detect = sharding.multihost_from_env
  assert not detect({})
  assert not detect({'SLURM_NTASKS': '1', 'SLURM_JOB_ID': '7'})
  assert detect({'SLURM_NTASKS': '4'})
  assert detect({'SLURM_NTASKS': '2(x2)'})
  assert detect({'OMPI_COMM_WORLD_SIZE': '16'})
  assert detect({'TPU_WORKER_HOSTNAMES': 'a,b,c,d'})
  assert not detect({'TPU_WORKER_HOSTNAMES': 'localhost'})
  assert detect({'JAX_COORDINATOR_ADDRESS': '10.0.0.1:1234'})


def test_configs_load_by_path_from_any_directory(tmp_path):
  """No `configs` package is needed: a config given by absolute path loads
  from another directory (as `python -m vgmae_jax.main --config=/abs/...`)."""
  import subprocess  # pylint: disable=g-import-not-at-top
  import sys  # pylint: disable=g-import-not-at-top
  path = os.path.join(ROOT, 'configs', 'readout.py')
  code = ('import sys; from vgmae_jax import config_files; '
          f'c = config_files.load_config({path + ":tiny"!r}); '
          "assert c.is_locked and 'configs' not in sys.modules, sys.modules")
  subprocess.run([sys.executable, '-c', code], check=True, cwd=str(tmp_path),
                 env={**os.environ, 'PYTHONPATH': ROOT})


def _leaves(tree, prefix=''):
  out = {}
  for key, value in tree.items():
    if isinstance(value, dict):
      out.update(_leaves(value, f'{prefix}{key}.'))
    else:
      out[f'{prefix}{key}'] = value
  return out


@pytest.mark.parametrize('name', sorted(
    os.path.basename(p)[:-5]
    for p in glob.glob(os.path.join(ROOT, 'pretrained', '*.json'))))
def test_shipped_checkpoint_config_is_its_recipe(name):
  """Each `pretrained/<name>.json`, read as loading reads it, equals what
  `configs/pretrain.py:<name>` builds: every shipped checkpoint is rebuilt
  by its named recipe with no extra flag.

  Catches: a recipe that lost or changed a field the checkpoint was trained
  with, a changed default of a variant, an upgrade that reads a stored
  field with another value."""
  from configs import pretrain  # pylint: disable=g-import-not-at-top
  from vgmae_jax.evals import loading  # pylint: disable=g-import-not-at-top
  import json  # pylint: disable=g-import-not-at-top
  assert name in pretrain.RECIPES, (
      f'pretrained/{name}.npz has no recipe in configs/pretrain.py:RECIPES')
  with open(os.path.join(ROOT, 'pretrained', f'{name}.json')) as f:
    stored = loading.read_stored_config(json.load(f))
  built = _leaves(pretrain.get_config(name).to_dict())
  stored = _leaves(stored.to_dict())
  assert set(stored) == set(built)
  differ = {k: (stored[k], built[k]) for k in built if stored[k] != built[k]}
  assert not differ, f'pretrained/{name}.json (stored, recipe): {differ}'


def test_recipe_is_its_variant_plus_its_changes():
  """A recipe builds its variant and scene with exactly its listed changes
  (so the list in configs/pretrain.py is the whole difference)."""
  from configs import pretrain  # pylint: disable=g-import-not-at-top
  for name, recipe in pretrain.RECIPES.items():
    base = _leaves(pretrain.get_config(
        f'{recipe.variant},scene={recipe.scene}').to_dict())
    built = _leaves(pretrain.get_config(name).to_dict())
    changed = {k for k in built if built[k] != base[k]}
    assert changed == {k for k, v in recipe.changes.items() if base[k] != v}
    assert pretrain.get_config(f'{name},runlocal').total_steps == 10
  with pytest.raises(ValueError, match="recipe 'tiny_2frame' sets scene"):
    pretrain.get_config('tiny_2frame,scene=photos')


def test_stored_configs_upgrade_in_one_place():
  """`loading.read_stored_config`: fields a stored config predates take
  their defaults, the decoder priors move under model.priors, deleted
  options are dropped when they held the one value this code reproduces
  and refused otherwise, unknown fields are refused."""
  from configs import pretrain  # pylint: disable=g-import-not-at-top
  from vgmae_jax.evals import loading  # pylint: disable=g-import-not-at-top
  fresh = pretrain.get_config('tiny').to_dict()
  old = pretrain.get_config('tiny').to_dict()
  priors = old['model'].pop('priors')
  old['model'].update(priors, head_centering=False, scale_min=0.0)
  old['data']['random_flip'] = True  # training only: dropped
  del old['model']['camera_motion'], old['grad_accum_steps']
  config = loading.read_stored_config(old)
  assert _leaves(config.to_dict()) == _leaves(fresh)
  old['model']['head_centering'] = True
  with pytest.raises(ValueError, match='model.head_centering=True'):
    loading.read_stored_config(old)
  old['model']['head_centering'] = False
  old['model']['surely_new'] = 1
  with pytest.raises(ValueError, match='does not know:.*model.surely_new'):
    loading.read_stored_config(old)


def test_camera_and_budget_options_of_every_variant():
  """`:<variant>,camera=pose,gaussians=N` sets exactly the two model fields
  (the paper's two limitations as options), at every size; defaults keep
  the variant's own; a bad value is one line naming the option.

  Catches: an option that is parsed but not applied, one that also
  changes another field, or a variant that ignores it."""
  from configs import pretrain  # pylint: disable=g-import-not-at-top
  for variant in pretrain.VARIANTS:
    plain = _leaves(pretrain.get_config(variant).to_dict())
    both = _leaves(pretrain.get_config(
        f'{variant},camera=pose,gaussians=1024').to_dict())
    differ = {k for k in plain if plain[k] != both[k]}
    assert differ == {'model.camera_motion', 'model.num_gaussians'}, variant
    assert both['model.camera_motion'] == 'pose'
    assert both['model.num_gaussians'] == 1024
    assert plain['model.camera_motion'] == 'none'
  with pytest.raises(ValueError, match='config argument camera: expected '
                     r"one of \('none', 'pose'\), got 'yes'"):
    pretrain.get_config('tiny,camera=yes')
  with pytest.raises(ValueError, match='config argument gaussians'):
    pretrain.get_config('tiny,gaussians=-3')
  for variant in pretrain.VARIANTS:
    plain = _leaves(pretrain.get_config(variant).to_dict())
    grouped = _leaves(pretrain.get_config(
        f'{variant},gaussians=1024,per_query=4').to_dict())
    assert {k for k in plain if plain[k] != grouped[k]} == {
        'model.num_gaussians', 'model.gaussians_per_query'}, variant
    assert grouped['model.gaussians_per_query'] == 4
