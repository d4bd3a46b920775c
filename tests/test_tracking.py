"""Tests for the zero-shot tracker, window chaining and baselines.

Scenes are built in pixel terms on a small camera (32 x 32, 90 degree FOV,
fx = 16, t_z = 8): a flat Gaussian is placed so that it projects to a given
pixel centre with a given pixel standard deviation at a given depth.
"""
import numpy as np
import pytest

from vgmae_jax import render
from vgmae_jax import tracking
from vgmae_jax.tracking import baselines
from vgmae_jax.tracking import windows
from vgmae_jax.tracking import zero_shot

SIZE = 32
CAMERA = render.default_camera(SIZE, SIZE)
FOCAL = SIZE / 2.0
TZ = 8.0


def blob(u, v, depth, sigma_px):
  """World mean and scale of a flat Gaussian at pixel (u, v), given depth."""
  x = (u - SIZE / 2) * depth / FOCAL
  y = (v - SIZE / 2) * depth / FOCAL
  s = sigma_px * depth / FOCAL
  return np.array([x, y, depth - TZ]), np.array([s, s, 1e-3])


def scene(tracks_px, depths, sigmas, opacities=None, min_gaussians=8):
  """Gaussians following pixel trajectories at fixed depths.

  Scenes with fewer than `min_gaussians` are padded with transparent
  Gaussians far outside the view (so the default top_k = 8 is valid).

  Args:
    tracks_px: [N, T, 2] (u, v) pixel centre of each Gaussian per frame.
    depths: [N] camera depths; sigmas: [N] pixel standard deviations.
    opacities: [N] or None (all 1).

  Returns:
    dict means [T, N, 3], scales [N, 3], quats [N, 4], opacities [N].
  """
  tracks_px = np.asarray(tracks_px, np.float64)
  opacities = (np.ones(len(tracks_px)) if opacities is None
               else np.asarray(opacities, np.float64))
  pad = max(min_gaussians - len(tracks_px), 0)
  if pad:
    far = np.full((pad,) + tracks_px.shape[1:], -500.0)
    tracks_px = np.concatenate([tracks_px, far], axis=0)
    depths = list(depths) + [8.0] * pad
    sigmas = list(sigmas) + [1.0] * pad
    opacities = np.concatenate([opacities, np.zeros(pad)])
  n, t = tracks_px.shape[:2]
  means = np.zeros((t, n, 3))
  scales = np.zeros((n, 3))
  for i in range(n):
    for f in range(t):
      means[f, i], scales[i] = blob(*tracks_px[i, f], depths[i], sigmas[i])
  quats = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
  return dict(means=means.astype(np.float32), scales=scales.astype(np.float32),
              quats=quats.astype(np.float32),
              opacities=opacities.astype(np.float32))


def stacked(centres, depth, sigma):
  """Two coincident layers per centre: opaque 'blobs' (mass ~ 1 at centre)."""
  centres = np.asarray(centres, np.float64)
  tracks = np.concatenate([centres, centres], axis=0)
  n = len(centres)
  depths = [depth] * n + [depth + 0.5] * n
  return tracks, depths, [sigma] * (2 * n)


def track(g, queries, **kw):
  """Runs the tracker with queries padded to 4 (fewer compilations)."""
  queries = np.asarray(queries, np.float32).reshape(-1, 3)
  padded = windows.pad_queries(queries, max(4, len(queries)), (0, 16, 16))
  tr, oc = tracking.track_zero_shot(g['means'], g['scales'], g['quats'],
                                    g['opacities'], CAMERA, padded, **kw)
  return np.asarray(tr)[:len(queries)], np.asarray(oc)[:len(queries)]


NUM_FRAMES = 7
VELOCITY = np.array([1.5, -1.0])


def translating_scene():
  centres0 = np.array([[8.5, 12.5], [20.5, 20.5], [14.5, 26.5]])
  t = np.arange(NUM_FRAMES)[None, :, None]
  traj = centres0[:, None, :] + t * VELOCITY  # [3, T, 2]
  tracks, depths, sigmas = stacked(traj, 8.0, 2.0)
  return centres0, scene(tracks, depths, sigmas)


def test_translation_forward_and_backward():
  centres0, g = translating_scene()
  t_q = np.array([0, 3, 6])
  xy_q = centres0 + t_q[:, None] * VELOCITY
  queries = np.stack([t_q, xy_q[:, 1], xy_q[:, 0]], axis=-1)
  tracks, occluded = track(g, queries)
  t = np.arange(NUM_FRAMES)
  expected = centres0[:, None, :] + t[None, :, None] * VELOCITY
  np.testing.assert_allclose(tracks, expected, atol=0.05)
  assert not occluded.any()
  # The query frame returns the query point itself.
  np.testing.assert_allclose(tracks[np.arange(3), t_q], xy_q, atol=1e-5)


def test_translation_both_flow_sources_agree():
  centres0, g = translating_scene()
  queries = [[2, 13.1, 9.3], [4, 18.0, 23.0]]
  a = track(g, queries, flow_source='render')
  b = track(g, queries, flow_source='weights')
  np.testing.assert_allclose(a[0], b[0], atol=1e-4)
  np.testing.assert_array_equal(a[1], b[1])
  del centres0


def test_occluder_passes_in_front():
  # A: static stacked blob at depth 8. B: large blob at depth 5 sweeping
  # right at 8 px / frame, centred on A at frame 3 only.
  num_frames = 7
  a_xy = np.array([16.5, 16.5])
  a_tracks, a_depths, a_sigmas = stacked(
      np.repeat(a_xy[None, None], num_frames, axis=1), 8.0, 1.5)
  b_traj = a_xy + np.stack([-24 + 8 * np.arange(num_frames),
                            np.zeros(num_frames)], -1)
  tracks = np.concatenate([a_tracks, b_traj[None]], axis=0)
  g = scene(tracks, a_depths + [5.0], a_sigmas + [2.0])
  out, occluded = track(g, [[0, a_xy[1], a_xy[0]]])
  np.testing.assert_array_equal(occluded[0], [0, 0, 0, 1, 0, 0, 0])
  np.testing.assert_allclose(out[0], np.repeat(a_xy[None], num_frames, 0),
                             atol=1e-3)
  # Queried on the occluder's frame from the other side: backward too.
  out, occluded = track(g, [[6, a_xy[1], a_xy[0]]])
  np.testing.assert_array_equal(occluded[0], [0, 0, 0, 1, 0, 0, 0])


def test_motion_out_of_the_image_is_occluded():
  num_frames = 7
  traj = np.stack([20.5 + 6 * np.arange(num_frames),
                   np.full(num_frames, 16.5)], -1)  # x: 20.5 ... 50.5
  tracks, depths, sigmas = stacked(traj[None], 8.0, 2.0)
  g = scene(tracks, depths, sigmas)
  out, occluded = track(g, [[0, 16.5, 20.5]])
  inside = traj[:, 0] <= SIZE
  np.testing.assert_array_equal(occluded[0], ~inside)
  np.testing.assert_allclose(out[0, inside], traj[inside], atol=0.05)


@pytest.mark.parametrize('tau_vis', [0.5, 0.0])
def test_zero_anchor_weight_keeps_position(tau_vis):
  # The query lies where no Gaussian contributes: every anchor weight is
  # exactly zero, the normalised proposal is 0/0. The point must stay put
  # (a literal implementation would jump towards the origin (0, 0)).
  _, g = translating_scene()
  query = [3, 2.0, 30.0]  # (t, y, x), far from all blobs.
  out, occluded = track(g, [query])
  assert np.isfinite(out).all()
  np.testing.assert_allclose(out[0], np.tile([[30.0, 2.0]], (NUM_FRAMES, 1)),
                             atol=1e-6)
  # tau_vis = 0 with top_k = N is the pure flow-advection mode (beta = 0).
  out, occluded = track(g, [query], tau_vis=tau_vis,
                        beta=0.3 if tau_vis > 0 else 0.0)
  np.testing.assert_allclose(out[0], np.tile([[30.0, 2.0]], (NUM_FRAMES, 1)),
                             atol=1e-6)
  assert occluded.all() == (tau_vis > 0)


def random_scene(seed, n=8, num_frames=NUM_FRAMES):
  rng = np.random.default_rng(seed)
  start = rng.uniform(4, 28, (n, 1, 2))
  vel = rng.normal(0, 1.5, (n, 1, 2))
  traj = start + vel * np.arange(num_frames)[None, :, None]
  return scene(traj, rng.uniform(6, 10, n), rng.uniform(1.5, 4, n),
               rng.uniform(0.3, 1.0, n))


def np_bilinear(image, x, y):
  h, w = image.shape[:2]
  u = min(max(x - 0.5, 0.0), w - 1.0)
  v = min(max(y - 0.5, 0.0), h - 1.0)
  j0, i0 = min(int(np.floor(u)), w - 2), min(int(np.floor(v)), h - 2)
  fu, fv = u - j0, v - i0
  return ((1 - fv) * ((1 - fu) * image[i0, j0] + fu * image[i0, j0 + 1]) +
          fv * ((1 - fu) * image[i0 + 1, j0] + fu * image[i0 + 1, j0 + 1]))


def test_all_anchors_and_zero_threshold_is_pure_flow_advection():
  g = random_scene(0)
  num_frames, n = g['means'].shape[:2]
  uv = np.asarray(render.project_points(g['means'], CAMERA)[0], np.float64)
  flows_fwd, flows_bwd = [], []
  for t in range(num_frames):
    for flows, other in ((flows_fwd, t + 1), (flows_bwd, t - 1)):
      disp = (uv[other] - uv[t] if 0 <= other < num_frames
              else np.zeros_like(uv[t]))
      flows.append(np.asarray(render.render(
          g['means'][t], g['scales'], g['quats'], g['opacities'],
          disp.astype(np.float32), CAMERA, np.zeros(2, np.float32))['image']))
  queries = np.array([[0, 10.2, 12.7], [2, 20.0, 15.0], [6, 8.0, 25.0]])
  expected = np.zeros((len(queries), num_frames, 2))
  for q, (t0, y, x) in enumerate(queries):
    t0 = int(t0)
    expected[q, t0] = x, y
    for t in range(t0, num_frames - 1):
      expected[q, t + 1] = expected[q, t] + np_bilinear(flows_fwd[t],
                                                        *expected[q, t])
    for t in range(t0, 0, -1):
      expected[q, t - 1] = expected[q, t] + np_bilinear(flows_bwd[t],
                                                        *expected[q, t])
  # The paper's reduction is the explicit mode beta = 0 ...
  for source in ('render', 'weights'):
    out, occluded = track(g, queries, top_k=n, tau_vis=0.0, beta=0.0,
                          flow_source=source)
    np.testing.assert_allclose(out, expected, atol=1e-3)
    inside = ((expected >= 0) & (expected <= SIZE)).all(-1)
    np.testing.assert_array_equal(occluded, ~inside)
  # ... and k = n, tau_vis = 0 with beta != 0 is an error, not a silent
  # beta = 0.
  with pytest.raises(ValueError, match='pure flow-advection mode, which '
                     'needs beta = 0; got beta = 0.3'):
    track(g, queries, top_k=n, tau_vis=0.0, beta=0.3)


def reference_tracker(g, queries, top_k, tau_vis, beta):
  """Per-query, per-frame loop over the update rule, numpy (slow, clear)."""
  means = g['means']
  num_frames = means.shape[0]
  uv = np.asarray(render.project_points(means, CAMERA)[0], np.float64)

  def weights(t, p):
    return np.asarray(render.contribution_weights(
        means[t], g['scales'], g['quats'], g['opacities'], CAMERA,
        np.asarray([p], np.float32)))[0].astype(np.float64)

  tracks = np.zeros((len(queries), num_frames, 2))
  occluded = np.zeros((len(queries), num_frames), bool)
  for q, (t0, y, x) in enumerate(queries):
    t0 = int(t0)
    w0 = weights(t0, (x, y))
    anchors = np.argsort(-w0, kind='stable')[:top_k]
    anchors = anchors[w0[anchors] > 0]
    for step in (1, -1):
      p = np.array([x, y])
      t = t0
      while True:
        w = weights(t, p)
        mass = w[anchors].sum()
        tracks[q, t] = p
        inside = 0 <= p[0] <= SIZE and 0 <= p[1] <= SIZE
        occluded[q, t] = mass < tau_vis or not inside
        if not 0 <= t + step < num_frames:
          break
        disp = uv[t + step] - uv[t]
        advected = p + w @ disp
        if mass >= zero_shot.MIN_ANCHOR_MASS:
          proposal = (w[anchors] / mass) @ uv[t + step][anchors]
        else:
          proposal = advected if mass >= tau_vis else p
        p = ((1 - beta) * advected + beta * proposal if mass >= tau_vis
             else proposal)
        t += step
  return tracks, occluded


@pytest.mark.parametrize('seed', [1, 2])
def test_matches_per_query_reference_loop(seed):
  g = random_scene(seed)
  queries = np.array([[0, 10.2, 12.7], [2, 20.0, 15.0], [4, 8.0, 25.0],
                      [1, 16.0, 16.0]])
  expected_tracks, expected_occ = reference_tracker(g, queries, 3, 0.3, 0.3)
  out, occluded = track(g, queries, top_k=3, tau_vis=0.3, beta=0.3,
                        flow_source='weights')
  np.testing.assert_allclose(out, expected_tracks, atol=1e-3)
  np.testing.assert_array_equal(occluded, expected_occ)


@pytest.mark.parametrize('kwargs, match', [
    (dict(means=np.zeros((3, 4))), r'means must have shape \[T, N, 3\]'),
    (dict(scales=np.zeros((5, 3))), r'scales must have shape \[N, 3\] = '
     r'\[4, 3\], got \(5, 3\)'),
    (dict(quats=np.zeros((4, 3))), 'quats'),
    (dict(opacities=np.zeros((4, 1))), 'opacities'),
    (dict(query_points=np.zeros((2, 2))), r'query_points must have shape '
     r'\[Q, 3\]'),
    (dict(query_points=np.array([[3.0, 1.0, 1.0]])), r'query_points\[:, 0\]'),
    (dict(top_k=5), r'top_k must be in \[1, N\] = \[1, 4\], got 5'),
    (dict(top_k=0), 'top_k'),
    (dict(tau_vis=-0.1), 'tau_vis'),
    (dict(beta=1.5), r'beta must be in \[0, 1\], got 1.5'),
    (dict(flow_source='magic'), 'flow_source'),
    (dict(camera='not a camera'), 'camera'),
])
def test_bad_inputs(kwargs, match):
  args = dict(means=np.zeros((3, 4, 3)), scales=np.ones((4, 3)),
              quats=np.tile([1.0, 0, 0, 0], (4, 1)), opacities=np.ones(4),
              camera=CAMERA, query_points=np.zeros((2, 3)))
  keywords = {'top_k': 2}
  for key, value in kwargs.items():
    (args if key in args else keywords)[key] = value
  with pytest.raises(ValueError, match=match):
    tracking.track_zero_shot(*args.values(), **keywords)


def test_no_queries():
  _, g = translating_scene()
  tracks, occluded = tracking.track_zero_shot(
      g['means'], g['scales'], g['quats'], g['opacities'], CAMERA,
      np.zeros((0, 3)))
  assert tracks.shape == (0, NUM_FRAMES, 2) and occluded.shape == (0,
                                                                   NUM_FRAMES)


def test_zero_motion_baseline():
  tracks, occluded = baselines.track_zero_motion([[2, 5.0, 7.0]], 4)
  np.testing.assert_array_equal(tracks, np.tile([[[7.0, 5.0]]], (1, 4, 1)))
  assert not occluded.any() and occluded.shape == (1, 4)
  with pytest.raises(ValueError, match='query_points'):
    baselines.track_zero_motion(np.zeros((2, 2)), 4)


# ------------------------------------------------------------------ windows


@pytest.mark.parametrize('num_frames, window, expected', [
    (31, 16, [0, 15]), (30, 16, [0, 14]), (16, 16, [0]), (10, 16, [0]),
    (20, 6, [0, 5, 10, 14]), (2, 2, [0]), (3, 2, [0, 1])])
def test_window_starts(num_frames, window, expected):
  starts = windows.window_starts(num_frames, window)
  assert starts == expected
  ends = [min(s + window, num_frames) - 1 for s in starts]
  assert ends[-1] == num_frames - 1
  assert all(s <= e for s, e in zip(starts[1:], ends[:-1]))  # overlap


def test_bucket_size():
  assert [windows.bucket_size(n) for n in (0, 1, 16, 17, 100)] == [
      16, 16, 16, 32, 128]


def test_long_video_chaining_follows_global_motion():
  """A 20-frame 64x64 video through 6-frame windows at 32x32 (model res).

  The fake model reads the global frame index encoded in the pixel values
  and returns the Gaussians of a scene translating by VELOCITY model pixels
  per frame, so every chained track must follow exactly, forwards and
  backwards, and come back at 64x64 scaled by 2.
  """
  num_frames, window, video_size = 20, 6, 64
  centres0 = np.array([[6.5, 20.5], [12.5, 28.5]])  # model pixels, frame 0
  velocity = np.array([0.75, -0.5])
  video = np.ones((num_frames, video_size, video_size, 3), np.float32)
  video *= (np.arange(num_frames) / 100.0)[:, None, None, None]
  calls = []

  def predict_gaussians(clip):
    assert clip.shape == (window, SIZE, SIZE, 3)
    frame_ids = np.round(np.asarray(clip)[:, 0, 0, 0] * 100).astype(int)
    calls.append(int(frame_ids[0]))
    traj = (centres0[:, None, :] + frame_ids[None, :, None] * velocity)
    return scene(*stacked(traj, 8.0, 2.0))

  t_q = np.array([0, 7, 19, 12])
  xy_model = centres0[[0, 1, 0, 1]] + t_q[:, None] * velocity
  xy_video = xy_model * video_size / SIZE
  queries = np.stack([t_q, xy_video[:, 1], xy_video[:, 0]], -1)
  tracks, occluded = windows.track_long_video(
      video, queries, predict_gaussians, CAMERA, window=window,
      flow_source='weights')
  t = np.arange(num_frames)[None, :, None]
  expected = (centres0[[0, 1, 0, 1]][:, None, :] + t * velocity) * 2
  np.testing.assert_allclose(tracks, expected, atol=0.1)
  assert not occluded.any()
  # Windows [0,5], [5,10], [10,15], [14,19]: forward pass predicts each once;
  # the backward pass reuses cached Gaussians.
  assert calls == [0, 5, 10, 14]


def test_long_video_short_clip_and_bad_inputs():
  video = np.zeros((3, 32, 32, 3), np.uint8)

  def predict_gaussians(clip):
    assert clip.shape[0] == 6
    return scene(*stacked(np.full((1, 6, 2), 16.5), 8.0, 2.0))

  tracks, occluded = windows.track_long_video(
      video, [[1, 16.5, 16.5]], predict_gaussians, CAMERA, window=6,
      flow_source='weights')
  assert tracks.shape == (1, 3, 2) and occluded.shape == (1, 3)
  np.testing.assert_allclose(tracks[0], np.full((3, 2), 16.5), atol=1e-3)
  with pytest.raises(ValueError, match='frames must have shape'):
    windows.track_long_video(video[0], [[0, 1, 1]], predict_gaussians,
                             CAMERA, window=6)
  with pytest.raises(ValueError, match=r'query_points\[:, 0\]'):
    windows.track_long_video(video, [[3, 1, 1]], predict_gaussians, CAMERA,
                             window=6)


def test_lowered_tracker_is_the_one_track_zero_shot_runs():
  centres0, g = translating_scene()
  queries = np.asarray([[0, 12.5, 8.5], [3, 17.5, 13.0], [6, 14.5, 29.0],
                        [1, 20.0, 20.0]], np.float32)
  args = (g['means'], g['scales'], g['quats'], g['opacities'], CAMERA,
          queries)
  compiled = zero_shot.lower_track_zero_shot(*args).compile()
  assert compiled.memory_analysis() is not None
  want = tracking.track_zero_shot(*args)
  got = compiled(*[np.asarray(a, np.float32) if isinstance(a, np.ndarray)
                   else a for a in args],
                 np.float32(zero_shot.TAU_VIS), np.float32(zero_shot.BETA))
  np.testing.assert_array_equal(np.asarray(got[0]), np.asarray(want[0]))
  np.testing.assert_array_equal(np.asarray(got[1]), np.asarray(want[1]))
  del centres0

