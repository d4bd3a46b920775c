"""Kubric MOVi-E reader and track computation on a tiny fake MOVi-E.

The fake dataset has the real MOVi-E feature structure and is written as a
prepared tfds dataset named movi_e/256x256 (32x32 frames); the reader restores
the builder from those files, as it does with the real data. Scenes are ray
cast here, independently of `vgmae_jax.data.kubric`: a static floor (z = 0)
and one box 2 x 2 wide and 3 high, seen by a camera looking straight down from
z = 8 (4 px per world unit on the floor, 6.4 on the box top).
"""
import itertools

import numpy as np
import pytest

from vgmae_jax.data import kubric
from vgmae_jax.data import kubric_features
from vgmae_jax.data import kubric_tracks

H = W = 32
T = 8
FOCAL, SENSOR = 32.0, 32.0  # normalised focal 1: 32 px per unit at depth 1
BOX_SIZE = np.array([2.0, 2.0, 3.0])
CAM_Z = 8.0


def box_centre(scene, t):
  return np.array([-2.5 + scene['box_vx'] * t, 0.0, 1.5])


def camera_position(scene, t):
  return np.array([scene['cam_x0'] + scene['cam_vx'] * t, 0.0, CAM_Z])


def _ray_box(origin, dirs, centre, half):
  """Slab test: hit distance along unit `dirs` (inf if missed), face axis."""
  with np.errstate(divide='ignore', invalid='ignore'):
    t1 = (centre - half - origin) / dirs
    t2 = (centre + half - origin) / dirs
  t_near = np.minimum(t1, t2)
  t_far = np.maximum(t1, t2)
  enter = np.max(t_near, axis=-1)
  leave = np.min(t_far, axis=-1)
  hit = (enter <= leave) & (enter > 0)
  return np.where(hit, enter, np.inf), np.argmax(t_near, axis=-1)


def pixel_rays():
  """Unit world directions [H, W, 3] of pixel centres (camera looks down)."""
  jj, ii = np.meshgrid(np.arange(W), np.arange(H))
  u = (jj + 0.5) / W
  v = (ii + 0.5) / H
  fx = FOCAL / SENSOR
  d = np.stack([(u - 0.5) / fx, -(v - 0.5) / fx, -np.ones_like(u)], -1)
  return d / np.linalg.norm(d, axis=-1, keepdims=True)


def render_scene(scene, name):
  """One example in the MOVi-E feature structure."""
  rays = pixel_rays()
  half = BOX_SIZE / 2
  depth, seg, objc, normal, video, bboxes = [], [], [], [], [], []
  for t in range(T):
    origin = camera_position(scene, t)
    centre = box_centre(scene, t)
    t_box, axis = _ray_box(origin, rays, centre, half)
    t_floor = origin[2] / -rays[..., 2]
    on_box = t_box < t_floor
    dist = np.where(on_box, t_box, t_floor)
    hit = origin + rays * dist[..., None]
    local = (hit - centre) / BOX_SIZE
    n_box = np.eye(3)[axis] * np.sign(np.take_along_axis(
        local, axis[..., None], -1))
    n = np.where(on_box[..., None], n_box, [0.0, 0.0, 1.0])
    depth.append(dist)
    seg.append(on_box.astype(np.uint8))
    objc.append(np.where(on_box[..., None],
                         np.round((np.clip(local, -.5, .5) + .5) * 65535), 0))
    normal.append(np.round((n + 1) / 2 * 65535))
    video.append(np.where(on_box[..., None], [200, 30, 30], [40, 90, 160])
                 + 3 * t)
    bboxes.append(centre + BOX_SIZE * np.array(
        list(itertools.product([-.5, .5], [-.5, .5], [-.5, .5]))))
  depth = np.stack(depth)
  lo, hi = float(depth.min()), float(depth.max())
  depth_u16 = np.round((depth - lo) / (hi - lo) * 65535).astype(np.uint16)
  z3 = np.zeros((T, 3), np.float32)
  identity = np.tile(np.array([1.0, 0, 0, 0], np.float32), (T, 1))
  return {
      'metadata': {'video_name': name, 'width': W, 'height': H,
                   'num_frames': T, 'num_instances': 1,
                   'depth_range': np.array([lo, hi], np.float32),
                   'forward_flow_range': np.zeros(2, np.float32),
                   'backward_flow_range': np.zeros(2, np.float32)},
      'background': 'floor',
      'instances': [{
          'mass': 1.0, 'friction': 0.5, 'restitution': 0.5,
          'positions': np.stack([box_centre(scene, t) for t in range(T)]
                                ).astype(np.float32),
          'quaternions': identity, 'velocities': z3,
          'angular_velocities': z3,
          'bboxes_3d': np.stack(bboxes).astype(np.float32),
          'image_positions': np.zeros((T, 2), np.float32),
          'bboxes': [], 'bbox_frames': [],
          'visibility': np.sum(np.stack(seg), axis=(1, 2)).astype(np.uint16),
          'asset_id': 'box', 'category': 'Toys', 'scale': 1.0,
          'is_dynamic': True,
      }],
      'camera': {'focal_length': FOCAL, 'sensor_width': SENSOR,
                 'field_of_view': 2 * np.arctan(0.5 * SENSOR / FOCAL),
                 'positions': np.stack([camera_position(scene, t)
                                        for t in range(T)]).astype(np.float32),
                 'quaternions': identity},
      'events': {'collisions': []},
      'video': np.stack(video).astype(np.uint8),
      'segmentations': np.stack(seg)[..., None],
      'forward_flow': np.zeros((T, H, W, 2), np.uint16),
      'backward_flow': np.zeros((T, H, W, 2), np.uint16),
      'depth': depth_u16[..., None],
      'normal': np.stack(normal).astype(np.uint16),
      'object_coordinates': np.stack(objc).astype(np.uint16),
  }


MOVING_BOX = {'box_vx': 0.5, 'cam_x0': 0.0, 'cam_vx': 0.0}
MOVING_CAMERA = {'box_vx': 0.0, 'cam_x0': -1.0, 'cam_vx': 0.25}
SPLITS = {'train': [('moving_box', MOVING_BOX), ('moving_camera',
                                                 MOVING_CAMERA)],
          'validation': [('moving_box', MOVING_BOX)]}


def write_fake_movi_e(data_dir):
  """Writes a prepared tfds `movi_e/256x256` (32x32, 8 frames) to data_dir."""
  import tensorflow_datasets as tfds  # pylint: disable=g-import-not-at-top

  class MoviE(tfds.core.GeneratorBasedBuilder, skip_registration=True):
    VERSION = tfds.core.Version('1.0.0')
    BUILDER_CONFIGS = [tfds.core.BuilderConfig(name='256x256')]
    code_path = None  # no checksums file next to a test module

    def _info(self):
      return tfds.core.DatasetInfo(
          builder=self, features=kubric_features.movi_e_features(T, H, W))

    def _split_generators(self, dl_manager):
      return {split: self._generate_examples(split) for split in SPLITS}

    def _generate_examples(self, split):
      for name, scene in SPLITS[split]:
        yield name, render_scene(scene, name)

  MoviE.name = 'movi_e'
  MoviE(data_dir=str(data_dir)).download_and_prepare(
      download_config=tfds.download.DownloadConfig(
          try_download_gcs=False))
  return str(data_dir)


@pytest.fixture(scope='session')
def movi_dir(tmp_path_factory):
  return write_fake_movi_e(tmp_path_factory.mktemp('tfds'))


def _project(points, cam):
  """Independent pinhole projection for the downward camera at `cam`."""
  rel = points - cam
  return np.stack([W * (0.5 + rel[..., 0] / -rel[..., 2]),
                   H * (0.5 - rel[..., 1] / -rel[..., 2])], -1)


def _occluded_by_box(points, cam, centre, grow):
  """Does the segment camera->point cross the (grown) box? bool [...]."""
  d = points - cam
  length = np.linalg.norm(d, axis=-1)
  t_box, _ = _ray_box(cam, d / length[..., None], centre,
                      BOX_SIZE / 2 + grow)
  return t_box < length - 1e-6


def _tracks(movi_dir, split, **kwargs):
  return list(kubric.create_kubric_tracks_dataset(movi_dir, split, **kwargs))


def test_quaternion_and_projection_conventions():
  # (w, x, y, z) = rotation by 90 degrees about z: x -> y.
  q = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
  np.testing.assert_allclose(kubric_tracks.quaternion_to_matrix(q) @ [1, 0, 0],
                             [0, 1, 0], atol=1e-12)
  # That camera at z = 10 looking down (local -z) has its image x axis
  # (camera x) along world y and its up axis (camera y) along world -x: world
  # (0, 1, 0) is 1/10 right of the centre (fx = 1), world (1, 0, 0) 1/10
  # below it (image y grows downward).
  rot = kubric_tracks.quaternion_to_matrix(q)[None]
  pts = np.array([[[0.0, 1.0, 0.0]], [[1.0, 0.0, 0.0]], [[0, 0, 20.0]]])
  xy, front = kubric_tracks.project_to_raster(pts, rot, np.array([[0, 0, 10.0]]),
                                       1.0, 1.0, 100, 100)
  np.testing.assert_allclose(xy[:2, 0], [[60, 50], [50, 60]], atol=1e-9)
  np.testing.assert_array_equal(front[:, 0], [True, True, False])


def test_allocate_tracks_equal_shares_from_smallest():
  # Segments with 1000, 40, 0, 300 grid points, 20 tracks, cap 10%:
  # 40 -> want round(20/3)=7, cap 4 -> 4; 300 -> want 8, cap 30 -> 8;
  # 1000 -> want 8 -> 8. Total 20.
  np.testing.assert_array_equal(
      kubric_tracks.allocate_tracks(np.array([1000, 40, 0, 300]), 20, 0.1),
      [8, 4, 0, 8])


def test_moving_box_tracks(movi_dir):
  (ex,) = _tracks(movi_dir, 'validation', num_tracks=256, seed=3,
                  sampling_stride=1, max_sampled_frac=1.0)
  assert ex['video_name'] == 'moving_box'
  assert ex['video'].shape == (T, H, W, 3) and ex['video'].dtype == np.uint8
  assert ex['points'].shape == (256, T, 2) and ex['points'].dtype == np.float32
  assert ex['occluded'].shape == (256, T) and ex['occluded'].dtype == bool
  assert ex['query_reprojection_error'].max() < 1e-2
  seg = ex['segment_ids']
  # Equal shares per segment: the box (~15% of the pixels) gets about half.
  assert 80 < np.sum(seg == 1) < 176
  tracks = ex['points'] * [W, H]
  occ = ex['occluded']
  cam = camera_position(MOVING_BOX, 0)
  centres = np.stack([box_centre(MOVING_BOX, s) for s in range(T)])
  counts = {'front': 0, 'back': 0, 'back_occluded': 0, 'out': 0,
            'hidden': 0, 'visible': 0}
  for n in range(256):
    t, y, x = ex['query_points'][n]
    t = int(t)
    assert not occ[n, t]
    ray = pixel_rays()[int(y - 0.5), int(x - 0.5)]
    if seg[n] == 1:
      dist, axis = _ray_box(cam, ray, centres[t], BOX_SIZE / 2)
      point = cam + ray * dist
      # A rigid translation by (0.5 t, 0, 0) world units.
      path = point + np.outer(np.arange(T) - t, [0.5, 0, 0])
      expected = _project(path, cam)
      np.testing.assert_allclose(tracks[n], expected, atol=2e-3)
      normal = np.eye(3)[axis] * np.sign((point - centres[t])[axis])
      to_cam = cam - path
      cos = to_cam @ normal / np.linalg.norm(to_cam, axis=-1)
      inside = np.all((expected > 1) & (expected < W - 1), axis=-1)
      outside = np.any((expected < -1) | (expected > W + 1), axis=-1)
      front, back = inside & (cos > 0.2), inside & (cos < -0.2)
      np.testing.assert_array_equal(occ[n][front], False)
      np.testing.assert_array_equal(occ[n][outside], True)
      counts['front'] += front.sum()
      counts['out'] += outside.sum()
      counts['back'] += back.sum()
      counts['back_occluded'] += occ[n][back].sum()
    else:
      point = cam + ray * (cam[2] / -ray[2])
      np.testing.assert_allclose(tracks[n], np.tile([x, y], (T, 1)),
                                 atol=2e-3)
      # Occluded where the segment to the camera surely crosses the box
      # (0.4 units = 1.6-2.6 px of margin), visible where it surely misses.
      sure_hidden = _occluded_by_box(point, cam, centres, -0.4)
      sure_visible = ~_occluded_by_box(point, cam, centres, 0.4)
      np.testing.assert_array_equal(occ[n][sure_hidden], True)
      np.testing.assert_array_equal(occ[n][sure_visible], False)
      counts['hidden'] += sure_hidden.sum()
      counts['visible'] += sure_visible.sum()
  # Side faces that turn away from the camera as the box passes under it are
  # occluded (depth and normal tests); at least 90% of the clear cases.
  assert counts['back'] >= 10, counts
  assert counts['back_occluded'] >= 0.9 * counts['back'], counts
  for key in ('front', 'out', 'hidden', 'visible'):
    assert counts[key] >= 10, counts  # the checks above are not vacuous


def test_moving_camera_background_and_frame0_queries(movi_dir):
  examples = _tracks(movi_dir, 'train', num_tracks=16, query_frame0=True,
                     num_frames=6, sampling_stride=1, max_sampled_frac=1.0)
  (ex,) = [e for e in examples if e['video_name'] == 'moving_camera']
  assert ex['points'].shape == (16, 6, 2)
  np.testing.assert_array_equal(ex['query_points'][:, 0], 0)
  assert not ex['occluded'][:, 0].any()
  tracks = ex['points'] * [W, H]
  assert np.sum(ex['segment_ids'] == 0) >= 4
  for n in np.nonzero(ex['segment_ids'] == 0)[0]:
    # Static floor, camera moving +0.25 / frame at height 8 (4 px / unit):
    # the image moves -1 px / frame in x.
    _, y, x = ex['query_points'][n]
    expected = np.stack([x - np.arange(6), np.full(6, y)], -1)
    np.testing.assert_allclose(tracks[n], expected, atol=2e-3)


def test_default_sampling_is_deterministic(movi_dir):
  a = _tracks(movi_dir, 'validation', num_tracks=20, seed=1)[0]
  b = _tracks(movi_dir, 'validation', num_tracks=20, seed=1)[0]
  np.testing.assert_array_equal(a['query_points'], b['query_points'])
  np.testing.assert_array_equal(a['points'], b['points'])
  assert a['points'].shape == (20, T, 2)


def test_pretrain_dataset(movi_dir):
  ds = kubric.create_kubric_pretrain_dataset(movi_dir, 'train', num_frames=4,
                                             image_size=16, random_start=True)
  clips = list(ds.as_numpy_iterator())
  assert len(clips) == 2
  for clip in clips:
    assert set(clip) == {'video'}
    assert clip['video'].shape == (4, 16, 16, 3)
    assert clip['video'].dtype == np.uint8
  ds = kubric.create_kubric_pretrain_dataset(movi_dir, 'validation',
                                             num_frames=T, image_size=H)
  (clip,) = list(ds.as_numpy_iterator())
  np.testing.assert_array_equal(clip['video'],
                                render_scene(MOVING_BOX, 'x')['video'])
  with pytest.raises(ValueError, match='num_frames'):
    kubric.create_kubric_pretrain_dataset(movi_dir, 'train', num_frames=T + 1)


def test_missing_data_dir_is_a_clear_error(tmp_path):
  with pytest.raises(FileNotFoundError, match='movi_e/256x256'):
    kubric.create_kubric_pretrain_dataset(str(tmp_path / 'nowhere'))
