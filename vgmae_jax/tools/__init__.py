"""One-off commands that nothing in the package imports.

  comparisons        python -m vgmae_jax.tools.comparisons: the paper's
                     Tables 1-3 at small scale (tables: comparison_tables)
  motion_probe       python -m vgmae_jax.tools.motion_probe: do the
                     Gaussians move with the content?
  export             python -m vgmae_jax.tools.export: a release .npz + .json
  track_video        python -m vgmae_jax.track_video (the entry kept at its
                     old path): tracks on your own video
"""
