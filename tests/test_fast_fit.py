"""The test-time fit's speed levers: dense weights, Gauss-Newton, schedules,
coarse-to-fine, window groups and warm starts."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from test_flow_loss import grid_gaussians
from test_flow_loss import moving_clip
from test_flow_loss import SHIFT
from test_flow_loss import SIZE
from test_flow_loss import texture
from vgmae_jax import cli
from vgmae_jax import render
from vgmae_jax.evals import evaluator
from vgmae_jax.evals import protocols
from vgmae_jax.render import rendered_flow
from vgmae_jax.tools import track_progress
from vgmae_jax.tracking import fit_windows
from vgmae_jax.tracking import flow_fit
from vgmae_jax.tracking import flow_weights
from vgmae_jax.tracking import gauss_newton
from vgmae_jax.tracking import windows
from vgmae_jax.train import flow_loss

from configs import eval_tapvid


@pytest.fixture(scope='module')
def camera():
  return render.default_camera(height=SIZE, width=SIZE, fov_deg=90., tz=8.)


def jittered(camera, motion, seed=0, spread=0.6):
  """grid_gaussians moving by `motion` plus a random per-Gaussian offset
  (so a mix-up of Gaussians changes the flow)."""
  g = grid_gaussians(camera, np.zeros(2))
  rng = np.random.default_rng(seed)
  offsets = motion + rng.normal(0, spread, (1, 256, 2))
  g['means'] = flow_fit.window_means(g['means'], jnp.asarray(
      offsets, jnp.float32), camera)
  return g


def flow_error(means, g, camera):
  """Median |F_fwd^0 - SHIFT| (px) of the rendered flow over the centre."""
  flows = rendered_flow.flow_fields(means, g['scales'], g['quats'],
                                g['opacities'], camera)
  inner = np.asarray(flows[0, 8:24, 8:24, :2]).reshape(-1, 2)
  return float(np.median(np.linalg.norm(inner - SHIFT, axis=-1)))


def test_dense_weights_give_the_rendered_flow_and_loss(camera):
  """Catches pixel_weights columns in the wrong (depth) order, a wrong
  displacement layout, or warp_loss diverging from clip_flow_loss."""
  g = jittered(camera, SHIFT)
  uv, _ = render.project_points(g['means'], camera)
  weights = flow_weights.window_weights(g['means'], g, camera)
  flows = flow_weights.flows_from_weights(weights, uv, SIZE, SIZE)
  rendered = rendered_flow.flow_fields(g['means'], g['scales'], g['quats'],
                                   g['opacities'], camera)
  assert float(jnp.max(jnp.abs(rendered))) > 1.
  np.testing.assert_allclose(np.asarray(flows), np.asarray(rendered),
                             atol=2e-4)
  clip = moving_clip()
  np.testing.assert_allclose(
      float(flow_loss.warp_loss(clip, flows)),
      float(flow_loss.clip_flow_loss(clip, g, camera)), rtol=1e-5)


def test_gauss_newton_terms_are_the_loss_and_its_gradient(camera):
  """The solver's residuals, penalty and gradient are flow_loss's: a sign
  error, a missing direction or wrong weights would change them."""
  clip = moving_clip()
  g = jittered(camera, 0.5 * SHIFT)
  uv, _ = render.project_points(g['means'], camera)
  weights = flow_weights.window_weights(g['means'], g, camera)
  terms = gauss_newton.pair_terms(clip, weights, uv[1] - uv[0], SIZE, SIZE)
  norm = 3. * float(terms['count'])
  loss = float(flow_loss.clip_flow_loss(clip, g, camera))
  np.testing.assert_allclose(float(terms['loss']) / norm, loss, rtol=1e-5)
  grad = jax.grad(lambda o: flow_loss.clip_flow_loss(clip, dict(
      g, means=flow_fit.window_means(g['means'], o, camera)), camera))(
          jnp.zeros((1, 256, 2)))[0]
  scale = float(jnp.max(jnp.abs(grad)))
  assert scale > 0
  np.testing.assert_allclose(np.asarray(terms['b']) / norm,
                             np.asarray(grad), atol=2e-3 * scale)
  # H is symmetric positive semi-definite.
  h = np.asarray(terms['h']).reshape(512, 512)
  np.testing.assert_allclose(h, h.T, atol=1e-3 * np.abs(h).max())
  assert np.linalg.eigvalsh(h.astype(np.float64)).min() > -1e-3 * np.abs(
      h).max()


@pytest.mark.parametrize('kwargs, bound', [
    (dict(steps=10, solver='gauss_newton', weights_every=5), 0.1),
    (dict(steps=60, weights_every=5), 0.08),
    (dict(steps=30, lr=0.3, schedule='cosine'), 0.12),
    # Coarse level only: a wrong coarse-to-fine pixel scale (offsets not
    # multiplied by 2) would leave half the motion, an error of ~0.9 px.
    (dict(steps=0, coarse_steps=40), 0.3),
    (dict(steps=10, coarse_steps=20), 0.12),
])
def test_fit_settings_recover_a_known_motion(camera, kwargs, bound):
  """From standing still (flow error 1.84 px), each setting recovers the
  analytic (1.6, -0.9) px motion of the rendered flow."""
  g = grid_gaussians(camera, np.zeros(2))
  assert flow_error(g['means'], g, camera) > 1.8
  fitted = flow_fit.fit_window_motion(moving_clip(), g, camera, **kwargs)
  np.testing.assert_array_equal(np.asarray(fitted['means'][0]),
                                np.asarray(g['means'][0]))
  assert flow_error(fitted['means'], g, camera) < bound


def test_warm_start_uses_the_previous_windows_velocity_at_the_shared_frame(
    camera):
  """Window A's frames move by s1 then s2; window B starting at A's frame j
  must start with A's velocity arriving at j (s1 for j = 1, s2 for j = 2),
  applied t times in B's frame t; a wrong frame or sign fails."""
  s1, s2 = np.array([1.5, -0.5]), np.array([-0.8, 1.2])
  g = grid_gaussians(camera, np.zeros(2))
  base = g['means'][0]
  shift = lambda m, s: flow_fit.shift_means(m, jnp.asarray(
      np.broadcast_to(s, (256, 2)), jnp.float32), camera)
  prev = jnp.stack([base, shift(base, s1), shift(shift(base, s1), s2)])
  still = jnp.stack([base] * 3)  # window B predicted standing still
  inner = np.all(np.abs(np.asarray(render.project_points(base, camera)[0])
                        - SIZE / 2) < SIZE / 4, axis=-1)
  for shared, velocity in ((1, s1), (2, s2)):
    offsets = np.asarray(fit_windows.warm_start_offsets(
        prev, g, still, camera, jnp.asarray(shared)))
    for t in (1, 2):
      np.testing.assert_allclose(
          np.median(offsets[t - 1][inner], axis=0), t * velocity, atol=0.05)


def test_warm_start_recovers_a_known_motion_without_steps(camera):
  """Constant motion over frames 0, 1, 2: window A (0, 1) fitted, window B
  (1, 2) predicted standing still starts at A's motion (error 1.84 px cold)
  and a short warm fit beats the same cold one."""
  c = np.arange(SIZE) + 0.5
  x, y = np.meshgrid(c, c)
  frames = np.stack([texture(x - t * SHIFT[0], y - t * SHIFT[1])
                     for t in range(3)]).astype(np.float32)
  clips = jnp.asarray(np.stack([frames[:2], frames[1:]]))
  g = grid_gaussians(camera, np.zeros(2))
  batch = jax.tree.map(lambda a: jnp.stack([a, a]), g)
  fitted_a = flow_fit.fit_window_motion(clips[0], g, camera, steps=10,
                                        solver='gauss_newton')
  assert flow_error(fitted_a['means'], g, camera) < 0.1
  carry = {'means': fitted_a['means'], 'valid': jnp.asarray(True),
           **{k: g[k] for k in fit_windows.GEOMETRY_KEYS}}
  warm, _ = fit_windows.fit_windows_motion(
      clips[1:], jax.tree.map(lambda a: a[:1], batch), camera, steps=0,
      warm_start=True, carry=carry)
  assert flow_error(warm['means'][0], g, camera) < 0.15
  short = dict(steps=2, solver='gauss_newton')
  cold, _ = fit_windows.fit_windows_motion(clips, batch, camera, **short)
  warm, _ = fit_windows.fit_windows_motion(clips, batch, camera,
                                           warm_start=True, **short)
  # Window 0 has no predecessor: the same cold fit in both.
  np.testing.assert_allclose(np.asarray(warm['means'][0]),
                             np.asarray(cold['means'][0]), atol=1e-4)
  assert (flow_error(warm['means'][1], g, camera) <
          0.5 * flow_error(cold['means'][1], g, camera))


@pytest.mark.parametrize('kwargs', [
    dict(steps=4, weights_every=2),
    dict(steps=2, solver='gauss_newton', weights_every=1),
])
def test_batched_windows_match_one_at_a_time(camera, kwargs):
  """vmap over windows gives each window's own fit (a mix-up of windows or
  of their Gaussians moves points by pixels)."""
  clip = moving_clip()
  clips = jnp.stack([clip, jnp.roll(clip[::-1], 3, axis=2)])
  gs = []
  for seed, motion in enumerate((0.5 * SHIFT, -0.3 * SHIFT)):
    g = jittered(camera, motion, seed=seed)  # every 4th Gaussian, wider
    g = {k: v[..., ::4, :] if k in ('means', 'scales', 'quats') else v[::4]
         for k, v in g.items()}
    gs.append(dict(g, scales=2. * g['scales']))
  batch = jax.tree.map(lambda *a: jnp.stack(a), *gs)
  fitted, _ = fit_windows.fit_windows_motion(clips, batch, camera, **kwargs)
  moved = []
  for w in range(2):
    one = flow_fit.fit_window_motion(clips[w], gs[w], camera, **kwargs)
    uv_batch, _ = render.project_points(fitted['means'][w], camera)
    uv_one, _ = render.project_points(one['means'], camera)
    uv_start, _ = render.project_points(gs[w]['means'], camera)
    moved.append(float(jnp.max(jnp.abs(uv_one - uv_start))))
    np.testing.assert_allclose(np.asarray(uv_batch), np.asarray(uv_one),
                               atol=1e-2)
  assert min(moved) > 0.2  # the fits did move the Gaussians


def test_group_sizes():
  """Whole video in one call when it fits; else full groups and a last one
  padded to a power of two."""
  assert windows.group_sizes(23, 32) == [(23, 23)]
  assert windows.group_sizes(64, 32) == [(32, 32), (32, 32)]
  assert windows.group_sizes(70, 32) == [(32, 32), (32, 32), (6, 8)]
  assert windows.group_sizes(5, 1) == [(1, 1)] * 5
  with pytest.raises(ValueError, match='group_size: expected >= 1, got 0'):
    windows.group_sizes(5, 0)


@pytest.mark.slow
def test_grouped_tracking_matches_one_window_at_a_time():
  """Queries on several frames (forward and backward chains, cached and
  padded windows, a shifted last window): grouped prediction and fit give
  the per-window tracks, for the 4-frame tiny model."""
  from test_evaluate import tiny_model  # pylint: disable=g-import-not-at-top
  config, model, params = tiny_model()
  camera = render.default_camera(32, 32, config.model.camera_fov_deg,
                                 config.model.camera_tz)
  rng = np.random.default_rng(0)
  video = rng.random((12, 48, 48, 3)).astype(np.float32)  # windows 0,3,6,8
  queries = np.stack([rng.integers(0, 12, 20), rng.uniform(0, 48, 20),
                      rng.uniform(0, 48, 20)], -1).astype(np.float32)
  fit = dict(fit_steps=2, fit_solver='gauss_newton', fit_weights_every=1)
  one = protocols.make_gaussian_predictor(model, params, **fit)
  grouped = protocols.make_gaussian_predictor(model, params,
                                              fit_window_group=3, **fit)
  assert isinstance(grouped, windows.WindowGroupPredictor)
  want = windows.track_long_video(video, queries, one, camera, window=4)
  got = windows.track_long_video(video, queries, grouped, camera, window=4)
  np.testing.assert_allclose(got[0], want[0], atol=1e-2)
  np.testing.assert_array_equal(got[1], want[1])
  # The group predictor is also a one-window predictor.
  clip = windows.resize_video(jnp.asarray(video[:4]), height=32, width=32)
  np.testing.assert_allclose(np.asarray(grouped(clip)['means']),
                             np.asarray(one(clip)['means']), atol=1e-4)


@pytest.mark.parametrize('kwargs, message', [
    (dict(solver='newton'),
     "fit_solver: expected one of ('adam', 'gauss_newton'), got 'newton'"),
    (dict(schedule='cosine', solver='gauss_newton'),
     "fit_schedule: 'cosine' is an Adam rate schedule, got "
     "solver='gauss_newton' (use 'constant')"),
    (dict(weights_every=-1), 'fit_weights_every: expected >= 0, got -1'),
    (dict(coarse_steps=1.5),
     'fit_coarse_steps: expected an integer >= 0, got 1.5'),
    (dict(lr=0.), 'fit_lr: expected > 0, got 0.0'),
    (dict(window_group=0),
     'fit_window_group: expected an integer >= 1, got 0'),
    (dict(warm_start='yes'),
     "fit_warm_start: expected True or False, got 'yes'"),
    (dict(coarse_steps=4, camera=render.default_camera(15, 15)),
     'fit_coarse_steps: the coarse level needs a camera size divisible by '
     '2, got 15x15'),
])
def test_bad_fit_options_are_one_line(kwargs, message):
  """Each bad option names itself, what is expected and what was given."""
  kwargs = {'steps': 5, **kwargs}
  with pytest.raises(ValueError) as info:
    protocols.check_fit_options(**kwargs)
  assert str(info.value) == message


def test_bad_fit_option_in_the_eval_config_is_a_usage_error():
  """The evaluator refuses a bad fit field before loading anything."""
  config = eval_tapvid.get_config('dataset=synthetic')
  with config.unlocked():
    config.fit_solver = 'newton'
    config.trackers = 'zero_motion'
  with pytest.raises(cli.UsageError,
                     match="--config.fit_solver: expected one of"):
    evaluator.check_config(config)


def test_group_progress_reports_windows_and_time_left():
  """One line per group call on a 39-window video (groups of 8: 4 full
  and a last one of 7 padded to 8), ending at 39/39 with the time left."""
  lines, calls = [], []

  def predict_group(clips, shared, carry):
    calls.append(len(clips))
    return {}, carry

  group = windows.WindowGroupPredictor(predict_group, 8)
  wrapped = track_progress.with_progress(group, 40, 2, write=lines.append)
  assert isinstance(wrapped, windows.WindowGroupPredictor)
  assert wrapped.group_size == 8
  for count, padded in windows.group_sizes(39, 8):
    wrapped.predict_group([None] * padded, None, None)
  assert calls == [8, 8, 8, 8, 8]
  assert [line.split(' (')[0] for line in lines] == [
      f'tracking: windows {n}/39' for n in (8, 16, 24, 32, 39)]
  assert lines[-1].endswith('s, about 0 s left)')


@pytest.mark.slow
def test_bench_fit_runs():
  """benchmarks/bench_fit.py end to end on one short photo video."""
  from benchmarks import bench_fit  # pylint: disable=g-import-not-at-top
  rows = bench_fit.main(['--quick', '--settings=gn3_w3_warm_g32,gn10_w5'])
  assert set(rows) == {'gn3_w3_warm_g32', 'gn10_w5'}
  for row in rows.values():
    assert 0 < row['aj'][0] <= 100 and row['seconds'] > 0
