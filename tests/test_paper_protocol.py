"""The paper's windowed protocol on hand-built moving scenes.

Every point moves with its own constant velocity and each video frame
encodes its absolute frame index, so an oracle tracker can check what the
protocol hands it: it tracks perfectly only when the queries are the
ground truth at the first frame of the clip it was given, and only for the
first `score_frames` frames (after that it is 100 px off). Scoring an extra
frame per window, re-querying from the wrong window's ground truth, slicing
the wrong frames or starting windows off by one each change the numbers
below (mutations checked by hand against `protocols.run_paper_protocol`).
"""
import numpy as np
import pytest

from vgmae_jax.evals import protocols

T, SIZE, WINDOW, SCORE = 12, 64, 4, 3


def moving_example():
  """5 points, velocities differ per point; point 2 occluded at frame 4."""
  p0 = np.asarray([[10, 12], [30, 20], [20, 40], [45, 45], [8, 50]],
                  np.float32)
  v = np.asarray([[1, 0], [0, 1.5], [-1, 1], [0.5, -2], [2, 0.5]],
                 np.float32)
  frames = np.arange(T, dtype=np.float32)
  tracks = p0[:, None] + v[:, None] * frames[None, :, None]   # [Q, T, 2]
  occluded = np.zeros((len(p0), T), bool)
  occluded[2, 4] = True                # not queried in window [4, 8)
  video = np.broadcast_to(
      (frames / (T - 1) * 2 - 1)[:, None, None, None], (T, SIZE, SIZE, 3))
  queries = np.concatenate([np.zeros((len(p0), 1)), p0[:, ::-1]], -1)
  return {'video': np.asarray(video, np.float32)[None],
          'query_points': queries[None].astype(np.float32),
          'target_points': tracks[None], 'occluded': occluded[None],
          'video_name': 'moving'}, tracks


def oracle(gt_tracks, calls):
  """Perfect for SCORE frames iff queries = gt at the clip's first frame."""

  def track_fn(video, queries):
    first = int(round(float(video[0, 0, 0, 0]) * (T - 1)))
    calls.append((first, len(video), np.asarray(queries).copy()))
    out = np.full((len(queries), len(video), 2), -500.0, np.float32)
    for i, (t, y, x) in enumerate(queries):
      assert t == 0
      match = np.flatnonzero(np.abs(gt_tracks[:, first] - [x, y]).max(-1)
                             < 1e-3)
      if len(match) == 1:
        out[i] = gt_tracks[match[0], first:first + len(video)]
        out[i, SCORE:] += 100.0   # wrong beyond the scored frames
    return out, np.zeros(out.shape[:2], bool)

  return track_fn


def test_paper_protocol_on_moving_scene():
  example, tracks = moving_example()
  calls = []
  result = protocols.run_paper_protocol(example, oracle(tracks, calls),
                                        WINDOW, SCORE)
  # Three complete windows, each clip starting at its own window start.
  assert [(c[0], c[1]) for c in calls] == [(0, 4), (4, 4), (8, 4)]
  np.testing.assert_array_equal(
      result['window_start'], [0] * 5 + [4] * 4 + [8] * 5)
  # Each window is queried from its own first frame's ground truth.
  for (start, _, queries) in calls:
    keep = [q for q in range(5) if not (start == 4 and q == 2)]
    np.testing.assert_allclose(queries[:, 2:0:-1], tracks[keep, start])
  # The scored targets are frames start .. start + SCORE - 1.
  assert result['target_points'].shape == (14, SCORE, 2)
  np.testing.assert_allclose(result['target_points'][5:9],
                             tracks[[0, 1, 3, 4], 4:4 + SCORE])
  row = protocols.score(result)
  assert row['average_jaccard'] == 1.0
  assert row['average_pts_within_thresh'] == 1.0


def test_paper_protocol_scores_through_evaluate_examples():
  example, tracks = moving_example()
  evaluation = protocols.evaluate_examples(
      [example], {'oracle': oracle(tracks, [])}, protocol='paper',
      window=WINDOW, score_frames=SCORE)
  row = evaluation['rows']['oracle'][0]
  assert row['num_queries'] == 14
  assert row['average_jaccard'] == pytest.approx(1.0)
  # Zero motion is wrong on every moving point after the query frame.
  zero = protocols.evaluate_examples(
      [example], protocols.make_trackers(['zero_motion']), protocol='paper',
      window=WINDOW, score_frames=SCORE)['rows']['zero_motion'][0]
  assert zero['pts_within_1'] < 0.5


def test_incomplete_last_window_is_dropped():
  example, tracks = moving_example()
  cut = {k: (v[:, :10] if k in ('video',) else
             v[:, :, :10] if k in ('target_points', 'occluded') else v)
         for k, v in example.items()}
  calls = []
  result = protocols.run_paper_protocol(cut, oracle(tracks, calls), WINDOW,
                                        SCORE)
  assert [c[0] for c in calls] == [0, 4]    # [8, 10) is incomplete
  assert len(result['query_points']) == 9


def test_a_video_shorter_than_the_window_is_one_window():
  """A 3-frame video under a 4-frame window: one window of all 3 frames,
  queried at frame 0 and scored on min(score_frames, 3) frames, through
  `run_paper_protocol` and `evaluate_examples`.

  Would catch: dropping the max(T - k, 0) clamp of the window starts (no
  window at all: no queries, NaN metrics), cutting the clip to k frames
  past the video's end or scoring score_frames frames the video lacks
  (shape errors), or re-querying from another frame.
  """
  example, tracks = moving_example()
  short = {k: (v[:, :3] if k == 'video' else
               v[:, :, :3] if k in ('target_points', 'occluded') else v)
           for k, v in example.items()}
  calls = []
  result = protocols.run_paper_protocol(short, oracle(tracks, calls), WINDOW,
                                        SCORE + 1)
  assert [(c[0], c[1]) for c in calls] == [(0, 3)]
  np.testing.assert_allclose(calls[0][2][:, 2:0:-1], tracks[:, 0])
  assert result['target_points'].shape == (5, 3, 2)
  np.testing.assert_array_equal(result['window_start'], [0] * 5)
  np.testing.assert_allclose(result['target_points'], tracks[:, :3])
  row = protocols.evaluate_examples(
      [short], {'oracle': oracle(tracks, [])}, protocol='paper',
      window=WINDOW, score_frames=SCORE)['rows']['oracle'][0]
  assert row['num_queries'] == 5
  assert row['average_jaccard'] == pytest.approx(1.0)
