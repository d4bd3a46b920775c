"""`python -m vgmae_jax.track_video`: tracks on your own video
(tools/track_video.py)."""
from vgmae_jax.tools.track_video import run

if __name__ == '__main__':
  run()
