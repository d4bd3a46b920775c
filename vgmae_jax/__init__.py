"""vgmae_jax: Video-GMAE (Tracking by Predicting 3-D Gaussians Over Time) in JAX/Flax.

Subpackages: `render` (differentiable Gaussian splatting), `models` (Video-GMAE,
pixel-MAE baseline, tracking readout), `data` (synthetic scenes, video files, Kubric),
`evals` (TAP-Vid metrics and readers), `tracking` (zero-shot tracker), `train`.
"""
__version__ = '0.1.0'
