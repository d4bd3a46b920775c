"""Zero-shot point tracking from predicted Gaussians (paper section 4).

`track_zero_shot` tracks query points through one window of Gaussians;
`windows.track_long_video` chains windows over whole videos;
`baselines.track_zero_motion` is the floor. See `docs/tracking.md`.
"""
from vgmae_jax.tracking import baselines
from vgmae_jax.tracking import windows
from vgmae_jax.tracking import zero_shot
from vgmae_jax.tracking.zero_shot import track_zero_shot

__all__ = ['baselines', 'track_zero_shot', 'windows', 'zero_shot']
