"""The warping loss's options for real footage: the forward-backward
occlusion mask and the census photometric term (analytic cases)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests import test_flow_loss as plain
from vgmae_jax import render
from vgmae_jax.render import rendered_flow
from vgmae_jax.tracking import zero_shot
from vgmae_jax.train import flow_loss

SIZE = plain.SIZE
SHIFT = plain.SHIFT
CENSUS = flow_loss.FlowLossOptions(photometric='census')
MASKED = flow_loss.FlowLossOptions(occlusion_mask=True)


def _lit_clip(gain, offset):
  """moving_clip with frame 1 under a global gain and offset."""
  clip = plain.moving_clip()
  return clip.at[1].set(gain * clip[1] + offset)


@pytest.mark.parametrize('gain,offset', [(1.0, 0.0), (1.35, -0.12),
                                         (0.6, 0.2)])
def test_census_optimum_stays_at_the_motion_under_a_lighting_change(
    camera, gain, offset):
  """With frame 1 re-lit (gain, offset), the census loss is still lowest at
  the true motion among nearby motions, and its value there barely moves;
  the plain loss at the true motion grows by the lighting change itself.

  Catches a census of raw intensities instead of neighbour differences
  (the lighting term would return), a census compared at the wrong
  (unwarped) pixels, or the border not left out."""
  clip = _lit_clip(gain, offset)
  census = lambda m: float(flow_loss.clip_flow_loss(
      clip, plain.grid_gaussians(camera, m), camera, options=CENSUS))
  at_truth = census(SHIFT)
  for other in (0.5 * SHIFT, 1.5 * SHIFT, SHIFT + [0.6, 0.], SHIFT + [0., .6],
                SHIFT - [0.6, 0.], np.zeros(2)):
    assert census(other) > at_truth * 1.1, (other, census(other), at_truth)
  reference = float(flow_loss.clip_flow_loss(
      plain.moving_clip(), plain.grid_gaussians(camera, SHIFT), camera,
      options=CENSUS))
  np.testing.assert_allclose(at_truth, reference, rtol=0.35)
  charb = float(flow_loss.clip_flow_loss(
      clip, plain.grid_gaussians(camera, SHIFT), camera))
  charb_ref = float(flow_loss.clip_flow_loss(
      plain.moving_clip(), plain.grid_gaussians(camera, SHIFT), camera))
  if gain != 1.0:
    assert charb > 3 * charb_ref   # the plain loss sees the lighting change


def test_census_transform_is_neighbour_order():
  """The soft census of a flat image is zero and of a gain-changed image is
  nearly the original's (d / sqrt(0.81 + d^2) saturates at +-1).

  Catches a transform of intensities (a flat image would not give 0) or a
  wrong neighbourhood size."""
  flat = jnp.full((9, 9, 3), 0.4)
  t = flow_loss.census_transform(flat)
  assert t.shape == (9, 9, (2 * flow_loss.CENSUS_RADIUS + 1)**2 - 1)
  np.testing.assert_array_equal(t, 0.)
  img = plain.moving_clip()[0]
  a = flow_loss.census_transform(img)
  b = flow_loss.census_transform(1.4 * img - 0.1)
  assert float(jnp.mean(flow_loss.census_error(a, b))) < 0.5 * float(
      jnp.mean(flow_loss.census_error(a, flow_loss.census_transform(
          jnp.roll(img, 1, axis=1)))))


def _occluded_pair():
  """Frame 0 = texture, frame 1 = texture moved by SHIFT with a static
  occluder of another texture over rows/cols 8..15; the true flows: forward
  SHIFT everywhere (the background's motion), backward -SHIFT except on the
  occluder (0)."""
  clip = plain.moving_clip()
  c = np.arange(8) + 0.5
  x, y = np.meshgrid(c, c)
  stripes = 0.5 + 0.4 * np.sin(2 * np.pi * (x + 2 * y) / 5.)
  occluder = np.stack([stripes, 1 - stripes, 0.5 * stripes], -1)
  frame1 = clip[1].at[8:16, 8:16].set(jnp.asarray(occluder, jnp.float32))
  fwd = jnp.broadcast_to(jnp.asarray(SHIFT), (SIZE, SIZE, 2))
  bwd = jnp.broadcast_to(-jnp.asarray(SHIFT), (SIZE, SIZE, 2))
  bwd = bwd.at[8:16, 8:16].set(0.)
  return clip[0], frame1, fwd, bwd


def test_occlusion_mask_leaves_out_what_the_occluder_covers():
  """Pixels of frame 0 whose background is covered in frame 1 are marked
  occluded by the forward-backward check, the others are not, and the
  masked error at the true flow comes only from the interpolation of the
  visible part.

  Catches a check with the wrong sign (f - b), sampled at p instead of at
  p + F(p), or a mask that is not applied."""
  frame0, frame1, fwd, bwd = _occluded_pair()
  pixels = flow_loss.pixel_centres(SIZE, SIZE)
  visible = np.asarray(flow_loss.forward_backward_visible(fwd, bwd, pixels)
                       ).reshape(SIZE, SIZE)
  landed = np.asarray(pixels + fwd.reshape(-1, 2)).reshape(SIZE, SIZE, 2)
  covered = ((landed[..., 0] > 9) & (landed[..., 0] < 15) &
             (landed[..., 1] > 9) & (landed[..., 1] < 15))
  clear = ((landed[..., 0] < 7) | (landed[..., 0] > 17) |
           (landed[..., 1] < 7) | (landed[..., 1] > 17))
  assert not visible[covered].any()
  assert visible[clear].all()
  e_plain, n_plain = flow_loss.warp_error(frame0, frame1, fwd, pixels)
  e_mask, n_mask = flow_loss.warp_error(frame0, frame1, fwd, pixels,
                                        flow_back=bwd, options=MASKED)
  assert float(n_mask) < float(n_plain)
  assert float(e_mask / n_mask) < 0.5 * float(e_plain / n_plain)


def test_occluder_does_not_pull_the_flow():
  """d(loss)/d(forward flow) at the true flow: without the mask the pixels
  that land on the occluder are pulled (non-zero gradient); with it their
  gradient is exactly zero, so the occluder exerts no force on the motion.

  Catches a mask that is computed but not applied, or one whose gradient
  leaks (not held fixed)."""
  frame0, frame1, fwd, bwd = _occluded_pair()
  pixels = flow_loss.pixel_centres(SIZE, SIZE)
  landed = np.asarray(pixels + fwd.reshape(-1, 2)).reshape(SIZE, SIZE, 2)
  covered = ((landed[..., 0] > 9) & (landed[..., 0] < 15) &
             (landed[..., 1] > 9) & (landed[..., 1] < 15))

  def grad(options):
    return np.asarray(jax.grad(lambda f: flow_loss.warp_error(
        frame0, frame1, f, pixels, flow_back=bwd, options=options)[0])(fwd))

  pull = np.abs(grad(flow_loss.FlowLossOptions())).sum(-1)
  assert pull[covered].mean() > 0.05
  np.testing.assert_array_equal(np.abs(grad(MASKED)).sum(-1)[covered], 0.)


def test_options_are_checked_and_read_from_the_config():
  """A typo in the photometric term fails with one line naming it."""
  with pytest.raises(ValueError, match='photometric'):
    flow_loss.FlowLossOptions(photometric='censsus')
  from configs import pretrain  # pylint: disable=g-import-not-at-top
  config = pretrain.get_config('tiny')
  assert flow_loss.options_from_config(config.model) == (
      flow_loss.FlowLossOptions())


@pytest.fixture(scope='module')
def camera():
  return plain.camera.__wrapped__()


def test_normalized_flow_is_the_visible_motion_under_partial_coverage():
  """Half-transparent Gaussians moving by SHIFT: the paper's flow
  sum_i w_i d_i is short of SHIFT by the coverage (alpha < 1); the
  normalised flow (model.flow_normalize) is SHIFT wherever a Gaussian is
  visible, and the warping loss with it is lowest at the true motion.

  Catches a normalisation by the wrong quantity (e.g. the opacity, or T
  instead of 1 - T) or one applied to the loss but not the tracker's flow."""
  cam = plain.camera.__wrapped__()
  g = plain.grid_gaussians(cam, SHIFT)
  g['opacities'] = jnp.full_like(g['opacities'], 0.3)
  uv, _ = render.project_frames(g['means'], cam)
  flows = {}
  for normalize in (False, True):
    flows[normalize] = np.asarray(rendered_flow.flow_fields(
        g['means'], g['scales'], g['quats'], g['opacities'], cam,
        normalize=normalize))[0, 8:24, 8:24, :2]
  np.testing.assert_allclose(flows[True], np.broadcast_to(SHIFT, (16, 16, 2)),
                             atol=1e-4)
  assert np.all(np.abs(flows[False]) < 0.9 * np.abs(SHIFT))
  norm_options = flow_loss.FlowLossOptions(normalize_flow=True)
  clip = plain.moving_clip()

  def loss(motion):
    gm = plain.grid_gaussians(cam, motion)
    gm['opacities'] = jnp.full_like(gm['opacities'], 0.3)
    return float(flow_loss.clip_flow_loss(clip, gm, cam, options=norm_options))

  at_truth = loss(SHIFT)
  for other in (0.8 * SHIFT, 1.25 * SHIFT, SHIFT + [0.5, 0.]):
    assert loss(other) > at_truth, other
  queries = np.asarray([[0., 16., 16.], [0., 12., 20.]], np.float32)
  for normalize, expect_exact in ((True, True), (False, False)):
    tracks, _ = zero_shot.track_zero_shot(
        g['means'], g['scales'], g['quats'], g['opacities'], cam, queries,
        beta=0.0, tau_vis=0.0, top_k=4, flow_normalize=normalize)
    err = np.abs(np.asarray(tracks)[:, 1] - (queries[:, [2, 1]] + SHIFT))
    assert (err.max() < 1e-3) == expect_exact, (normalize, err)
