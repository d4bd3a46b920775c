"""vgmae_jax: Video-GMAE (Tracking by Predicting 3-D Gaussians Over Time) in JAX/Flax.

Subpackages: `render` (differentiable Gaussian splatting), `models` (Video-GMAE,
pixel-MAE baseline, tracking readout), `data` (synthetic and photo videos, video
files, Kubric), `tracking` (zero-shot tracker), `train` (state, loop, the
pretrainer, checkpoints), `evals` (TAP-Vid metrics and readers, model loading,
the evaluators), `readout` (the supervised readout), `viz` (pictures, media),
`tools` (one-off commands). Layout: docs/layout.md.

Tracking from Python in one call (`vgmae_jax.tracker`):

  tracker = vgmae_jax.load_tracker()      # None = the shipped checkpoint
  tracks, occluded = tracker(video, query_points)   # or tracker(video, grid=10)
"""
__version__ = '0.1.0'


def load_tracker(checkpoint: str | None = None, **options):
  """`vgmae_jax.tracker.load_tracker` (its docstring has the conventions).

  Imports `vgmae_jax.tracker` (JAX, Flax, the model) on the first call, so
  that `import vgmae_jax` stays light.
  """
  from vgmae_jax import tracker  # pylint: disable=g-import-not-at-top
  return tracker.load_tracker(checkpoint, **options)
