"""Tests for `evals.checkpoint_info` and `track_video`'s model line and
progress."""
import json
import os

import numpy as np

from configs import common
from configs import pretrain
from vgmae_jax.data import synthetic
from vgmae_jax.evals import checkpoint_info
from vgmae_jax.evals import loading
from vgmae_jax.tools import track_video
from vgmae_jax.tools import track_progress
from vgmae_jax.tracking import zero_shot

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_shipped_checkpoint_is_read_from_one_place():
  path = checkpoint_info.shipped_checkpoint()
  assert path.endswith(common.SHIPPED_CHECKPOINT) and os.path.isfile(path)
  # The demo scores the model of its own synthetic scenes beside each run.
  assert (pretrain.get_config('tiny').track_eval.pretrained_checkpoint
          == common.SYNTHETIC_CHECKPOINT)
  assert os.path.isfile(os.path.join(REPO, common.SYNTHETIC_CHECKPOINT))
  # ... and pictures the shipped one on held-out videos of its own data.
  assert (pretrain.get_config('tiny').track_eval.showcase_checkpoint
          == common.SHIPPED_CHECKPOINT)


def _sidecar(relative_npz):
  """The checkpoint's stored config, as loading reads it."""
  with open(os.path.join(REPO, relative_npz[:-4] + '.json')) as f:
    return loading.read_stored_config(json.load(f))


def test_describe_training_of_both_checkpoints_and_a_photo_config():
  synthetic_json = _sidecar(common.SYNTHETIC_CHECKPOINT)
  line = checkpoint_info.describe_training(synthetic_json)
  model, data = synthetic_json['model'], synthetic_json['data']
  size = model['image_size']
  assert line.startswith('synthetic videos')
  assert f'at {size}x{size}' in line
  assert f"{model['num_frames']}-frame windows" in line
  assert f"{synthetic_json['total_steps']} steps" in line
  if data['frame_stride'] != 1:
    assert f"frame stride {data['frame_stride']}" in line
  assert 'continued from' not in line and 'warping loss' not in line
  # The release: a photo fine-tune of the synthetic model with the warping
  # loss; the line says both.
  shipped = _sidecar(common.SHIPPED_CHECKPOINT)
  line = checkpoint_info.describe_training(shipped)
  assert line.startswith('real-photo videos'), line
  assert f"{shipped['data']['photo_num_train']} train videos" in line
  assert shipped['init_from'] in (common.PHOTOS_64_CHECKPOINT,
                                  common.PHOTOS_128_6K_CHECKPOINT,
                                  common.PHOTOS_128_12K_CHECKPOINT,
                                  common.PHOTOS_128_18K_CHECKPOINT)
  assert ('continued from ' + os.path.basename(shipped['init_from'])) in line
  assert f"at {shipped['model']['image_size']}x" in line
  assert f"warping loss x {shipped['model']['flow_loss_weight']:g}" in line
  config = pretrain.get_config('tiny')
  with config.unlocked():
    config.data.dataset = 'photos'
    config.model.image_size = 128
  line = checkpoint_info.describe_training(config)
  assert line.startswith('real-photo videos') and 'at 128x128' in line
  assert 'family' not in line and '=' not in line  # the 'rigid' defaults


def test_describe_training_names_the_video_family_and_its_changes():
  """A family other than 'rigid' and each generator argument set in place
  of the family's are named (a stored .json holds tuples as lists)."""
  config = pretrain.get_config('tiny,scene=photos')
  with config.unlocked():
    config.data.photo_family = 'occluders'
    config.data.photo_enter_leave = 0.5
    config.data.photo_num_sprites = (2, 5)
  line = checkpoint_info.describe_training(config)
  assert 'family occluders' in line, line
  assert 'num_sprites=2-5 enter_leave=0.5)' in line, line
  stored = json.loads(config.to_json())
  assert checkpoint_info.describe_training(stored) == line
  assert 'lighting' not in line  # None: the family's value, not named


def test_default_beta_follows_the_training_data():
  assert checkpoint_info.default_beta(
      _sidecar(common.SHIPPED_CHECKPOINT)) == 0.0
  assert checkpoint_info.default_beta(
      _sidecar(common.SYNTHETIC_CHECKPOINT)) == zero_shot.BETA == 0.3
  assert checkpoint_info.default_beta(
      pretrain.get_config('tiny,scene=photos')) == 0.0
  assert checkpoint_info.default_beta(pretrain.get_config('tiny')) == 0.3


def test_held_out_video_matches_the_training_data():
  config = pretrain.get_config('tiny')  # camera pan, texture scale 0.35
  video = checkpoint_info.held_out_video(config, 2, num_frames=3,
                                         resolution=16, num_points=4)
  expected = synthetic.generate_video(
      synthetic.split_seed('eval', 2), num_frames=3, resolution=16,
      num_points=4, camera_pan=True,
      texture_scale=config.data.synthetic_texture_scale)
  np.testing.assert_array_equal(video['video'], expected['video'])


def test_progress_on_long_videos_only():
  lines = []
  calls = []

  def predictor(clip):
    calls.append(clip)
    return {}

  wrapped = track_progress.with_progress(predictor, 40, 2, write=lines.append)
  total = 39  # windows of 2 frames sharing one frame
  for _ in range(total):
    wrapped(None)
  assert len(calls) == total
  assert lines and lines[-1].startswith(f'tracking: window {total}/{total}')
  assert 3 <= len(lines) <= 11
  assert track_progress.with_progress(predictor, 4, 2) is predictor
