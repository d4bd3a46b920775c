"""Tests for vgmae_jax.tools.gaussian_motion_probe (Gaussian motion vs true tracks)."""
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vgmae_jax import models
from vgmae_jax.models import vgmae
from vgmae_jax.tools import gaussian_motion_probe

import tiny_configs


def test_clip_motion_is_the_median_over_tracks_visible_at_both_ends():
  t = np.arange(5, dtype=np.float32)
  points = np.zeros((4, 5, 2), np.float32)
  points[:3] = np.stack([3. * t, -2. * t], -1) / 4 + 10.   # moves (3, -2)
  points[3] = np.stack([50. * t, 0. * t], -1)               # an outlier
  occluded = np.zeros((4, 5), bool)
  np.testing.assert_allclose(gaussian_motion_probe.clip_motion(points[:3], occluded[:3]),
                             [3., -2.], atol=1e-6)
  occluded[3, -1] = True  # the outlier is dropped: hidden at the end
  np.testing.assert_allclose(gaussian_motion_probe.clip_motion(points, occluded),
                             [3., -2.], atol=1e-6)
  assert np.all(np.isnan(gaussian_motion_probe.clip_motion(points, np.ones((4, 5),
                                                                  bool))))
  with pytest.raises(ValueError, match='occluded'):
    gaussian_motion_probe.clip_motion(points, occluded[:, :2])
  with pytest.raises(ValueError, match='points'):
    gaussian_motion_probe.clip_motion(points[..., :1], occluded)


def test_gaussian_motion_projects_world_shifts_to_pixels():
  cfg = tiny_configs.tiny_config().model      # 16x16, fov 90: fx = 8
  camera = vgmae.make_camera(cfg)
  rng = np.random.default_rng(0)
  means0 = np.concatenate([rng.uniform(-1, 1, (6, 2)), np.zeros((6, 1))], -1)
  shift = np.array([1.0, -0.5, 0.0])                        # world units
  means = jnp.asarray(np.stack([means0, means0 + shift]), jnp.float32)
  opacities = jnp.asarray(rng.uniform(0.2, 1, 6), jnp.float32)
  # Depth camera_tz = 8: one world unit is fx / 8 = 1 px.
  np.testing.assert_allclose(
      gaussian_motion_probe.gaussian_motion(means, opacities, camera),
      shift[:2] * camera.fx / cfg.camera_tz, rtol=1e-5)
  static = jnp.asarray(np.stack([means0, means0]), jnp.float32)
  np.testing.assert_allclose(
      gaussian_motion_probe.gaussian_motion(static, opacities, camera), 0., atol=1e-6)
  with pytest.raises(ValueError, match='means'):
    gaussian_motion_probe.gaussian_motion(means[0], opacities, camera)


def test_camera_share_is_the_fraction_of_motion_the_camera_explains():
  """Static Gaussians under a panning camera: share 1; Gaussians moving
  under a static camera: share 0; the pan plus an equal own motion of the
  Gaussians: 1 - |own|^2 / |pan + own|^2 = 0.75.

  Catches the share taken against the wrong reference (e.g. d_cam from the
  moved means) or with the camera ignored (every share would be 0)."""
  from vgmae_jax import render  # pylint: disable=g-import-not-at-top
  from vgmae_jax.models import camera_motion  # pylint: disable=g-import-not-at-top
  cfg = tiny_configs.tiny_config().model
  base = vgmae.make_camera(cfg)
  pose = jnp.zeros((2, 7)).at[1, 3].set(1.0)           # pan 1 world unit
  panning = camera_motion.cameras_from_pose(base, pose)
  rng = np.random.default_rng(0)
  means0 = np.concatenate([rng.uniform(-1, 1, (6, 2)), np.zeros((6, 1))], -1)
  opacities = jnp.ones(6)
  static = jnp.asarray(np.stack([means0, means0]), jnp.float32)
  np.testing.assert_allclose(
      gaussian_motion_probe.camera_share(static, opacities, panning), 1.0, atol=1e-6)
  moving = jnp.asarray(np.stack([means0, means0 + [1., 0., 0.]]), jnp.float32)
  np.testing.assert_allclose(
      gaussian_motion_probe.camera_share(moving, opacities, base), 0.0, atol=1e-6)
  np.testing.assert_allclose(
      gaussian_motion_probe.camera_share(moving, opacities, panning), 0.75, atol=1e-5)
  assert render.is_per_frame(panning)


def test_motion_fit_slope_and_error():
  target = np.array([[4., 1.], [-3., 2.], [np.nan, np.nan], [0., -5.]])
  fit = gaussian_motion_probe.motion_fit(0.5 * target, target)
  assert fit['slope'] == pytest.approx(0.5)
  norms = np.linalg.norm(target[[0, 1, 3]], axis=-1)
  assert fit['rms_error_px'] == pytest.approx(
      np.sqrt(np.mean((0.5 * norms)**2)))
  assert fit['mean_gt_motion_px'] == pytest.approx(norms.mean())
  assert gaussian_motion_probe.motion_fit(np.zeros((3, 2)), target[[0, 1, 3]])[
      'slope'] == 0.


def test_probe_runs_on_a_model():
  """Catches wrong PSNR-above-floor or ground-truth motion values, and
  missing checks of the clip length and stride."""
  config = tiny_configs.tiny_config()
  with config.unlocked():
    config.model.num_frames = 4
  model = models.create_model(config.model_name, config.model)
  video = jnp.zeros((1, 4, 16, 16, 3))
  params = tiny_configs.init_params(
      model, {'params': jax.random.PRNGKey(0), 'masking': jax.random.PRNGKey(1)},
      video, train=False)['params']
  result = gaussian_motion_probe.probe(model, params, config, num_clips=2,
                                       mask_ratios=(0.0, 0.5))
  assert set(result) == {0.0, 0.5}
  for r in result.values():
    assert r['psnr_minus_floor_per_frame'].shape == (4,)
    assert np.all(np.isfinite(r['psnr_minus_floor_per_frame']))
    # zero-initialised delta head: the Gaussians start static.
    assert r['slope'] == pytest.approx(0., abs=1e-6)
  # Values against a reference written here from the definitions: the
  # unmasked render's per-frame PSNR minus each clip's mean-colour PSNR,
  # averaged over clips, and the clips' mean first -> last ground-truth
  # motion (median over the tracks visible at both ends). Catches a wrong
  # frame slice or resize, an unclipped render, the floor of the wrong
  # axes, or the motion of other frames.
  from vgmae_jax.data import input_pipeline  # pylint: disable=g-import-not-at-top
  clips, motions = [], []
  for ex in input_pipeline.create_eval_tracks(config, 2, data_dir=''):
    video = ex['video'][:4]
    if video.shape[1:3] != (16, 16):  # antialiased, rounded to uint8
      video = np.clip(np.round(np.asarray(jax.image.resize(
          video.astype(np.float32), (4, 16, 16, 3), 'linear',
          antialias=True))), 0, 255).astype(np.uint8)
    clips.append(video.astype(np.float32) / 255.0)
    points = ex['points'][:, :4] * 16
    both = ~ex['occluded'][:, 0] & ~ex['occluded'][:, 3]
    motions.append(np.linalg.norm(np.median(
        points[both, 3] - points[both, 0], axis=0)))
  clips = np.stack(clips)
  out, _ = model.apply({'params': params}, jnp.asarray(clips), train=False,
                       mask_ratio=0.0,
                       rngs={'masking': jax.random.PRNGKey(0)})
  render = np.clip(np.asarray(out['render'], np.float64), 0, 1)
  psnr = -10 * np.log10(np.mean((render - clips)**2, axis=(2, 3, 4)))
  mean = clips.mean(axis=(1, 2, 3), keepdims=True)
  floor = -10 * np.log10(np.mean((mean - clips)**2, axis=(1, 2, 3, 4)))
  np.testing.assert_allclose(result[0.0]['psnr_minus_floor_per_frame'],
                             (psnr - floor[:, None]).mean(0), atol=0.02)
  assert result[0.0]['mean_gt_motion_px'] == pytest.approx(
      np.mean(motions), rel=1e-4)
  assert np.mean(motions) > 0.5  # the clips move: the check is not 0 == 0
  with config.unlocked():
    config.data.synthetic_num_frames = 3
  with pytest.raises(ValueError, match='synthetic_num_frames'):
    gaussian_motion_probe.probe(model, params, config, num_clips=1)
  with pytest.raises(ValueError, match='frame_stride: expected >= 1, got 0'):
    gaussian_motion_probe.probe(model, params, config, num_clips=1, frame_stride=0)


def test_probe_uses_the_training_clips_frame_stride(monkeypatch):
  from vgmae_jax.data import input_pipeline  # pylint: disable=g-import-not-at-top
  config = tiny_configs.tiny_config()
  with config.unlocked():
    config.model.num_frames = 2
    config.data.frame_stride = 3
  model = models.create_model(config.model_name, config.model)
  params = tiny_configs.init_params(
      model, {'params': jax.random.PRNGKey(0), 'masking': jax.random.PRNGKey(1)},
      jnp.zeros((1, 2, 16, 16, 3)), train=False)['params']
  seen = []
  real = gaussian_motion_probe.clip_motion
  monkeypatch.setattr(gaussian_motion_probe, 'clip_motion',
                      lambda p, o: seen.append(p) or real(p, o))
  want = next(iter(input_pipeline.create_eval_tracks(config, 1, data_dir='')))
  size = config.model.image_size
  for stride in (None, 1):
    seen.clear()
    gaussian_motion_probe.probe(model, params, config, num_clips=1, mask_ratios=(0.,),
                       frame_stride=stride)
    frames = [0, 3] if stride is None else [0, 1]
    np.testing.assert_allclose(seen[0], want['points'][:, frames] * size)


@pytest.mark.slow
def test_the_shipped_checkpoint_moves_its_gaussians_with_the_content():
  # The file configs/pretrain.py:tiny scores beside every demo run
  # (README "Shipped checkpoint"): it must load alone, be a model of the demo's
  # scenes, and its Gaussians must follow the held-out clips' motion.
  from configs import pretrain  # pylint: disable=g-import-not-at-top
  from vgmae_jax.evals import loading  # pylint: disable=g-import-not-at-top
  from vgmae_jax.evals import post_training  # pylint: disable=g-import-not-at-top
  demo = pretrain.get_config('tiny')
  path = post_training.resolve_pretrained(demo.track_eval.pretrained_checkpoint)
  assert path is not None and os.path.getsize(path) < 10 * 2**20
  config, model, params = loading.load_model(path)
  assert config.model.num_frames == 2 and config.data.frame_stride == 3
  for key in ('synthetic_resolution', 'synthetic_camera_pan',
              'synthetic_texture_scale'):
    assert config.data[key] == demo.data[key], key
  fit = gaussian_motion_probe.probe(model, params, config, num_clips=16,
                           mask_ratios=(0.0,))[0.0]
  assert fit['slope'] > 0.1, fit  # an untrained model gives 0 (test above)
