"""TAP-Vid readers on small files written in the DAVIS / Kinetics formats."""
import io
import pickle

import numpy as np
import pytest
from PIL import Image

from vgmae_jax import safe_pickle
from vgmae_jax.evals import tapvid_datasets

T, H, W = 7, 16, 16


def _video(seed=0, num_frames=T):
  rng = np.random.default_rng(seed)
  video = rng.integers(0, 256, (num_frames, H, W, 3), dtype=np.uint8)
  video[0, 0, 0] = [0, 255, 0]
  return video


def _tracks():
  """4 tracks over 7 frames; queries are derived by hand in the tests.

  track 0: visible on 0..6;  track 1: visible on 5, 6 only;
  track 2: visible on 1..4 only (no frame multiple of 5); track 3: never.
  """
  occ = np.ones((4, T), bool)
  occ[0] = False
  occ[1, 5:] = False
  occ[2, 1:5] = False
  points = np.zeros((4, T, 2), np.float32)
  for n in range(4):
    for t in range(T):
      points[n, t] = [0.1 * n + 0.01 * t, 0.5 - 0.02 * t]  # (x, y) in [0, 1]
  return points, occ


def _davis_file(tmp_path, examples):
  path = tmp_path / 'tapvid_davis.pkl'
  with open(path, 'wb') as f:
    pickle.dump(examples, f)
  return str(path)


def _jpeg(frame):
  buf = io.BytesIO()
  Image.fromarray(frame).save(buf, format='JPEG', quality=95)
  return buf.getvalue()


def test_davis_strided(tmp_path):
  points, occ = _tracks()
  video = _video()
  path = _davis_file(tmp_path, {'bear': {'video': video, 'points': points,
                                         'occluded': occ}})
  (ex,) = list(tapvid_datasets.create_davis_dataset(path, 'strided',
                                                    resolution=None))
  assert ex['video_name'] == 'bear'
  assert ex['video'].shape == (1, T, H, W, 3)
  assert ex['video'].dtype == np.float32
  np.testing.assert_allclose(ex['video'][0, 0, 0, 0], [-1, 1, -1])
  np.testing.assert_allclose(ex['video'][0], video / 255 * 2 - 1, atol=1e-6)
  # Frame 0: track 0; frame 5: tracks 0 and 1 (ordered by frame, then track).
  np.testing.assert_array_equal(ex['trackgroup'], [[0, 0, 1]])
  px = points * [W, H]
  np.testing.assert_allclose(ex['query_points'][0], [
      [0, px[0, 0, 1], px[0, 0, 0]],
      [5, px[0, 5, 1], px[0, 5, 0]],
      [5, px[1, 5, 1], px[1, 5, 0]]], rtol=1e-6)
  np.testing.assert_allclose(ex['target_points'][0], px[[0, 0, 1]], rtol=1e-6)
  np.testing.assert_array_equal(ex['occluded'][0], occ[[0, 0, 1]])
  assert ex['query_points'].shape == (1, 3, 3)
  assert ex['target_points'].shape == (1, 3, T, 2)


def test_davis_first_and_resize(tmp_path):
  points, occ = _tracks()
  path = _davis_file(tmp_path, {'a': {'video': _video(), 'points': points,
                                      'occluded': occ},
                                'b': {'video': _video(1), 'points': points,
                                      'occluded': occ}})
  examples = list(tapvid_datasets.create_davis_dataset(
      path, 'first', resolution=(32, 48)))
  assert [e['video_name'] for e in examples] == ['a', 'b']
  ex = examples[0]
  assert ex['video'].shape == (1, T, 32, 48, 3)
  assert ex['video'].min() >= -1 and ex['video'].max() <= 1
  # Track 3 (never visible) dropped; first visible frames 0, 5, 1.
  px = points[:3] * [48, 32]  # scaled by (w, h) of the resized frames
  np.testing.assert_allclose(ex['query_points'][0], [
      [0, px[0, 0, 1], px[0, 0, 0]],
      [5, px[1, 5, 1], px[1, 5, 0]],
      [1, px[2, 1, 1], px[2, 1, 0]]], rtol=1e-6)
  np.testing.assert_allclose(ex['target_points'][0], px, rtol=1e-6)
  np.testing.assert_array_equal(ex['occluded'][0], occ[:3])
  assert 'trackgroup' not in ex


def test_default_resolution_is_256(tmp_path):
  points, occ = _tracks()
  path = _davis_file(tmp_path, {'a': {'video': _video(), 'points': points,
                                      'occluded': occ}})
  (ex,) = list(tapvid_datasets.create_davis_dataset(path))
  assert ex['video'].shape == (1, T, 256, 256, 3)
  np.testing.assert_allclose(ex['target_points'][0, 0], points[0] * 256,
                             rtol=1e-6)


def _write_kinetics(tmp_path):
  points, occ = _tracks()
  flat = np.full((T, H, W, 3), 100, np.uint8)
  flat[:, :, :, 2] = 200
  shard0 = [{'video': [_jpeg(f) for f in flat], 'points': points,
             'occluded': occ, 'video_id': 'abc'}]
  shard1 = [{'video': [_jpeg(f) for f in flat], 'points': points[:2],
             'occluded': occ[:2]}] * 2
  for i, shard in enumerate([shard0, shard1]):
    with open(tmp_path / f'{i}_of_2.pkl', 'wb') as f:
      pickle.dump(shard, f)
  return points, occ


def test_kinetics_shards_with_jpeg_frames(tmp_path):
  points, occ = _write_kinetics(tmp_path)
  examples = list(tapvid_datasets.create_kinetics_dataset(
      str(tmp_path), 'first', resolution=None))
  assert [e['video_name'] for e in examples] == ['abc', '1_of_2.pkl/0',
                                                 '1_of_2.pkl/1']
  ex = examples[0]
  assert ex['video'].shape == (1, T, H, W, 3)
  np.testing.assert_allclose(ex['video'][0, ..., 0], 100 / 255 * 2 - 1,
                             atol=0.03)  # JPEG is lossy
  np.testing.assert_allclose(ex['video'][0, ..., 2], 200 / 255 * 2 - 1,
                             atol=0.03)
  np.testing.assert_array_equal(ex['query_points'][0, :, 0], [0, 5, 1])
  assert examples[1]['query_points'].shape == (1, 2, 3)
  # A glob pattern and an explicit list give the same videos.
  by_glob = list(tapvid_datasets.create_kinetics_dataset(
      str(tmp_path / '*_of_2.pkl'), 'strided', resolution=(8, 8)))
  assert len(by_glob) == 3 and by_glob[0]['video'].shape == (1, T, 8, 8, 3)
  by_list = list(tapvid_datasets.create_kinetics_dataset(
      [str(tmp_path / '1_of_2.pkl')], 'strided', resolution=None))
  assert [e['video_name'] for e in by_list] == ['1_of_2.pkl/0',
                                                '1_of_2.pkl/1']
  np.testing.assert_array_equal(by_list[0]['trackgroup'], [[0, 0, 1]])


def test_synthetic_iterable():
  points, occ = _tracks()
  examples = [{'video': _video(), 'points': points, 'occluded': occ,
               'video_name': 'scene_7'},
              {'video': _video(2), 'points': points, 'occluded': occ}]
  out = list(tapvid_datasets.create_synthetic_dataset(
      iter(examples), 'strided', resolution=None))
  assert [e['video_name'] for e in out] == ['scene_7', 'synthetic/1']
  np.testing.assert_array_equal(out[1]['trackgroup'], [[0, 0, 1]])


def test_synthetic_eval_videos_are_the_eval_split_with_its_scene_options():
  from vgmae_jax.data import synthetic  # pylint: disable=g-import-not-at-top
  kwargs = dict(num_frames=3, resolution=16, num_points=5)
  panned = list(tapvid_datasets.synthetic_eval_videos(
      2, camera_pan=True, texture_scale=0.35, **kwargs))
  assert [v['video_name'] for v in panned] == ['synthetic_eval/0',
                                               'synthetic_eval/1']
  want = synthetic.generate_video(synthetic.split_seed('eval', 1),
                                  camera_pan=True, texture_scale=0.35,
                                  **kwargs)
  for key in ('video', 'points', 'occluded'):
    np.testing.assert_array_equal(panned[1][key], want[key])
  # The scene options reach the generator (a default scene differs).
  plain = next(tapvid_datasets.synthetic_eval_videos(1, **kwargs))
  assert not np.array_equal(plain['video'], panned[0]['video'])
  with pytest.raises(ValueError, match='num_videos: expected >= 0, got -1'):
    list(tapvid_datasets.synthetic_eval_videos(-1))
  # A later first video: the same videos by eval-split index.
  later = list(tapvid_datasets.synthetic_eval_videos(
      2, camera_pan=True, texture_scale=0.35, first_video=1, **kwargs))
  assert [v['video_name'] for v in later] == ['synthetic_eval/1',
                                              'synthetic_eval/2']
  np.testing.assert_array_equal(later[0]['video'], panned[1]['video'])
  with pytest.raises(ValueError, match='first_video: expected >= 0, got -2'):
    list(tapvid_datasets.synthetic_eval_videos(1, first_video=-2))


def test_kubric_random_queries_are_scaled(monkeypatch):
  from vgmae_jax.data import kubric  # pylint: disable=g-import-not-at-top
  points, occ = _tracks()

  def fake_tracks(data_dir, split, **kwargs):
    assert (data_dir, split, kwargs['num_tracks']) == ('/d', 'validation', 4)
    yield {'video': _video(), 'points': points, 'occluded': occ,
           'query_points': np.array([[3, 8.5, 4.5]] * 4, np.float32),
           'video_name': 'movi_0'}

  monkeypatch.setattr(kubric, 'create_kubric_tracks_dataset', fake_tracks)
  (ex,) = list(tapvid_datasets.create_kubric_dataset(
      '/d', num_tracks=4, resolution=(32, 64)))
  assert ex['video_name'] == 'movi_0'
  assert ex['video'].shape == (1, T, 32, 64, 3)
  # (t, y, x) pixels of 16x16 -> of 32 rows x 64 columns.
  np.testing.assert_allclose(ex['query_points'][0], [[3, 17, 18]] * 4)
  np.testing.assert_allclose(ex['target_points'][0], points * [64, 32],
                             rtol=1e-6)
  np.testing.assert_array_equal(ex['occluded'][0], occ)
  np.testing.assert_array_equal(ex['trackgroup'], [[0, 1, 2, 3]])
  (ex,) = list(tapvid_datasets.create_kubric_dataset(
      '/d', query_mode='first', num_tracks=4, resolution=None))
  np.testing.assert_array_equal(ex['query_points'][0, :, 0], [0, 5, 1])


def test_missing_files_raise(tmp_path):
  with pytest.raises(FileNotFoundError, match='not found'):
    list(tapvid_datasets.create_davis_dataset(str(tmp_path / 'nope.pkl')))
  with pytest.raises(FileNotFoundError, match='no TAP-Vid-Kinetics shards'):
    list(tapvid_datasets.create_kinetics_dataset(str(tmp_path)))
  with pytest.raises(FileNotFoundError, match='not found'):
    list(tapvid_datasets.create_kinetics_dataset([str(tmp_path / 'x.pkl')]))


def _bad(**changes):
  points, occ = _tracks()
  example = {'video': _video(), 'points': points, 'occluded': occ}
  example.update(changes)
  return {k: v for k, v in example.items() if v is not None}


@pytest.mark.parametrize('example, error, match', [
    (_bad(occluded=None), KeyError, "bear: missing key 'occluded'"),
    (_bad(video=_video().astype(np.float32)), ValueError,
     r"'video' must be uint8 \[T, H, W, 3\], got float32"),
    (_bad(video=_video()[..., 0]), ValueError, "'video' must be uint8"),
    (_bad(points=_tracks()[0][:, :5]), ValueError,
     r"'points' must be float \[N, T=7, 2\].*\(4, 5, 2\)"),
    (_bad(points=_tracks()[0].tolist()), ValueError,
     "'points' must be a numpy array, got list"),
    (_bad(occluded=_tracks()[1].astype(np.int32)), ValueError,
     r"'occluded' must be bool \[N, T\]"),
    (_bad(occluded=_tracks()[1][:2]), ValueError, "'occluded' must be bool"),
])
def test_malformed_davis_raises(tmp_path, example, error, match):
  path = _davis_file(tmp_path, {'bear': example})
  with pytest.raises(error, match=match):
    list(tapvid_datasets.create_davis_dataset(path, resolution=None))


def test_malformed_containers_raise(tmp_path):
  points, occ = _tracks()
  path = _davis_file(tmp_path, [{'video': _video()}])
  with pytest.raises(ValueError, match='must hold a dict'):
    list(tapvid_datasets.create_davis_dataset(path))
  bad = tmp_path / 'junk.pkl'
  bad.write_bytes(b'not a pickle')
  with pytest.raises(ValueError, match='not a readable pickle'):
    list(tapvid_datasets.create_davis_dataset(str(bad)))
  shard = [{'video': [b'\xff\xd8 not a jpeg'] * T, 'points': points,
            'occluded': occ}]
  with open(tmp_path / '0_of_1.pkl', 'wb') as f:
    pickle.dump(shard, f)
  with pytest.raises(ValueError, match='0_of_1.pkl/0: frame 0 is not a '
                     'decodable JPEG'):
    list(tapvid_datasets.create_kinetics_dataset(str(tmp_path)))
  with pytest.raises(ValueError, match='query_mode'):
    list(tapvid_datasets.create_synthetic_dataset(
        [{'video': _video(), 'points': points, 'occluded': occ}], 'q_first'))


def test_sampling_functions_directly():
  points, occ = _tracks()
  frames = np.zeros((T, 2, 2, 3), np.float32)
  first = tapvid_datasets.sample_queries_first(occ, points, frames)
  assert first['video'].shape == (1, T, 2, 2, 3)
  np.testing.assert_array_equal(first['query_points'][0, :, 0], [0, 5, 1])
  strided = tapvid_datasets.sample_queries_strided(occ, points, frames)
  np.testing.assert_array_equal(strided['query_points'][0, :, 0], [0, 5, 5])
  # Stride 2 queries frames 0, 2, 4, 6: track 0 on all four, track 1 on 6,
  # track 2 on 2 and 4 -> ordered by frame: 0:[0] 2:[0,2] 4:[0,2] 6:[0,1].
  s2 = tapvid_datasets.sample_queries_strided(occ, points, frames, 2)
  np.testing.assert_array_equal(s2['trackgroup'], [[0, 0, 2, 0, 2, 0, 1]])
  np.testing.assert_array_equal(s2['query_points'][0, :, 0],
                                [0, 2, 2, 4, 4, 6, 6])
  # No visible track at all: empty but well-shaped outputs.
  none = tapvid_datasets.sample_queries_first(np.ones((2, T), bool),
                                              points[:2], frames)
  assert none['query_points'].shape == (1, 0, 3)
  assert none['target_points'].shape == (1, 0, T, 2)


@pytest.mark.slow
def test_kubric_end_to_end_on_fake_movi_e(tmp_path):
  # pylint: disable-next=g-import-not-at-top
  from tests import test_kubric as fake_movi
  data_dir = fake_movi.write_fake_movi_e(tmp_path)
  (ex,) = list(tapvid_datasets.create_kubric_dataset(
      data_dir, 'validation', num_tracks=32, resolution=(64, 64)))
  assert ex['video_name'] == 'moving_box'
  assert ex['video'].shape == (1, fake_movi.T, 64, 64, 3)
  assert ex['query_points'].shape == (1, 32, 3)
  assert ex['target_points'].shape == (1, 32, fake_movi.T, 2)
  # Queries sit on their own track at the query frame (pixels of 64x64; the
  # 32x32 source pixel centres scale by 2).
  t = ex['query_points'][0, :, 0].astype(int)
  at_query = ex['target_points'][0, np.arange(32), t]
  np.testing.assert_allclose(at_query, ex['query_points'][0, :, :0:-1],
                             atol=0.02)
  assert not ex['occluded'][0, np.arange(32), t].any()


class _RunsACommand:
  """Unpickling this with plain `pickle.load` runs `touch <marker>`."""

  def __init__(self, marker):
    self.marker = marker

  def __reduce__(self):
    import os  # pylint: disable=g-import-not-at-top
    return os.system, (f'touch {self.marker}',)


def test_a_pickle_that_runs_a_command_is_refused_and_nothing_runs(tmp_path):
  """A DAVIS file / Kinetics shard holding an os.system call is refused.

  Would catch: `_load_pickle` going back to plain `pickle.load` (the marker
  file appears); a refusal that does not name the file or the global.
  """
  marker = tmp_path / 'ran'
  points, occ = _tracks()
  davis = _davis_file(tmp_path, {'bear': {
      'video': _video(), 'points': points, 'occluded': occ,
      'extra': _RunsACommand(marker)}})
  with pytest.raises(safe_pickle.RefusedPickle) as error:
    list(tapvid_datasets.create_davis_dataset(davis, resolution=None))
  message = str(error.value)
  assert '\n' not in message and davis in message, message
  assert 'posix.system' in message and 'nothing from the file was run' in (
      message), message
  shard = tmp_path / 'shards' / '0_of_1.pkl'
  shard.parent.mkdir()
  with open(shard, 'wb') as f:
    pickle.dump([{'video': [_jpeg(_video()[0])], 'points': points[:, :1],
                  'occluded': occ[:, :1], 'video_id': _RunsACommand(marker)}],
                f)
  with pytest.raises(safe_pickle.RefusedPickle, match='0_of_1.pkl'):
    list(tapvid_datasets.create_kinetics_dataset(str(shard.parent)))
  assert not marker.exists()


@pytest.mark.parametrize('protocol', [0, 2, 4, 5])
def test_real_layouts_load_under_every_protocol_and_numpy_1_names(
    tmp_path, protocol):
  """DAVIS (dict of dicts: uint8 video, float32 points, bool occluded) and
  Kinetics (list of dicts, 'video' a list of JPEG bytes) load through
  `safe_pickle` with the arrays intact, for pickles written by numpy 2 and
  (protocols 0 and 2, where the module path is text) by numpy 1.x, whose
  globals live in `numpy.core`.

  Would catch: an allow-list missing a global real TAP-Vid files use (the
  numpy 1.x `numpy.core.multiarray._reconstruct`, protocol 5's
  `_frombuffer`, dtype classes), or a loader that changes the values.
  """
  points, occ = _tracks()
  video = _video()
  data = pickle.dumps({'bear': {'video': video, 'points': points,
                                'occluded': occ}}, protocol=protocol)
  if protocol <= 2:
    assert b'numpy._core' in data
    data = data.replace(b'numpy._core', b'numpy.core')
  path = tmp_path / 'tapvid_davis.pkl'
  path.write_bytes(data)
  (ex,) = tapvid_datasets.create_davis_dataset(str(path), 'first',
                                               resolution=None)
  np.testing.assert_array_equal(ex['video'][0],
                                video.astype(np.float32) / 255 * 2 - 1)
  np.testing.assert_array_equal(ex['occluded'][0], occ[[0, 1, 2]])
  shard = [{'video': [_jpeg(f) for f in video], 'points': points,
            'occluded': occ, 'video_id': 'abc'}]
  (tmp_path / 'k').mkdir()
  (tmp_path / 'k' / '0_of_1.pkl').write_bytes(
      pickle.dumps(shard, protocol=protocol))
  (ex,) = tapvid_datasets.create_kinetics_dataset(str(tmp_path / 'k'),
                                                  'first', resolution=None)
  assert ex['video_name'] == 'abc' and ex['video'].shape == (1, T, H, W, 3)
