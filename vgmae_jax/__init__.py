"""vgmae_jax: Video-GMAE (Tracking by Predicting 3-D Gaussians Over Time) in JAX/Flax.

Subpackages: `render` (differentiable Gaussian splatting), `models` (Video-GMAE,
pixel-MAE baseline, tracking readout), `data` (synthetic and photo videos, video
files, Kubric), `tracking` (zero-shot tracker), `train` (state, loop, the
pretrainer, checkpoints), `evals` (TAP-Vid metrics and readers, model loading,
the evaluators), `readout` (the supervised readout), `viz` (pictures, media),
`tools` (one-off commands). Layout: docs/layout.md.
"""
__version__ = '0.1.0'
