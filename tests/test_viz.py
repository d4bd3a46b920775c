"""Tests for vgmae_jax.viz (media_io, draw, model_pictures, plots): pixel
conventions, markers, files."""
import json

import matplotlib
import numpy as np
from PIL import Image
import pytest

from vgmae_jax.train import metric_writers
from vgmae_jax.viz import draw
from vgmae_jax.viz import media_io
from vgmae_jax.viz import model_pictures
from vgmae_jax.viz import plots

WHITE = (1.0, 1.0, 1.0)


def _black(t=1, h=16, w=16):
  return np.zeros((t, h, w, 3), np.uint8)


def _one_point(x, y, t=1):
  return np.tile(np.array([[[x, y]]], np.float64), (1, t, 1))


def _centroid(channel):
  """Intensity-weighted centre in (x, y) pixel coordinates (+0.5 centres)."""
  w = channel.astype(np.float64)
  ii, jj = np.mgrid[:w.shape[0], :w.shape[1]]
  return ((jj + 0.5) * w).sum() / w.sum(), ((ii + 0.5) * w).sum() / w.sum()


def test_filled_marker_on_the_right_pixel():
  # Pixel (row 3, col 5) has its centre at (x, y) = (5.5, 3.5).
  out = draw.draw_tracks(_black(), _one_point(5.5, 3.5), trail=0,
                         colors=[WHITE], radius=2.0)
  assert out.dtype == np.uint8 and out.shape == (1, 16, 16, 3)
  frame = out[0, ..., 0]
  assert frame[3, 5] == 255
  np.testing.assert_allclose(_centroid(frame), (5.5, 3.5), atol=1e-6)
  np.testing.assert_allclose(_centroid(frame == 255), (5.5, 3.5), atol=1e-6)
  assert frame[3, 9] == 0 and frame[7, 5] == 0  # Beyond radius + 1/2.


def test_marker_on_pixel_corner_is_symmetric():
  out = draw.draw_tracks(_black(), _one_point(5.0, 3.0), trail=0,
                         colors=[WHITE], radius=2.0)[0, ..., 0]
  np.testing.assert_allclose(_centroid(out), (5.0, 3.0), atol=1e-6)
  assert out[2, 4] == out[2, 5] == out[3, 4] == out[3, 5] > 0


def test_hollow_marker_when_occluded():
  tracks = _one_point(8.5, 8.5)
  vis = draw.draw_tracks(_black(), tracks, np.array([[False]]), trail=0,
                         colors=[WHITE], radius=3.0, line_width=1.0)[0, ..., 0]
  occ = draw.draw_tracks(_black(), tracks, np.array([[True]]), trail=0,
                         colors=[WHITE], radius=3.0, line_width=1.0)[0, ..., 0]
  assert vis[8, 8] == 255
  assert occ[8, 8] == 0 and occ[8, 7] == 0 and occ[7, 8] == 0  # Centre empty.
  assert occ[8, 11] == 255 and occ[5, 8] == 255  # Ring at distance 3.
  assert not np.array_equal(vis, occ)
  assert (occ > 0).sum() < (vis > 0).sum()


def _exact_coverage(h, w, inside, samples=32):
  """[h, w] area fraction of each pixel where `inside(x, y)` (32 x 32 grid)."""
  o = (np.arange(samples) + 0.5) / samples
  xs = (np.arange(w)[:, None] + o).ravel()[None, :]
  ys = (np.arange(h)[:, None] + o).ravel()[:, None]
  return inside(xs, ys).reshape(h, samples, w, samples).mean((1, 3))


def _segment_distance(x, y, p0, p1):
  d = np.subtract(p1, p0)
  s = np.clip(((x - p0[0]) * d[0] + (y - p0[1]) * d[1]) / (d @ d), 0, 1)
  return np.hypot(x - (p0[0] + s * d[0]), y - (p0[1] + s * d[1]))


@pytest.mark.parametrize('shape', ['disc', 'ring', 'segment'])
def test_pil_shapes_match_exact_area_coverage(shape):
  """PIL-drawn coverage vs the exact area of each pixel inside the shape.

  Tolerance (SUPERSAMPLE = 8; PIL snaps outlines to 1/8 pixel): per pixel
  at most 0.15 for discs and rings, 0.3 for segments (PIL's wide lines are
  coarser); on average over the pixels touched at most 0.08; the whole
  shape's area within 3 pixels^2. The signed-distance drawing PIL replaced
  was within 0.12 / 0.04 / 0.6 of the same references.
  """
  rng = np.random.default_rng({'disc': 0, 'ring': 1, 'segment': 2}[shape])
  for _ in range(12):
    canvas = np.zeros((24, 24, 3), np.float32)
    cx, cy = rng.uniform(10, 14, 2)
    radius = rng.uniform(1.5, 6)
    thickness = max(1.0, radius / 2)
    p0, p1 = rng.uniform(4, 20, (2, 2))
    width = rng.uniform(1, 3)
    if shape == 'segment':
      draw.paint_segment(canvas, p0, p1, np.ones(3), width=width)
      want = _exact_coverage(24, 24, lambda x, y: _segment_distance(
          x, y, p0, p1) <= width / 2)
    else:
      hollow = shape == 'ring'
      draw.paint_disc(canvas, cx, cy, radius, np.ones(3), hollow=hollow,
                      thickness=thickness)
      dist = lambda x, y: np.hypot(x - cx, y - cy) - radius
      want = _exact_coverage(24, 24, (lambda x, y: np.abs(dist(x, y)) <=
                                      thickness / 2) if hollow else
                             (lambda x, y: dist(x, y) <= 0))
    got = canvas[..., 0]
    error = np.abs(got - want)
    assert error.max() <= (0.3 if shape == 'segment' else 0.15)
    assert error[(got > 0) | (want > 0)].mean() <= 0.08
    assert abs(got.sum() - want.sum()) <= 3.0


def test_hard_edges_without_antialias():
  canvas = np.zeros((16, 16, 3), np.float32)
  draw.paint_disc(canvas, 8.0, 8.0, 3.0, np.ones(3), antialias=False)
  assert set(np.unique(canvas)) == {0.0, 1.0}
  want = _exact_coverage(16, 16, lambda x, y: np.hypot(x - 8, y - 8) <= 3)
  np.testing.assert_array_equal(canvas[..., 0], want >= 0.5)


def test_default_colors_differ_per_track():
  tracks = np.concatenate([_one_point(4.5, 8.5), _one_point(12.5, 8.5)])
  out = draw.draw_tracks(_black(), tracks, trail=0, radius=2.0)[0]
  assert not np.array_equal(out[8, 4], out[8, 12])
  assert out[8, 4].max() > 200 and out[8, 12].max() > 200


def test_trail_joins_past_positions_and_fades():
  # Moves right along row 8: x = 2.5, 6.5, 10.5.
  tracks = np.array([[[2.5, 8.5], [6.5, 8.5], [10.5, 8.5]]])
  out = draw.draw_tracks(_black(3), tracks, trail=2, colors=[WHITE],
                         radius=1.0, line_width=1.0)
  last = out[2, ..., 0]
  assert last[8, 4] > 0 and last[8, 8] > 0  # Both segments drawn.
  assert last[8, 8] > last[8, 4]  # Newer segment is more opaque.
  assert last[4, 4] == 0
  no_trail = draw.draw_tracks(_black(3), tracks, trail=0, colors=[WHITE],
                              radius=1.0)[2, ..., 0]
  assert no_trail[8, 4] == 0 and no_trail[8, 8] == 0
  assert out[0, 8, 8, 0] == 0  # Frame 0 shows no future positions.


def test_points_outside_frame_and_nan():
  tracks = np.array([[[-1.0, 8.5]], [[1e6, -1e6]], [[np.nan, 3.0]]])
  out = draw.draw_tracks(_black(), tracks, colors=np.ones((3, 3)),
                         radius=2.0)[0, ..., 0]
  assert out[8, 0] > 0  # Marker partly inside the left edge.
  assert out[:, 3:].sum() == 0  # Nothing else drawn.


def test_float_video_kept_and_shape_errors():
  video = np.full((2, 8, 8, 3), 0.5, np.float32)
  out = draw.draw_tracks(video, np.full((1, 2, 2), 100.0))
  assert out.dtype == np.uint8 and np.all(out == 128)
  with pytest.raises(ValueError, match='tracks'):
    draw.draw_tracks(video, np.zeros((1, 3, 2)))
  with pytest.raises(ValueError, match='occluded'):
    draw.draw_tracks(video, np.zeros((1, 2, 2)), np.zeros((2, 2), bool))
  with pytest.raises(ValueError, match=r'\[-1, 1\]'):
    media_io.to_uint8(np.full((2, 2, 3), -1.0))


def test_draw_points_hollow_and_alpha():
  image = np.zeros((16, 16, 3), np.uint8)
  out = draw.draw_points(image, [[4.5, 4.5], [11.5, 11.5]], colors=WHITE,
                         radius=3.0, hollow=[False, True], alpha=[0.5, 1.0])
  assert out[4, 4, 0] == 128 and out[11, 11, 0] == 0


@pytest.mark.parametrize('suffix', ['.mp4', '.gif'])
def test_save_video_reads_back(tmp_path, suffix):
  frames = np.zeros((5, 24, 32, 3), np.uint8)
  frames[:, :, :16] = (200, 30, 30)
  frames[2] = 255
  path = media_io.save_video(frames, tmp_path / f'sub/v{suffix}', fps=5)
  back = media_io.read_video(path)
  assert back.shape == frames.shape
  assert np.abs(back.astype(int) - frames).mean() < 8
  assert back[2].min() > 230


@pytest.mark.parametrize('suffix, tolerance', [('.mp4', 2.5), ('.gif', 12.0)])
def test_video_round_trip_within_codec_tolerance(tmp_path, capfd, suffix,
                                                 tolerance):
  """mediapy-written files read back close to what was written.

  Tolerance (lossy codecs, uint8 levels) on a full-colour gradient video:
  mean |read - written| below 2.5 for H.264 at crf 18 (yuv420p chroma),
  below 12 for the GIF's one dithered 256-colour palette (the imageio-ffmpeg
  writer before: 2.26 and 9.7); a few flat colours come back exactly from
  GIF. Frame count and size exact; ffmpeg prints nothing on stderr.
  """
  t, h, w = 6, 32, 48
  yy, xx = np.mgrid[:h, :w]
  frames = np.stack([np.stack([xx * 5, yy * 7, np.full_like(xx, 40 * i)], -1)
                     for i in range(t)]).astype(np.uint8)
  path = media_io.save_video(frames, tmp_path / f'v{suffix}', fps=8)
  back = media_io.read_video(path)
  assert back.shape == frames.shape and back.dtype == np.uint8
  assert np.abs(back.astype(float) - frames).mean() < tolerance
  flat = np.zeros_like(frames)
  flat[:, :, :24] = (200, 30, 30)
  flat[:, 8:20, 30:40] = (20, 180, 90)
  back = media_io.read_video(media_io.save_video(flat, tmp_path /
                                                 f'flat{suffix}'))
  if suffix == '.gif':
    np.testing.assert_array_equal(back, flat)
  assert capfd.readouterr().err == ''


def test_save_mp4_pads_odd_size(tmp_path):
  back = media_io.read_video(media_io.save_video(np.zeros((2, 7, 9, 3)),
                                                 tmp_path / 'odd.mp4'))
  assert back.shape == (2, 8, 10, 3)
  with pytest.raises(ValueError, match='.mp4 or .gif'):
    media_io.save_video(np.zeros((2, 8, 8, 3)), tmp_path / 'x.avi')


def test_open_video_writer_bad_input(tmp_path):
  with pytest.raises(ValueError, match=r'^fps must be > 0, got 0$'):
    media_io.open_video_writer(tmp_path / 'a.mp4', 8, 8, fps=0)
  with pytest.raises(ValueError, match=r"^path must end in .mp4 or .gif, got "
                     r"'.*x\.avi'$"):
    media_io.open_video_writer(tmp_path / 'x.avi', 8, 8)
  with pytest.raises(ValueError, match=r'^a GIF path must end in lower-case '
                     r"\.gif \(mediapy\), got '.*x\.GIF'$"):
    media_io.open_video_writer(tmp_path / 'x.GIF', 8, 8)
  with pytest.raises(ValueError, match=r'^height, width: an mp4 \(yuv420p\) '
                     r'needs even frame sizes, got 7x8'):
    media_io.open_video_writer(tmp_path / 'odd.mp4', 7, 8)


def test_save_png_exact(tmp_path):
  image = np.random.default_rng(0).integers(0, 256, (5, 7, 3), np.uint8)
  path = media_io.save_png(image, tmp_path / 'a/b.png')
  np.testing.assert_array_equal(np.asarray(Image.open(path)), image)


def test_track_strip_and_grid_shapes():
  video = _black(10, 12, 16)
  tracks = np.tile(np.array([[[8.0, 6.0]]]), (2, 10, 1))
  strip = draw.track_strip(video, tracks, num_frames=4, gap=2)
  assert strip.shape == (12, 4 * 16 + 3 * 2, 3) and strip.dtype == np.uint8
  assert np.all(strip[:, 16:18] == 255)  # White gutter.


def test_renders_vs_inputs_rows():
  rng = np.random.default_rng(0)
  inputs = rng.random((6, 8, 10, 3)).astype(np.float32)
  grid = model_pictures.renders_vs_inputs(inputs, inputs, num_frames=3, gap=1)
  assert grid.shape == (3 * 8 + 2, 3 * 10 + 2, 3)
  np.testing.assert_array_equal(grid[9:17, :10], media_io.to_uint8(inputs[0]))
  err = grid[18:, :10]
  assert np.all(err == err[0, 0])  # Zero error is one colour.
  masked = model_pictures.mask_video(inputs, np.ones((3, 2, 2), bool))
  grid = model_pictures.renders_vs_inputs(inputs, 1 - inputs, masked=masked,
                                          num_frames=3, gap=1)
  assert grid.shape == (4 * 8 + 3, 3 * 10 + 2, 3)
  assert np.all(grid[9:17, :10] == 128)


def test_mask_video_flat_grid():
  video = np.zeros((4, 8, 8, 3), np.uint8)
  mask = np.zeros((2, 2, 2), bool)
  mask[1, 0, 1] = True  # Frames 2-3, rows 0-3, cols 4-7.
  out = model_pictures.mask_video(video, mask.reshape(-1), grid=(2, 2, 2),
                                  fill=WHITE)
  assert np.all(out[2:, :4, 4:] == 255)
  assert out.sum() == 2 * 4 * 4 * 3 * 255
  with pytest.raises(ValueError, match='divide'):
    model_pictures.mask_video(video, np.zeros((3, 2, 2), bool))


def test_ellipse_axes_follow_x_y_convention():
  frame = np.zeros((33, 33, 3), np.uint8)
  # Centre of pixel (16, 16); sigma_x = 4, sigma_y = 2 -> 2-sigma semi-axes
  # 8 along x (columns) and 4 along y (rows).
  cov = [[[16.0, 0.0], [0.0, 4.0]]]
  out = model_pictures.draw_gaussian_ellipses(
      frame, [[16.5, 16.5]], cov, colors=[WHITE], n_sigma=2.0)[..., 0]
  assert out[16, 24] > 200 and out[16, 8] > 200
  assert out[20, 16] > 200 and out[12, 16] > 200
  assert out[16, 16] == 0 and out[24, 16] == 0 and out[16, 20] == 0
  half = model_pictures.draw_gaussian_ellipses(
      frame, [[16.5, 16.5]], cov, colors=[WHITE], opacities=[0.5])[..., 0]
  assert 100 < half[16, 24] < 150
  flat = model_pictures.draw_gaussian_ellipses(
      frame, [[16.5, 16.5]], [[16.0, 0.0, 4.0]], colors=[WHITE])[..., 0]
  np.testing.assert_array_equal(flat, out)


def test_rotated_ellipse():
  frame = np.zeros((33, 33, 3), np.uint8)
  rot = np.array([[1.0, -1.0], [1.0, 1.0]]) / np.sqrt(2.0)  # 45 degrees.
  cov = rot @ np.diag([16.0, 1.0]) @ rot.T  # Major axis along +x +y.
  out = model_pictures.draw_gaussian_ellipses(frame, [[16.5, 16.5]], cov[None],
                                              colors=[WHITE])[..., 0]
  off = int(round(8 / np.sqrt(2.0)))  # 2-sigma = 8 px along the diagonal.
  assert out[16 + off, 16 + off] > 100 and out[16 - off, 16 - off] > 100
  assert out[16 - off, 16 + off] == 0


def test_gaussian_trajectories():
  frame = np.zeros((16, 24, 3), np.uint8)
  centres = np.stack([np.stack([np.linspace(2.5, 20.5, 4),
                                np.full(4, 4.5)], -1)], 1)  # [T=4, N=1, 2]
  out = model_pictures.gaussian_trajectories(frame, centres, colors=[WHITE],
                                             radius=0)[..., 0]
  assert out[4, 3] > 0 and out[4, 19] > 0 and out[4, 19] > out[4, 3]
  assert out[10].sum() == 0


def test_flow_to_rgb_directions():
  flow = np.array([[[1, 0], [0, 1], [-1, 0], [0, -1], [0, 0], [0.5, 0]]],
                  np.float64)
  rgb = model_pictures.flow_to_rgb(flow).astype(int)
  assert rgb.shape == (1, 6, 3)
  right, down, left, up, zero, half = rgb[0]
  colours = {tuple(c) for c in (right, down, left, up)}
  assert len(colours) == 4
  assert tuple(zero) == (255, 255, 255)
  assert right[0] == 255 and right[1:].max() < 30  # Right is red.
  assert left[2] == 255 and left[0] < 30  # Left is cyan-blue.
  assert np.all(half >= right) and half[1] > right[1]  # Less saturated.
  dark = model_pictures.flow_to_rgb(flow, max_flow=0.25)[0, 0].astype(int)
  assert dark[0] < 255  # Beyond max_flow: darkened.
  legend = model_pictures.flow_legend(33).astype(int)
  np.testing.assert_array_equal(legend[16, 16], (255, 255, 255))
  np.testing.assert_array_equal(legend[16, 32], model_pictures.flow_to_rgb(
      np.array([[[16.0, 0.0]]]), max_flow=16.5)[0, 0])  # Right edge ~ red.
  assert legend[16, 32, 0] > 240 and legend[32, 16, 2] < 60  # Down: yellow.


def _middlebury_flow_to_rgb(u, v, max_flow):
  """Baker et al.'s colorcode.cpp (the Middlebury flow colours), transcribed.

  The integer wheel of makecolorwheel() (RY=15, YG=6, GC=4, CB=11, BM=13,
  MR=6 entries, floor(255 * i / n) ramps) and computeColor()'s blend and
  saturation, with its final floor to uint8.
  """
  wheel = []
  for n, ramp in ((15, lambda i: (255, 255 * i // 15, 0)),
                  (6, lambda i: (255 - 255 * i // 6, 255, 0)),
                  (4, lambda i: (0, 255, 255 * i // 4)),
                  (11, lambda i: (0, 255 - 255 * i // 11, 255)),
                  (13, lambda i: (255 * i // 13, 0, 255)),
                  (6, lambda i: (255, 0, 255 - 255 * i // 6))):
    wheel += [ramp(i) for i in range(n)]
  wheel = np.asarray(wheel, np.float64) / 255
  rad = np.hypot(u, v) / max_flow
  fk = (np.arctan2(-v, -u) / np.pi + 1) / 2 * (len(wheel) - 1)
  k0 = np.floor(fk).astype(int)
  k1 = (k0 + 1) % len(wheel)
  f = (fk - k0)[..., None]
  col = (1 - f) * wheel[k0] + f * wheel[k1]
  r = rad[..., None]
  col = np.where(r <= 1, 1 - r * (1 - col), col * 0.75)
  return np.floor(255 * col).astype(int)


def test_flow_to_rgb_is_the_middlebury_colour_code():
  """Within 2 uint8 levels of colorcode.cpp (its table and final floor vs
  our exact ramps and rounding), inside and beyond max_flow."""
  rng = np.random.default_rng(0)
  flow = rng.normal(0, 3, (40, 50, 2))
  got = model_pictures.flow_to_rgb(flow, max_flow=4.0).astype(int)
  want = _middlebury_flow_to_rgb(flow[..., 0], flow[..., 1], 4.0)
  assert np.abs(got - want).max() <= 2


def test_plot_training_curves(tmp_path):
  rows = [{'step': s, 'train/loss': 1.0 / (s + 1), 'train/psnr': 10.0 + s}
          for s in range(0, 50, 5)]
  rows.append({'step': 45, 'eval/psnr': 20.0, 'eval/psnr_floor': 12.0})
  path = tmp_path / 'metrics.jsonl'
  path.write_text('\n'.join(json.dumps(r) for r in rows) + '\n')
  image = plots.plot_training_curves(metric_writers.read_jsonl(str(path)),
                                     tmp_path / 'curves.png')
  assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
  assert (tmp_path / 'curves.png').stat().st_size > 1000
  assert image.std() > 5
  plots.plot_training_curves(rows[:1])  # Single point, no crash.


def test_upscale_keeps_raster_coordinates():
  image = np.zeros((4, 4, 3), np.uint8)
  point = np.array([[1.5, 2.5]])  # Pixel (row 2, col 1).
  small = draw.draw_points(image, point, colors=WHITE, radius=0.5,
                           antialias=False)
  big = draw.draw_points(model_pictures.upscale(image, 4), point * 4,
                         colors=WHITE, radius=2.0, antialias=False)
  assert small[2, 1, 0] == 255 and big[10, 6, 0] == 255
  np.testing.assert_allclose(_centroid(big[..., 0]), (6.0, 10.0))
  grid = model_pictures.video_grid([[_black(3, 4, 5), _black(3, 4, 5)]], gap=1)
  assert grid.shape == (3, 4, 11, 3)


def _clip(t=4, h=16):
  x = np.linspace(0, 1, h, dtype=np.float32)
  return np.stack([np.stack(list(np.meshgrid(np.roll(x, i), x))
                            + [np.full((h, h), 0.5, np.float32)], -1)
                   for i in range(t)])


def test_reconstruction_figure_has_its_colour_bar_and_rows():
  inputs = _clip()
  # Tiny errors with a large vmax: the error row stays dark, so the top
  # colour of the colormap can only come from the colour bar.
  renders = np.clip(inputs + 0.001, 0, 1)
  image = plots.reconstruction_figure(inputs, renders, error_vmax=1.0)
  top = np.asarray(matplotlib.colormaps[plots.ERROR_CMAP](0.995)
                   )[:3] * 255
  assert (np.abs(image.astype(float) - top).max(-1) < 12).sum() > 20
  with_mask = plots.reconstruction_figure(
      inputs, renders, masked=inputs * 0.5, error_vmax=1.0)
  assert with_mask.shape[0] > image.shape[0]  # one more labelled row
  with pytest.raises(ValueError, match='renders'):
    plots.reconstruction_figure(inputs, renders[:2])


def test_labelled_grid_checks_its_labels():
  frames = _clip(2)
  with pytest.raises(ValueError, match='row_labels'):
    plots.labelled_grid([list(frames)], row_labels=['a', 'b'])
  with pytest.raises(ValueError, match='col_labels'):
    plots.labelled_grid([list(frames)], row_labels=['a'],
                        col_labels=['only one'])
  image = plots.track_overlay_figure(frames, frames, [0, 1],
                                     title='AJ 8.3')
  assert image.dtype == np.uint8 and image.ndim == 3
