"""Pictures and media (numpy + matplotlib; no cv2, no JAX).

Modules (imported explicitly; this package imports nothing itself):
  media_io        to_uint8 / to_float01, save_png, save_video, read_video,
                  show_video / show_images (notebooks)
  draw            antialiased raster primitives, draw_points, draw_tracks,
                  track_strip, image_grid, track_colors
  model_pictures  renders vs inputs, masks, error maps, Gaussian ellipses
                  and trajectories, flow colours
  plots           matplotlib figures: labelled grids, reconstruction and
                  track-overlay figures, plot_training_curves

Conventions (docs/conventions.md): images [H, W, 3] / videos [T, H, W, 3] are
uint8 in [0, 255] or float in [0, 1] and every function returns uint8;
points and tracks are (x, y) raster pixels (pixel (i, j) has its centre at
(j + 0.5, i + 0.5)), tracks [Q, T, 2], occlusion [Q, T] bool; non-finite
points are skipped.
"""
